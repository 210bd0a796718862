"""The batched plant protocol every simulator in harmonicff implements.

A plant is a parametrised ODE  dx/dt = f(x, u)  with a scalar input u and a scalar measured output y = h(x),
evaluated on torch tensors whose first axis is the sample (trajectory) axis. Plants have no side effects:
faults (a sqrt argument below zero, a pressure out of range) are reported by `fault_masks` for the
integrator to count; nothing is clipped silently.
"""

from __future__ import annotations

import math

import numpy as np
import torch


class BatchedPlant:
    """Base class: subclasses set the class attributes and implement `derivative` and `output`.

    A plant may also implement `derivative_parts` / `fault_masks_parts` on the state's components (a tuple
    of (B,) tensors). The integrator uses those when present: each component is then a contiguous array,
    which a compiled kernel vectorises, where the columns of a (B, n) state are strided and it does not.
    """

    kind: str = ""
    state_names: tuple[str, ...] = ()
    input_name: str = "u"
    input_unit: str = ""
    output_name: str = "y"
    output_unit: str = ""  # SI unit of y
    display_unit: str = ""  # unit used in reports
    display_scale: float = 1.0  # y[display] = y[SI] * display_scale
    fault_names: tuple[str, ...] = ()
    preferred_dtype: torch.dtype = torch.float64

    @property
    def n_states(self) -> int:
        return len(self.state_names)

    def rest_state(self, batch: int, dtype: torch.dtype, device: torch.device | str) -> torch.Tensor:
        """Initial state of every trajectory (at rest), shape (batch, n_states)."""
        return torch.zeros(batch, self.n_states, dtype=dtype, device=device)

    def derivative(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        """dx/dt (B, n) for the state x (B, n) and the input u (B,), SI."""
        raise NotImplementedError

    def derivative_parts(self, s: tuple[torch.Tensor, ...], u: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """dx/dt as components: the same as `derivative`, for the state given as n tensors (B,)."""
        return tuple(self.derivative(torch.stack(s, dim=1), u).unbind(dim=1))

    def output(self, x: torch.Tensor) -> torch.Tensor:
        """Measured output y (B,): the first state unless a plant says otherwise."""
        return x[:, 0]

    def fault_masks(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """Per-trajectory boolean masks of physically impossible states (empty for plants with none)."""
        return {}

    def fault_masks_parts(self, s: tuple[torch.Tensor, ...]) -> dict[str, torch.Tensor]:
        """`fault_masks` for the state given as n tensors (B,)."""
        return self.fault_masks(torch.stack(s, dim=1))

    # ------------------------------------------------------------------ linearisation and step limits
    def jacobian_at_rest(self) -> np.ndarray:
        """df/dx at the rest state with u = 0, by autograd in float64."""
        x0 = self.rest_state(1, torch.float64, "cpu")[0]
        u0 = torch.zeros(1, dtype=torch.float64)

        def f(x: torch.Tensor) -> torch.Tensor:
            return self.derivative(x[None, :], u0)[0]

        return torch.autograd.functional.jacobian(f, x0).numpy()

    def rk4_stable_dt(self) -> float:
        """Largest step [s] for which RK4 is stable on every stable linearised mode at rest."""
        lam = np.linalg.eigvals(self.jacobian_at_rest())
        lam = lam[(lam.real <= 0) & (np.abs(lam) > 0)]
        if lam.size == 0:
            return math.inf

        def stable(dt: float) -> bool:
            z = lam * dt
            r = 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24
            return bool(np.all(np.abs(r) <= 1 + 1e-12))

        lo, hi = 0.0, 4.0 / np.max(np.abs(lam))
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if stable(mid) else (lo, mid)
        return lo

    def fastest_mode_hz(self) -> float:
        """|lambda|/(2 pi) of the fastest linearised mode at rest [Hz]."""
        lam = np.linalg.eigvals(self.jacobian_at_rest())
        return float(np.max(np.abs(lam)) / (2 * math.pi))
