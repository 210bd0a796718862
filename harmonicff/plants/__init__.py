"""Built-in plants and the factory that turns a validated plant schema into a batched simulator."""

from __future__ import annotations

import importlib

from .base import BatchedPlant
from .eha import EHA
from .friction import Friction
from .rig import Rig, require_simulator

__all__ = ["BatchedPlant", "EHA", "Friction", "Rig", "build_plant", "require_simulator"]


PROTOCOL = {
    "state_names": "a tuple of state names (its length is the state size)",
    "derivative": "derivative(x, u) -> dx/dt for x (B, n) and u (B,), torch",
    "output": "output(x) -> measured y (B,)",
    "rest_state": "rest_state(batch, dtype, device) -> initial states (B, n)",
    "input_unit": "the input's unit, e.g. 'V'",
    "output_unit": "the output's SI unit, e.g. 'm'",
    "display_unit": "the unit of reports, e.g. 'mm'",
    "display_scale": "y[display] = y[SI] * display_scale",
}


def load_python_plant(params) -> BatchedPlant:
    """Import and instantiate a user's plant class; ValueError naming what is missing."""
    module, _, name = params.target.partition(":")
    try:
        cls = getattr(importlib.import_module(module), name)
    except ImportError as exc:
        raise ValueError(
            f"plant.target {params.target!r}: cannot import module {module!r} ({exc}); put it on "
            f"PYTHONPATH or install it"
        ) from None
    except AttributeError:
        raise ValueError(f"plant.target {params.target!r}: module {module!r} has no {name!r}") from None
    try:
        plant = cls(**params.params)
    except TypeError as exc:
        raise ValueError(f"plant.target {params.target!r}: cannot be built from plant.params ({exc})") from None
    missing = [f"{k} ({v})" for k, v in PROTOCOL.items() if not hasattr(plant, k)]
    if missing:
        raise ValueError(f"plant.target {params.target!r} lacks part of the plant protocol: " + "; ".join(missing))
    if not plant.state_names:
        raise ValueError(f"plant.target {params.target!r}: state_names is empty")
    if not getattr(plant, "kind", ""):
        plant.kind = "python"
    plant.fault_names = tuple(getattr(plant, "fault_names", ()))
    return plant


def build_plant(params) -> BatchedPlant:
    """Simulator for a validated plant schema (friction, eha, or your own python class)."""
    if params.kind == "friction":
        return Friction(params)
    if params.kind == "eha":
        return EHA(params)
    if params.kind == "python":
        return load_python_plant(params)
    if params.kind == "rig":
        return Rig(params)
    raise ValueError(f"unknown plant kind {params.kind!r}; valid kinds: friction, eha, python, rig")
