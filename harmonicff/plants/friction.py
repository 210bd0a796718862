"""DC-motor load with Coulomb + Stribeck + viscous friction (paper eqs. DC1-DC2, friction law, Table 1).

    x1' = x2
    x2' = a1 u - a1 F(x2) - a2 x1,      y = x1  [rad],  u [V]
    F(v) = alpha1 tanh(beta1 v) + alpha2 (tanh(beta2 v) - tanh(beta3 v)) + alpha3 v

Not stiff at the paper's steps (fastest mode ~ -313 1/s, RK4 limit ~ 9 ms), but the slow pole near zero
velocity (~ -1.1 1/s) makes some trajectories settle slowly. float64 is the default for the agreement
tests; float32 stays within ~4e-4 deg of it (design.md).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..schemas import FrictionPlant
from .base import BatchedPlant


class Friction(BatchedPlant):
    """The DC motor with Coulomb/Stribeck friction of the paper (section 4.1) [SI: rad, V]."""

    kind = "friction"
    state_names = ("position_rad", "velocity_rad_per_s")
    input_unit = "V"
    output_unit = "rad"
    display_unit = "deg"
    display_scale = 180.0 / math.pi

    def __init__(self, params: FrictionPlant):
        self.p = params

    def friction(self, v):
        """Friction law F(v) [V] for velocity v [rad/s]; works on torch tensors and numpy arrays."""
        p = self.p
        tanh = torch.tanh if isinstance(v, torch.Tensor) else np.tanh
        return p.alpha1 * tanh(p.beta1 * v) + p.alpha2 * (tanh(p.beta2 * v) - tanh(p.beta3 * v)) + p.alpha3 * v

    def derivative(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return torch.stack(self.derivative_parts(x.unbind(dim=1), u), dim=1)

    def derivative_parts(self, s: tuple[torch.Tensor, ...], u: torch.Tensor) -> tuple[torch.Tensor, ...]:
        p = self.p
        x1, x2 = s
        return x2, p.a1 * (u - self.friction(x2)) - p.a2 * x1

    def analytic_feedforward(
        self, t_s: np.ndarray, amplitude_rad: float, omega_rad_s: float, phase_rad: float = 0.0
    ) -> np.ndarray:
        """Regulator-equation solution c(v) (paper eq. 'analytic') for y_r = A sin(w t + phi) [V].

        With v1 = A sin(w t + phi) and v2 = A cos(w t + phi):  c = (a2 - w^2)/a1 v1 + F(w v2).
        """
        v1 = amplitude_rad * np.sin(omega_rad_s * t_s + phase_rad)
        v2 = amplitude_rad * np.cos(omega_rad_s * t_s + phase_rad)
        return (self.p.a2 - omega_rad_s**2) / self.p.a1 * v1 + self.friction(omega_rad_s * v2)
