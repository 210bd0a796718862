"""Saving and loading models: `{"format", "kind", "config", "state_dict", ...}` read with weights_only=True,
so an artifact from someone else can never run code when it is loaded."""

from __future__ import annotations

import pickle
from pathlib import Path

import torch

from .errors import UserError
from .nets import ConstraintLayer, GeneratorNet, Surrogate

FORMAT = 1


def save_model(path: Path, kind: str, config: dict, module: torch.nn.Module, **extra) -> None:
    """Write a model file: its kind, its JSON config and plain tensors (read back with weights_only=True)."""
    state = {k: v.detach().cpu() for k, v in module.state_dict().items()}
    torch.save({"format": FORMAT, "kind": kind, "config": config, "state_dict": state, **extra}, path)


def load_payload(path: Path, kind: str) -> dict:
    """A model file's payload, loaded with torch.load(weights_only=True): tensors and JSON, never code."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UserError(
            f"refused to load {path}: it is not a plain-weights model file ({first}). harmonicff loads "
            f"models with weights_only=True only; rebuild the artifact from its parent"
        ) from None
    if not isinstance(payload, dict) or payload.get("kind") != kind or payload.get("format") != FORMAT:
        raise UserError(f"{path} is not a harmonicff {kind} model (format {FORMAT}); rebuild it")
    return payload


def load_surrogate(path: Path) -> tuple[Surrogate, dict]:
    """The surrogate F of a model file (float64, eval mode) and the file's payload."""
    p = load_payload(path, "surrogate")
    return surrogate_from_payload(p, path), p


def surrogate_from_payload(p: dict, path: Path) -> Surrogate:
    """The surrogate F (float64, eval mode) of a surrogate file's payload (`load_payload`), read from `path`."""
    c = p["config"]
    members = c.get("members", 1)
    if type(members) is not int or not 1 <= members <= 16:
        raise UserError(f"{path}: its config names {members!r} ensemble members (1 to 16); rebuild the artifact")
    m = Surrogate(c["n_features"], c["hidden"], c["activation"], members).double()
    m.load_state_dict(p["state_dict"])
    m.eval()
    return m


def build_generator(c: dict) -> GeneratorNet:
    """A generator G with its constraint layer from a model config (untrained weights)."""
    cl = ConstraintLayer(
        c["harmonics"], c["max_components"], c["allowed_bins"], c["amp_max"], c["dc_range"], c.get("peak_limit")
    )
    return GeneratorNet(c["n_features"], c["hidden"], c["activation"], cl)


def load_generator(path: Path) -> tuple[GeneratorNet, dict]:
    """The generator G of a model file (float64, eval mode) and the file's payload."""
    p = load_payload(path, "generator")
    m = build_generator(p["config"]).double()
    m.load_state_dict(p["state_dict"])
    m.eval()
    return m, p
