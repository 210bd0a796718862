"""Built-in plants and the factory that turns a validated plant schema into a batched simulator."""

from __future__ import annotations

from .base import BatchedPlant
from .eha import EHA
from .friction import Friction

__all__ = ["BatchedPlant", "EHA", "Friction", "build_plant"]


def build_plant(params) -> BatchedPlant:
    """Simulator for a validated plant schema (FrictionPlant or EHAPlant)."""
    if params.kind == "friction":
        return Friction(params)
    if params.kind == "eha":
        return EHA(params)
    raise ValueError(f"unknown plant kind {params.kind!r}; valid kinds: friction, eha")
