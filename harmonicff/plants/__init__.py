"""Built-in plants and the factory that turns a validated plant schema into a batched simulator."""

from __future__ import annotations

import importlib
from collections.abc import Callable

import torch

from ..errors import UserError
from ..units import check_display
from .base import BatchedPlant, PlantProtocol, UserPlant, protocol_gaps
from .eha import EHA
from .friction import Friction
from .rig import Rig, require_simulator

__all__ = ["BatchedPlant", "EHA", "Friction", "PlantProtocol", "Rig", "UserPlant", "build_plant", "require_simulator"]


class UntrustedPlantError(UserError):
    """A python plant that does not come from a recipe file the user named."""


def load_python_plant(params) -> UserPlant:
    """Import and instantiate a user's plant class, then probe the protocol once on a batch of 2.

    Only a plant the user named (recipes.load_recipe marks it) is imported: one recorded in a store
    manifest or a rig folder is data, and importing its `target` would run whatever code it names.
    Raises ValueError naming what is wrong (an exception of the class itself included), and
    UntrustedPlantError for a plant not marked as user-named.
    """
    if not getattr(params, "_user_named", False):
        raise UntrustedPlantError(
            f"this plant is a python plant (target {params.target!r}) recorded in a store or a rig folder; "
            f"harmonicff never imports code named there. Pass the recipe file that names it "
            f"(--recipe FILE, or --plant-spec FILE for import): its plant must equal the recorded one"
        )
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
    except Exception as exc:  # the module's own code failed while importing
        raise ValueError(f"plant.target {params.target!r}: importing {module!r} raised {exc!r}") from None
    if not callable(cls):
        raise ValueError(f"plant.target {params.target!r} is not a class")
    try:
        plant = cls(**params.params)
    except TypeError as exc:
        raise ValueError(f"plant.target {params.target!r}: cannot be built from plant.params ({exc})") from None
    except Exception as exc:
        raise ValueError(f"plant.target {params.target!r}: its constructor raised {exc!r}") from None
    missing = protocol_gaps(plant)
    if missing:
        raise ValueError(f"plant.target {params.target!r} lacks part of the plant protocol: " + "; ".join(missing))
    if not plant.state_names:
        raise ValueError(f"plant.target {params.target!r}: state_names is empty")
    probe_protocol(plant, params.target)
    wrapped = UserPlant(plant)
    try:
        check_display(wrapped.output_unit, wrapped.display_unit, wrapped.display_scale)
    except ValueError as exc:
        raise ValueError(f"plant.target {params.target!r}: {exc}") from None
    return wrapped


def probe_protocol(plant, target: str) -> None:
    """Call rest_state, derivative and output once on 2 trajectories; ValueError on an exception or shape."""
    n = len(plant.state_names)
    where = f"plant.target {target!r}"
    try:
        x = plant.rest_state(2, torch.float64, "cpu")
    except Exception as exc:
        raise ValueError(f"{where}: rest_state(2, float64, 'cpu') raised {exc!r}") from None
    if not isinstance(x, torch.Tensor) or tuple(x.shape) != (2, n):
        raise ValueError(f"{where}: rest_state(2, ...) must return a tensor of shape (2, {n}), got {_shape(x)}")
    u = torch.zeros(2, dtype=torch.float64)
    for call, fn, want in (
        ("derivative(x, u)", lambda: plant.derivative(x, u), (2, n)),
        ("output(x)", lambda: plant.output(x), (2,)),
    ):
        try:
            got = fn()
        except Exception as exc:
            raise ValueError(f"{where}: {call} raised {exc!r} on the rest state") from None
        if not isinstance(got, torch.Tensor) or tuple(got.shape) != want:
            raise ValueError(
                f"{where}: {call} must return a tensor of shape {want} for 2 trajectories of "
                f"{n} states, got {_shape(got)}"
            )


def _shape(v) -> str:
    return f"shape {tuple(v.shape)}" if hasattr(v, "shape") else type(v).__name__


def _python_plant(params) -> BatchedPlant:
    try:
        return load_python_plant(params)
    except ValueError as exc:  # UntrustedPlantError is a UserError already
        raise UserError(str(exc)) from None


# plant kind -> the simulator of a validated plant schema of that kind
BUILDERS: dict[str, Callable[..., BatchedPlant]] = {
    "friction": Friction,
    "eha": EHA,
    "python": _python_plant,
    "rig": Rig,
}


def build_plant(params) -> BatchedPlant:
    """Simulator for a validated plant schema (friction, eha, a rig, or your own python class)."""
    try:
        build = BUILDERS[params.kind]
    except KeyError:
        raise ValueError(f"unknown plant kind {params.kind!r}; valid kinds: {', '.join(BUILDERS)}") from None
    return build(params)
