"""The batched plant protocol every simulator in harmonicff implements.

A plant is a parametrised ODE  dx/dt = f(x, u)  with a scalar input u and a scalar measured output y = h(x),
evaluated on torch tensors whose first axis is the sample (trajectory) axis. Plants have no side effects:
faults (a sqrt argument below zero, a pressure out of range) are reported by `fault_masks` for the
integrator to count; nothing is clipped silently.
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import numpy as np
import torch


@runtime_checkable
class PlantProtocol(Protocol):
    """What a user's plant class must have (subclassing BatchedPlant gives all but `derivative`).

    Optional besides: `fault_names` and `fault_masks(x)` (boolean masks of impossible states, counted
    per trajectory), and `derivative_parts(s, u)` / `fault_masks_parts(s)` on the state's components.
    """

    state_names: tuple[str, ...]  # the state's names; its size is their number
    input_unit: str  # the input's unit, e.g. 'V'
    output_unit: str  # the output's SI unit, e.g. 'm'
    display_unit: str  # the unit of reports, e.g. 'mm'
    display_scale: float  # y[display] = y[SI] * display_scale

    def rest_state(self, batch: int, dtype: torch.dtype, device) -> torch.Tensor:
        """Initial states (B, n)."""

    def derivative(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """dx/dt for x (B, n) and u (B,), torch."""

    def output(self, x: torch.Tensor) -> torch.Tensor:
        """The measured y (B,)."""


def protocol_gaps(plant) -> list[str]:
    """The members of PlantProtocol a plant lacks, each with what it must be."""
    doc = {n: f.__doc__ for n, f in vars(PlantProtocol).items() if callable(f) and not n.startswith("_")}
    names = [*PlantProtocol.__annotations__, "rest_state", "derivative", "output"]
    return [f"{n} ({doc.get(n) or PlantProtocol.__annotations__[n]})" for n in names if not hasattr(plant, n)]


class BatchedPlant:
    """Base class of every simulator: subclasses set the class attributes and implement `derivative` (and
    `output`, if y is not the first state).

    A plant may also implement `derivative_parts` / `fault_masks_parts` on the state's components (a tuple
    of (B,) tensors). The integrator uses those when present: each component is then a contiguous array,
    which a compiled kernel vectorises, where the columns of a (B, n) state are strided and it does not.
    """

    kind: str = ""
    state_names: tuple[str, ...] = ()
    input_unit: str = ""
    output_unit: str = ""  # SI unit of y
    display_unit: str = ""  # unit used in reports
    display_scale: float = 1.0  # y[display] = y[SI] * display_scale
    fault_names: tuple[str, ...] = ()

    @property
    def n_states(self) -> int:
        return len(self.state_names)

    def identity(self) -> str:
        """What makes two plants the same equations: a compiled kernel is cached under it."""
        return f"{type(self).__module__}.{type(self).__qualname__}:{getattr(self, 'p', None)!r}"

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


class UserPlant(BatchedPlant):
    """A user's plant class wrapped once, so the integrator calls every plant the same way: what the class
    defines is used, what it lacks (components, fault masks, the step limit) comes from BatchedPlant."""

    def __init__(self, inner, kind: str = "python"):
        self.inner = inner
        self.kind = getattr(inner, "kind", "") or kind
        self.state_names = tuple(inner.state_names)
        self.fault_names = tuple(getattr(inner, "fault_names", ()))
        for name in ("input_unit", "output_unit", "display_unit"):
            setattr(self, name, str(getattr(inner, name, "")))
        self.display_scale = float(getattr(inner, "display_scale", 1.0))
        for name in ("derivative_parts", "fault_masks", "fault_masks_parts", "rk4_stable_dt", "jacobian_at_rest"):
            if hasattr(inner, name):
                setattr(self, name, getattr(inner, name))

    def rest_state(self, batch, dtype, device):
        if hasattr(self.inner, "rest_state"):
            return self.inner.rest_state(batch, dtype, device)
        return super().rest_state(batch, dtype, device)

    def derivative(self, x, u):
        return self.inner.derivative(x, u)

    def output(self, x):
        return self.inner.output(x) if hasattr(self.inner, "output") else super().output(x)

    def identity(self) -> str:
        cls = type(self.inner)
        return f"{cls.__module__}.{cls.__qualname__}:{sorted(vars(self.inner).items())!r}"

    def __getattr__(self, name):  # anything else the class offers (its parameters, an analytic input)
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)


def as_batched(plant) -> BatchedPlant:
    """The plant as the integrator calls it: a BatchedPlant as it is, anything else wrapped in UserPlant."""
    return plant if isinstance(plant, BatchedPlant) else UserPlant(plant)
