"""Your own plant: a Duffing oscillator (mass on a hardening spring) driven by a force, resonance 7.3 Hz.

    x'' + 2 zeta w0 x' + w0^2 x + k3 x^3 = b u,      y = x [m],  u [N]

Any class with the attributes and methods below works; subclassing harmonicff.plants.BatchedPlant gives the
RK4 step limit and the rest state for free. Name it in a recipe (see duffing.toml):

    [plant]
    kind = "python"
    target = "custom_plant:Duffing"       # importable: run with PYTHONPATH=examples
    params = { w0 = 45.9, zeta = 0.1, k3 = 1.5e6, b = 100.0 }

then every stage works on it:  PYTHONPATH=examples harmonicff run --recipe examples/duffing.toml --scale quick
"""

from __future__ import annotations

import torch

from harmonicff.plants import BatchedPlant


class Duffing(BatchedPlant):
    state_names = ("position_m", "velocity_m_per_s")  # the state size is len(state_names)
    input_unit = "N"
    output_unit = "m"  # SI inside
    display_unit = "mm"  # reports
    display_scale = 1e3  # y[mm] = y[m] * 1e3
    fault_names = ()  # names of boolean masks fault_masks(x) returns, counted per trajectory

    def __init__(self, w0: float = 45.9, zeta: float = 0.1, k3: float = 1.5e6, b: float = 100.0):
        self.w0, self.zeta, self.k3, self.b = float(w0), float(zeta), float(k3), float(b)

    def derivative(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        pos, vel = x[:, 0], x[:, 1]
        acc = self.b * u - 2 * self.zeta * self.w0 * vel - self.w0**2 * pos - self.k3 * pos**3
        return torch.stack((vel, acc), dim=1)

    def output(self, x: torch.Tensor) -> torch.Tensor:
        return x[:, 0]
