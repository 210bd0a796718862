"""The friction DC motor written as a python-control system (control.nlsys), used as harmonicff's plant.

    x1' = x2,   x2' = a1 (u - F(x2)) - a2 x1,   y = x1 [rad], u [V]
    F(v) = alpha1 tanh(beta1 v) + alpha2 (tanh(beta2 v) - tanh(beta3 v)) + alpha3 v

Name it in a recipe (PYTHONPATH=examples):

    [plant]
    kind = "python"
    target = "control_plant:ControlFriction"
    params = { a1 = 400.0 }        # any of PARAMS; the rest keep the paper's values

or in Python: `NonlinearIOPlant(friction_system(), input_unit="V", output_unit="rad", ...)`. The same
system plays an exported feedforward: `harmonicff.plants.control_io.play_periodic(friction_system(), t, u, 10)`.
"""

from __future__ import annotations

import math

import control
import numpy as np

from harmonicff.plants.control_io import NonlinearIOPlant

PARAMS = {  # the paper's Table 1 (the defaults of harmonicff's built-in friction plant)
    "a1": 400.0,
    "a2": 355.0,
    "alpha1": 0.04,
    "alpha2": 0.01,
    "alpha3": 0.05,
    "beta1": 15.0,
    "beta2": 15.0,
    "beta3": 1.5,
}


def _update(t, x, u, p):
    # written on rows, so harmonicff can pass a whole batch: x (2, B), u (1, B)
    v = x[1]
    friction = (
        p["alpha1"] * np.tanh(p["beta1"] * v)
        + p["alpha2"] * (np.tanh(p["beta2"] * v) - np.tanh(p["beta3"] * v))
        + p["alpha3"] * v
    )
    return np.stack([v, p["a1"] * (u[0] - friction) - p["a2"] * x[0]])


def _output(t, x, u, p):
    return x[0:1]


def friction_system(**params) -> control.NonlinearIOSystem:
    """The friction DC motor as a control.nlsys; `params` override PARAMS."""
    return control.nlsys(
        _update,
        _output,
        states=["position_rad", "velocity_rad_per_s"],
        inputs=["u"],
        outputs=["y"],
        params={**PARAMS, **params},
        name="friction_dc_motor",
    )


class ControlFriction(NonlinearIOPlant):
    """The nlsys above as a recipe's plant class (`params` as in PARAMS)."""

    input_unit = "V"
    output_unit = "rad"
    display_unit = "deg"
    display_scale = 180.0 / math.pi

    def __init__(self, **params: float):
        unknown = set(params) - set(PARAMS)
        if unknown:
            raise ValueError(f"unknown friction parameter(s) {sorted(unknown)}; valid: {sorted(PARAMS)}")
        super().__init__(friction_system(), params={**PARAMS, **params})
