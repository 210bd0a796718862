"""A physical test rig: units and settling time, no equations. Stages that must simulate refuse it."""

from __future__ import annotations

import math

from ..errors import UserError
from .base import BatchedPlant

NO_SIMULATOR = (
    "plant kind 'rig' has no simulator, so {what} cannot run on it: export the excitation with "
    "`harmonicff excite --plant-spec FILE --export DIR`, play it on the rig, and read the recordings with "
    "`harmonicff import DIR`; for the feedforward, `harmonicff export --ref REF` writes the waveform to play"
)


class Rig(BatchedPlant):
    """Units of a measured plant; `derivative` refuses (there is nothing to integrate)."""

    kind = "rig"
    state_names = ("y",)

    def __init__(self, params):
        self.params = params
        self.input_unit = params.input_unit
        self.output_unit = params.output_unit
        self.display_unit = params.display_unit or params.output_unit
        self.display_scale = params.display_scale
        self.settle_s = params.settle_s

    def derivative(self, x, u):
        raise UserError(NO_SIMULATOR.format(what="a simulation"))

    def rk4_stable_dt(self) -> float:
        return math.inf


def require_simulator(params, what: str) -> None:
    """UserError (exit 2) if the plant schema describes a rig without a simulator."""
    if params.kind == "rig":
        raise UserError(NO_SIMULATOR.format(what=what))
