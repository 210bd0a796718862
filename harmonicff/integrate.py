"""Batched fixed-step RK4 over whole periods of a periodic input: the step kernels and one period.

The RK4 combinations run on the plant's state as components (one (B,) row each), eager or compiled
(`step_function`); `rk4_period` advances a batch by one period and samples its output. Running to
steady state is `settling`'s, the inputs are `periodic_input`'s.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable

import numpy as np
import torch

from .periodic_input import PeriodicInput
from .plants.base import BatchedPlant, as_batched

DTYPES = {"float64": torch.float64, "float32": torch.float32}


def fault_masks_of_parts(plant: BatchedPlant) -> Callable:
    """The plant's fault masks on the state's components, as a tuple in `plant.fault_names` order."""
    names = plant.fault_names

    def masks(s):
        every = plant.fault_masks_parts(s)  # once per state, not once per name (eager runs every call)
        return tuple(every[n] for n in names)

    return masks


def make_step(plant: BatchedPlant, dt: float, components: bool):
    """One RK4 step, with the plant's fault masks accumulated into `counts` (a tuple of int tensors).

    The plant always sees its state as components. `components=True`: the state is a tuple of (B,) rows
    and the RK4 combinations run per row, so every array a compiled kernel reads or writes is contiguous
    and inductor vectorises it (on the strided columns of a (B, n) state it emits a scalar loop).
    `components=False`: the state is one (n, B) tensor and each combination is one operation, which is
    what eager wants (per row, eager pays a call per component). Figures: docs/results/bench.md.
    """
    plant = as_batched(plant)
    f = plant.derivative_parts
    masks_of = fault_masks_of_parts(plant)
    half = 0.5 * dt
    sixth = dt / 6.0
    if components:
        rate, rows_of = f, tuple

        def each(fn, *xs):
            return tuple(map(fn, *xs))
    else:

        def rate(x, u):
            return torch.stack(f(x.unbind(dim=0), u), dim=0)

        def rows_of(x):
            return x.unbind(dim=0)

        def each(fn, *xs):
            return fn(*xs)

    def step(x, u0, uh, u1, counts):
        k1 = rate(x, u0)
        k2 = rate(each(lambda a, b: a + half * b, x, k1), uh)
        k3 = rate(each(lambda a, b: a + half * b, x, k2), uh)
        k4 = rate(each(lambda a, b: a + dt * b, x, k3), u1)
        x = each(lambda a, b1, b2, b3, b4: a + sixth * (b1 + 2.0 * b2 + 2.0 * b3 + b4), x, k1, k2, k3, k4)
        if counts:  # empty when the caller does not count faults
            counts = tuple(c + m for c, m in zip(counts, masks_of(rows_of(x)), strict=True))
        return x, counts

    return step


# RK4 steps fused into one compiled call. Two: the per-call overhead is paid half as often as with one, and
# the vectorised loop body still fits the registers and L1; from three on, gcc spills the temporaries of the
# fused steps to the stack and the kernel slows down (docs/results/bench.md, "Steps per call").
STEPS_PER_CALL = 2


def steps_per_call(stride: int, backend: str) -> int:
    """Steps one call of the step function advances: 1 for eager, else the largest divisor of the
    output stride up to STEPS_PER_CALL, so every output sample falls on a call boundary."""
    if backend == "eager":
        return 1
    return max(k for k in range(1, STEPS_PER_CALL + 1) if stride % k == 0)


def make_multistep(plant: BatchedPlant, dt: float, k: int, components: bool = False):
    """k RK4 steps in one function of (x, rows, counts): x is the state (n, B), one row per component,
    rows (2k+1, B) the input at the k steps' half-step times, counts the fault counters. Compiled (with
    `components`, see make_step), the k steps fuse into one vectorised loop over the batch: the state
    stays in registers between steps and the per-call overhead is paid once per k steps."""
    step = make_step(plant, dt, components)

    def multistep(x, rows, counts):
        s = tuple(x.unbind(dim=0)) if components else x
        for j in range(k):
            s, counts = step(s, rows[2 * j], rows[2 * j + 1], rows[2 * j + 2], counts)
        return (torch.stack(s, dim=0) if components else s), counts

    return multistep


def make_multistep_synth(plant: BatchedPlant, dt: float, k: int, components: bool = False):
    """k RK4 steps in one function of (x, feats, basis_rows, counts) that synthesises its own input from
    the features (F, B), u_h = sum_j basis_rows[h, j] feats[j] in a fixed order (bitwise the same as
    MultisineInput.half_step_table), so no (2N, B) input table is built, copied or held in memory."""
    advance = make_multistep(plant, dt, k, components)

    def multistep(x, feats, basis_rows, counts):
        # row by row into registers: through one (2k+1, B) tensor (shared with half_step_table) the
        # kernel would write and read that tensor back every call
        us = []
        for h in range(2 * k + 1):
            u = basis_rows[h, 0] * feats[0]
            for j in range(1, feats.shape[0]):
                u = u + basis_rows[h, j] * feats[j]
            us.append(u)
        return advance(x, us, counts)

    return multistep


_COMPILED: dict = {}


def step_function(plant: BatchedPlant, dt: float, backend: str = "eager", k: int = 1, synth: bool = False):
    """The k-step RK4 function for a backend: 'eager' torch, or 'compile' (torch.compile, dynamic batch size).

    Compiled functions are cached per plant parameters, step and k, so a process compiles once (5-30 s,
    less when inductor's on-disk cache has it) and then runs every batch size without recompiling.
    """
    make = make_multistep_synth if synth else make_multistep
    if backend == "eager":
        return make(plant, dt, k)
    if backend != "compile":
        raise ValueError(f"unknown solver backend {backend!r}; use 'eager' or 'compile'")
    key = (as_batched(plant).identity(), float(dt), k, synth)
    if key not in _COMPILED:
        # dynamic_threads: a parallel loop whatever batch the first call has. Without it inductor decides
        # from the first call's size, and its on-disk cache hands a kernel first compiled for a small
        # batch, single-threaded, to every later process
        compiled = torch.compile(
            make(plant, dt, k, components=True), dynamic=True, options={"cpp.dynamic_threads": True}
        )
        _COMPILED[key] = compiled
    return _COMPILED[key]


def kernel_tracing(backend: str):
    """The context the compiled step functions are called in (rk4_period enters it once a period).

    The plant's parameters and the step are constants of a compiled kernel (it is cached per their
    values): traced as such, not as float inputs that every call wraps in tensors again, which is most of
    a call's cost when the batch is small (the pool's stragglers). Same numbers, bit for bit. Dynamo
    traces on a kernel's first call and on a call its guards refuse, so the setting must hold around
    every call; entered once a period, its cost is not paid at each of the period's calls."""
    return torch._dynamo.config.patch(specialize_float=True) if backend == "compile" else contextlib.nullcontext()


def rk4_period(
    plant: BatchedPlant,
    x: torch.Tensor,
    table: torch.Tensor,
    *,
    dt: float,
    stride: int,
    faults: dict[str, torch.Tensor] | None = None,
    backend: str = "eager",
    basis: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Integrate one period; return the final state (B, n) and y sampled every `stride` steps (B, N/stride).

    `table` is the input at the 2N half steps (2N, B); or, when `basis` (2N+1, F) is given, the
    features (F, B) the kernel synthesises the input from. `faults`, when given, accumulates
    per-trajectory step counts of each plant fault mask.
    """
    plant = as_batched(plant)
    synth = basis is not None
    n = (basis.shape[0] - 1 if synth else table.shape[0]) // 2
    k = steps_per_call(stride, backend)
    advance = step_function(plant, dt, backend, k, synth)
    names = plant.fault_names if faults is not None else ()
    counts = tuple(faults[nm] for nm in names)
    xs = x.T.contiguous()  # (n, B): one contiguous row per state component, what the kernel reads
    single = backend == "compile" and xs.shape[1] == 1
    if single:  # dynamo specialises a batch of 1 and would compile the kernel again: run it as 2
        xs, table = xs.expand(-1, 2).contiguous(), table.expand(-1, 2).contiguous()
        counts = tuple(c.expand(2).contiguous() for c in counts)
    ys = []
    with kernel_tracing(backend):
        for s in range(0, n, k):
            if s % stride == 0:
                ys.append(plant.output(xs.T))
            if synth:
                xs, counts = advance(xs, table, basis[2 * s : 2 * s + 2 * k + 1], counts)
                continue
            if s + k < n:
                rows = table[2 * s : 2 * s + 2 * k + 1]
            else:  # the period's last call ends where the table starts again
                rows = torch.cat([table[2 * s :], table[:1]])
            xs, counts = advance(xs, rows, counts)
    y = torch.stack(ys, dim=1)
    x = xs.T.contiguous()
    if single:
        x, y, counts = x[:1], y[:1], tuple(c[:1] for c in counts)
    for nm, c in zip(names, counts, strict=True):
        faults[nm].copy_(c)
    return x, y


def simulate_periods(
    plant: BatchedPlant,
    inp: PeriodicInput,
    *,
    dt_s: float,
    steps_per_period: int,
    periods: int,
    samples_per_period: int,
    dtype: torch.dtype = torch.float64,
    device: str = "cpu",
    x0: torch.Tensor | None = None,
    backend: str = "eager",
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Simulate a fixed number of periods from rest (or x0), recording everything.

    Returns y (B, periods * samples_per_period) [SI], the final state and per-trajectory fault counts.
    """
    plant = as_batched(plant)
    stride = steps_per_period // samples_per_period
    idx = torch.arange(inp.rows, device=device)
    table = inp.half_step_table(idx)
    x = plant.rest_state(inp.rows, dtype, device) if x0 is None else x0.to(dtype=dtype, device=device)
    faults = {n: torch.zeros(inp.rows, dtype=torch.int32, device=device) for n in plant.fault_names}
    ys = []
    for _ in range(periods):
        x, yp = rk4_period(plant, x, table, dt=dt_s, stride=stride, faults=faults or None, backend=backend)
        ys.append(yp)
    y = torch.cat(ys, dim=1).cpu().numpy().astype(np.float64)
    return y, x.cpu().numpy().astype(np.float64), {n: c.cpu().numpy() for n, c in faults.items()}
