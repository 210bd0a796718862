"""Electrohydraulic actuator (paper eqs. EH1-spool2, Table 2), piston position measured.

State: x [m], v [m/s], p1 [Pa], p2 [Pa], xs [m] (spool), vs [m/s]; input i [A].

Orifice flows with both sign branches of the spool; the square-root argument follows the recipe's
`orifice_law` ('clipped' = the paper's max(arg, 0); 'signed' = reverse flow). Either way the integrator
counts, per trajectory and step, every state where the active branch's argument is negative, where a
pressure leaves [P_r, P_s] and where a chamber volume is not positive: nothing is hidden.

float64 by default: the hydraulic mode (~166 Hz, zeta ~ 0.03) and the sqrt near P_s make the pressure
dynamics stiff, pressures are ~1e7 Pa while the position is ~1e-2 m, and float32 drifts by ~1e-2 mm.
"""

from __future__ import annotations

import math

import torch

from ..schemas import EHAPlant
from .base import BatchedPlant


class EHA(BatchedPlant):
    """The electrohydraulic actuator of the paper (section 4.2): servo valve, two chambers, piston [SI]."""

    kind = "eha"
    state_names = ("position_m", "velocity_m_per_s", "p1_Pa", "p2_Pa", "spool_m", "spool_velocity_m_per_s")
    input_unit = "A"
    output_unit = "m"
    display_unit = "mm"
    display_scale = 1e3
    fault_names = ("sqrt_negative", "pressure_out_of_range", "volume_nonpositive")

    def __init__(self, params: EHAPlant):
        self.p = params
        self.Co = params.C_d * params.W / math.sqrt(params.rho)
        self.inv_m_p = 1.0 / params.m_p  # 1/kg

    def rest_state(self, batch, dtype, device):
        x = torch.zeros(batch, 6, dtype=dtype, device=device)
        x[:, 2] = x[:, 3] = 0.5 * (self.p.P_s + self.p.P_r)
        return x

    def _root(self, arg: torch.Tensor) -> torch.Tensor:
        if self.p.orifice_law == "signed":
            return torch.sign(arg) * torch.sqrt(torch.abs(arg))
        return torch.sqrt(torch.clamp(arg, min=0.0))

    def derivative(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return torch.stack(self.derivative_parts(x.unbind(dim=1), u), dim=1)

    def derivative_parts(self, s: tuple[torch.Tensor, ...], u: torch.Tensor) -> tuple[torch.Tensor, ...]:
        p = self.p
        xp, vp, p1, p2, xs, vs = s
        opening = xs >= 0
        arg1 = torch.where(opening, p.P_s - p1, p1 - p.P_r)
        arg2 = torch.where(opening, p2 - p.P_r, p.P_s - p2)
        gain = self.Co * xs
        q1 = gain * self._root(2.0 * arg1)
        q2 = gain * self._root(2.0 * arg2)
        V1 = p.V0 + p.A_p * xp
        V2 = p.V0 - p.A_p * xp
        leak = p.C_i * (p1 - p2)
        # one division per evaluation instead of three (beta/V1, beta/V2, /m_p): a division costs what ten
        # multiplications do and bounds the compiled kernel's speed (+18 % traj-steps/s, measured)
        beta_v1v2 = p.beta / (V1 * V2)  # Pa/m^6: beta / V1 = beta_v1v2 * V2
        dp1 = beta_v1v2 * V2 * (q1 - p.A_p * vp - leak - p.C_e * p1)
        dp2 = beta_v1v2 * V1 * (-q2 + p.A_p * vp + leak - p.C_e * p2)
        acc = (-p.b_p * vp - p.k_p * xp + p.A_p * (p1 - p2)) * self.inv_m_p
        w = p.omega_n
        acc_s = -2.0 * p.zeta * w * vs - w * w * xs + p.k_b * w * w * u
        return vp, acc, dp1, dp2, vs, acc_s

    def fault_masks(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.fault_masks_parts(x.unbind(dim=1))

    def fault_masks_parts(self, s: tuple[torch.Tensor, ...]) -> dict[str, torch.Tensor]:
        p = self.p
        xp, _, p1, p2, xs, _ = s
        opening = xs >= 0
        arg1 = torch.where(opening, p.P_s - p1, p1 - p.P_r)
        arg2 = torch.where(opening, p2 - p.P_r, p.P_s - p2)
        return {
            "sqrt_negative": (arg1 < 0) | (arg2 < 0),
            "pressure_out_of_range": (p1 < p.P_r) | (p1 > p.P_s) | (p2 < p.P_r) | (p2 > p.P_s),
            "volume_nonpositive": (p.A_p * torch.abs(xp)) >= p.V0,
        }
