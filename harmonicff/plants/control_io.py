"""python-control interop: a `control.nlsys` (NonlinearIOSystem) as a harmonicff plant, and an exported
feedforward played through `control.input_output_response`.

A plant class for a recipe (`kind = "python"`, `target = "my_module:MyPlant"`) subclasses
`NonlinearIOPlant` and sets `system` and the units; or build one in Python with
`NonlinearIOPlant(system, input_unit="V", output_unit="rad", display_unit="deg", display_scale=180 / pi)`.
The system must be continuous-time, time-invariant (harmonicff calls its dynamics at t = 0), single input,
single output, and its output must not depend on u directly (harmonicff's output is y(x)).

Its dynamics run in numpy: harmonicff calls them once per RK4 stage for the whole batch when they accept
a state of shape (n, B) and an input of shape (1, B) and give what a per-trajectory call gives (checked
on construction, `vectorised`), else once per trajectory, which is slower. Use the eager backend.
python-control is an optional dependency (`pip install control`).
"""

from __future__ import annotations

import numpy as np
import torch

from ..errors import UserError
from ..units import check_display, display_scale_between
from .base import BatchedPlant


class NonlinearIOPlant(BatchedPlant):
    """A python-control `nlsys` as a batched harmonicff plant [the system's own SI units]."""

    kind = "python"
    system = None  # a subclass may set the nlsys here instead of passing it
    display_scale = None  # a subclass or the constructor may set it; else it follows from the units

    def __init__(
        self,
        system=None,
        *,
        input_unit: str | None = None,
        output_unit: str | None = None,
        display_unit: str | None = None,
        display_scale: float | None = None,
        params: dict | None = None,
    ):
        sys_ = system if system is not None else type(self).system
        if sys_ is None:
            raise ValueError("NonlinearIOPlant needs a control.nlsys: pass it, or set `system` on the subclass")
        for name in ("dynamics", "output", "nstates", "ninputs", "noutputs", "isctime"):
            if not hasattr(sys_, name):
                raise ValueError(f"{sys_!r} is not a python-control NonlinearIOSystem (it has no {name!r})")
        if not sys_.isctime():
            raise ValueError(f"{sys_.name}: a discrete-time system; harmonicff integrates continuous-time plants")
        if sys_.ninputs != 1 or sys_.noutputs != 1 or sys_.nstates < 1:
            raise ValueError(
                f"{sys_.name}: harmonicff needs one input, one output and at least one state; it has "
                f"{sys_.ninputs} input(s), {sys_.noutputs} output(s), {sys_.nstates} state(s)"
            )
        self.system = sys_
        self.params = dict(params or {})
        self.state_names = tuple(sys_.state_labels)
        for name, value in (
            ("input_unit", input_unit),
            ("output_unit", output_unit),
            ("display_unit", display_unit),
            ("display_scale", display_scale),
        ):
            if value is not None:
                setattr(self, name, value)
        if not self.input_unit or not self.output_unit:
            raise ValueError(f"{sys_.name}: give input_unit and output_unit (SI), e.g. 'V' and 'rad'")
        self.display_unit = self.display_unit or self.output_unit
        if self.display_scale is None:
            self.display_scale = display_scale_between(self.output_unit, self.display_unit) or 1.0
        check_display(self.output_unit, self.display_unit, self.display_scale)
        self._check_no_feedthrough()
        self.vectorised = self._accepts_batches()

    def identity(self) -> str:
        return f"{type(self).__module__}.{type(self).__qualname__}:{self.system.name}:{self.params!r}"

    # ------------------------------------------------------------------------------ the system's calls
    def _dynamics(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """dx/dt of one state vector (n,) and input (1,), through python-control's own call."""
        return np.asarray(self.system.dynamics(0.0, x, u, self.params or None), dtype=np.float64)

    def _dynamics_batch(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """dx/dt of states (n, B) and inputs (1, B): the system's update function called on the batch
        (python-control's `dynamics` flattens its arguments, so it cannot take one)."""
        params = {**(self.system.params or {}), **self.params}
        return np.asarray(self.system.updfcn(0.0, x, u, params), dtype=np.float64)

    def _output(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.asarray(self.system.output(0.0, x, u, self.params or None), dtype=np.float64)

    def _output_batch(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        params = {**(self.system.params or {}), **self.params}
        return np.asarray(self.system.outfcn(0.0, x, u, params), dtype=np.float64)

    def _probe_states(self, batch: int) -> tuple[np.ndarray, np.ndarray]:
        rng = np.random.default_rng(0)
        return rng.normal(scale=0.1, size=(self.n_states, batch)), rng.normal(scale=0.1, size=(1, batch))

    def _check_no_feedthrough(self) -> None:
        x, u = self._probe_states(1)
        y0, y1 = self._output(x[:, 0], u[:, 0]), self._output(x[:, 0], u[:, 0] + 1.0)
        if not np.array_equal(y0, y1):
            raise ValueError(f"{self.system.name}: its output depends on u directly; harmonicff needs y = h(x)")

    def _accepts_batches(self) -> bool:
        """Whether the dynamics take (n, B) states and (1, B) inputs and give the per-trajectory values."""
        x, u = self._probe_states(3)
        one = np.stack([self._dynamics(x[:, b], u[:, b]).reshape(-1) for b in range(3)], axis=1)
        y_one = np.array([self._output(x[:, b], u[:, b]).reshape(-1)[0] for b in range(3)])
        if self.system.updfcn is None or self.system.outfcn is None:
            return False
        try:
            many = self._dynamics_batch(x, u)
            y_many = self._output_batch(x, u).reshape(-1)
        except Exception:  # a system written for one state vector: looped over the batch instead
            return False
        return (
            many.shape == one.shape
            and y_many.shape == y_one.shape
            and bool(np.allclose(many, one, rtol=1e-12, atol=0.0))
            and bool(np.allclose(y_many, y_one, rtol=1e-12, atol=0.0))
        )

    # ------------------------------------------------------------------------- the plant protocol
    def derivative(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        xn = x.detach().cpu().numpy().T  # (n, B)
        un = u.detach().cpu().numpy()[None, :]  # (1, B)
        if self.vectorised:
            dx = self._dynamics_batch(xn, un).reshape(self.n_states, -1)
        else:
            dx = np.stack([self._dynamics(xn[:, b], un[:, b]).reshape(-1) for b in range(xn.shape[1])], axis=1)
        return torch.as_tensor(dx.T.copy(), dtype=x.dtype, device=x.device)

    def output(self, x: torch.Tensor) -> torch.Tensor:
        xn = x.detach().cpu().numpy().T
        zero = np.zeros((1, xn.shape[1]))
        if self.vectorised:
            y = self._output_batch(xn, zero).reshape(-1)
        else:
            y = np.array([self._output(xn[:, b], zero[:, b]).reshape(-1)[0] for b in range(xn.shape[1])])
        return torch.as_tensor(y, dtype=x.dtype, device=x.device)

    def jacobian_at_rest(self) -> np.ndarray:
        """df/dx at rest with u = 0, by central differences (the system runs in numpy, not autograd)."""
        x0 = self.rest_state(1, torch.float64, "cpu")[0].numpy()
        n = self.n_states
        h = 1e-6 * np.maximum(1.0, np.abs(x0))
        jac = np.empty((n, n))
        for j in range(n):
            e = np.zeros(n)
            e[j] = h[j]
            up = self._dynamics(x0 + e, np.zeros(1)).reshape(-1)
            down = self._dynamics(x0 - e, np.zeros(1)).reshape(-1)
            jac[:, j] = (up - down) / (2 * h[j])
        return jac


def _one_period(t_s, u, periods) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, u) as float arrays; UserError unless they are one evenly sampled period from 0 of finite
    values and `periods` is a whole number >= 1. play_periodic uses only t_s[1] - t_s[0]: times out of
    order or unevenly spaced played another signal than the file's, without a word."""
    try:
        t_s, u = np.asarray(t_s, dtype=np.float64), np.asarray(u, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise UserError(f"play_periodic: t_s and u must be arrays of numbers ({exc})") from None
    if t_s.ndim != 1 or u.shape != t_s.shape or len(t_s) < 2:
        raise UserError(f"play_periodic: t_s and u must be 1-D of one length >= 2, got {t_s.shape} and {u.shape}")
    if not (np.isfinite(t_s).all() and np.isfinite(u).all()):
        raise UserError("play_periodic: t_s and u hold NaN or inf")
    dt = np.diff(t_s)
    if t_s[0] != 0 or not (dt > 0).all() or np.ptp(dt) > 1e-9 * dt.mean():
        raise UserError("play_periodic: t_s must be evenly spaced and increasing from 0 (the CSV's t_s column)")
    if isinstance(periods, bool) or not isinstance(periods, int | np.integer) or periods < 1:
        raise UserError(f"play_periodic: periods must be a whole number >= 1, got {periods!r}")
    return t_s, u


def play_periodic(system, t_s: np.ndarray, u: np.ndarray, periods: int, params: dict | None = None, **solve_ivp):
    """Play one period of an input (as `harmonicff export` writes it) `periods` times back to back through
    `control.input_output_response`, from rest, and return the last period's (t [s], y).

    Parameters
    ----------
    system : a python-control system with one input and one output
    t_s : the samples' times over one period [s], evenly spaced from 0 (the CSV's t_s column)
    u : the input at t_s [the system's input unit]
    periods : how many periods are played (the last one is returned; settling happens before it)
    solve_ivp : passed to scipy's solve_ivp through python-control (e.g. rtol, atol, max_step)
    """
    import control

    t_s, u = _one_period(t_s, u, periods)
    n = len(t_s)
    dt = t_s[1] - t_s[0]
    t_all = np.arange(periods * n + 1) * dt
    u_all = np.append(np.tile(u, periods), u[0])  # the period closes where the next one starts
    res = control.input_output_response(
        system, t_all, u_all, X0=0.0, params=params or {}, solve_ivp_kwargs=solve_ivp or None
    )
    y = np.asarray(res.outputs).reshape(-1)
    return t_all[-n - 1 : -1] - t_all[-n - 1], y[-n - 1 : -1]
