"""Batched fixed-step RK4 to periodic steady state.

Every input is periodic in T0 = 1/f0 and the step divides T0 into N whole steps, so the input needed by
RK4 (at t, t + dt/2, t + dt) is a table of 2N half-step values per trajectory, computed once per period
for the trajectories still running. A trajectory runs period by period until the largest
period-to-period change of its output falls below `settle_tol` (after `min_settle_periods`), then
`record_periods` whole periods are kept at `record_samples_per_period` samples each. One that has not
settled after `max_settle_periods` is recorded anyway and flagged `converged = False`; one whose state
becomes non-finite is stopped and flagged `diverged`. Finished trajectories leave the batch, so a chunk
costs what its slowest trajectory needs, not chunk size x worst case.

Presettling (`presettle_factor` c > 1) first settles each trajectory at the step c dt, whose half-step
grid is every c-th point of the fine one, then continues at dt; see `settle_chunk`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial

import numpy as np
import torch

from .plants.base import BatchedPlant
from .spectral import synthesis_matrix

DTYPES = {"float64": torch.float64, "float32": torch.float32}


class PeriodicInput:
    """A batch of periodic inputs, evaluated on the half-step grid of one period."""

    rows: int

    def half_step_table(self, idx: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        """Input values (2N, len(idx)) at t = h dt / 2, h = 0..2N-1, for the selected trajectories."""
        raise NotImplementedError


class MultisineInput(PeriodicInput):
    """Inputs given by packed grid features (S, 2H+1): u = B(t) @ features."""

    def __init__(self, features, harmonics: int, steps_per_period: int, dtype, device):
        self.features = torch.as_tensor(np.asarray(features), dtype=dtype, device=device)
        self.rows = self.features.shape[0]
        th = 2 * math.pi * np.arange(2 * steps_per_period) / (2 * steps_per_period)
        self.basis = torch.as_tensor(synthesis_matrix(harmonics, th), dtype=dtype, device=device)
        # (2N+1, F): the half-step basis with t = T0 appended, what a compiled kernel synthesises u from
        self.basis_closed = torch.cat([self.basis, self.basis[:1]]).contiguous()

    def half_step_table(self, idx):
        # elementwise sum, not a matmul: each trajectory's table is then bitwise independent of the
        # batch it is computed in (BLAS kernels may block differently for different batch shapes)
        f = self.features[idx]
        out = self.basis[:, :1] * f[None, :, 0]
        for j in range(1, f.shape[1]):
            out = out + self.basis[:, j : j + 1] * f[None, :, j]
        return out


class SampledInput(PeriodicInput):
    """Inputs given directly as half-step samples (S, 2N) of one period (e.g. the full analytic c(v))."""

    def __init__(self, table, dtype, device):
        self.table = torch.as_tensor(np.asarray(table), dtype=dtype, device=device)
        self.rows = self.table.shape[0]

    def half_step_table(self, idx):
        return self.table[idx].T


@dataclass
class ChunkResult:
    """Steady state of one chunk of trajectories (numpy, CPU)."""

    y: np.ndarray  # (B, record_periods * samples_per_period) measured output, SI
    settle_periods: np.ndarray  # (B,) periods run before the first recorded one
    converged: np.ndarray  # (B,) bool: settled below tolerance
    diverged: np.ndarray  # (B,) bool: state became non-finite
    change: np.ndarray  # (B,) period-to-period change at the settling check, SI
    faults: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (B,) int32 step counts
    final_state: np.ndarray | None = None  # (B, n_states)
    presettle_periods: np.ndarray | None = None  # (B,) coarse-step periods run before the fine ones
    presettle_rejected: np.ndarray | None = None  # (B,) bool: coarse run diverged or ended on a fault; rerun at dt


def derivative_of_parts(plant) -> Callable:
    """dx/dt on the state's components (a tuple of (B,) tensors): the plant's own `derivative_parts`, or,
    for a plant (e.g. a user's class) with only `derivative`, BatchedPlant's, which stacks the state."""
    return getattr(plant, "derivative_parts", None) or partial(BatchedPlant.derivative_parts, plant)


def fault_masks_of_parts(plant) -> Callable:
    """The plant's fault masks on the state's components, as a tuple in `plant.fault_names` order."""
    names = plant.fault_names
    parts = getattr(plant, "fault_masks_parts", None) or partial(BatchedPlant.fault_masks_parts, plant)
    return lambda s: tuple(parts(s)[n] for n in names)


def make_step(plant: BatchedPlant, dt: float, components: bool):
    """One RK4 step, with the plant's fault masks accumulated into `counts` (a tuple of int tensors).

    The plant always sees its state as components. `components=True`: the state is a tuple of (B,) rows
    and the RK4 combinations run per row, so every array a compiled kernel reads or writes is contiguous
    and inductor vectorises it (on the strided columns of a (B, n) state it emits a scalar loop: 2.3e7
    instead of 7e7 EHA traj-steps/s, measured; stacking the rows for the combinations keeps it at 3.2e7).
    `components=False`: the state is one (n, B) tensor and each combination is one operation, which is
    what eager wants (per row, small eager batches ran 33 % slower).
    """
    f = derivative_of_parts(plant)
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
            counts = tuple(c + m.to(c.dtype) for c, m in zip(counts, masks_of(rows_of(x)), strict=True))
        return x, counts

    return step


# RK4 steps fused into one compiled call. Two: the per-call overhead is paid half as often as with one, and
# the vectorised loop body still fits the registers and L1; from three on, gcc spills the temporaries of the
# fused steps to hundreds of kB of stack and the kernel falls to a third of its speed (EHA, measured:
# 7.2e7, 7.5e7 and 2.1e7 traj-steps/s for k = 1, 2, 3 at a batch of 100 000).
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
        # row by row into registers; a version through one (2k+1, B) tensor (shared with half_step_table)
        # ran at 1.55e7 instead of 2.3e7 traj-steps/s at a batch of 100 000 (the scalar kernel, one bench run)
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
    key = (plant.kind, repr(getattr(plant, "p", None)), float(dt), k, synth)
    if key not in _COMPILED:
        # dynamic_threads: a parallel loop whatever batch the first call has. Without it inductor decides
        # from the first call's size, and its on-disk cache hands a kernel first compiled for a small
        # batch, single-threaded, to every later process (measured: 1.2e7 instead of 2.0e7 traj-steps/s)
        _COMPILED[key] = torch.compile(
            make(plant, dt, k, components=True), dynamic=True, options={"cpp.dynamic_threads": True}
        )
    return _COMPILED[key]


def synthesises_input(inp: PeriodicInput, backend: str) -> bool:
    """Whether the kernel for `backend` computes `inp` itself from its features (a compiled kernel and a
    multisine) rather than reading a (2N, B) half-step table."""
    return backend == "compile" and isinstance(inp, MultisineInput)


def rk4_period(
    plant: BatchedPlant,
    x: torch.Tensor,
    table: torch.Tensor,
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


def settle_chunk(
    plant: BatchedPlant,
    inp: PeriodicInput,
    *,
    dt_s: float,
    steps_per_period: int,
    settle_tol: float,
    min_settle_periods: int,
    max_settle_periods: int,
    record_periods: int,
    record_samples_per_period: int,
    dtype: torch.dtype = torch.float64,
    device: str = "cpu",
    x0: torch.Tensor | None = None,
    on_period: Callable[[int], None] | None = None,
    backend: str = "eager",
    pool: int | None = None,
    presettle_factor: int = 1,
    presettle_tol: float | None = None,
    check_every: int | None = None,
) -> ChunkResult:
    """Run every trajectory of `inp` to periodic steady state and record whole periods.

    At most `pool` trajectories are integrated at once; as they finish (at period boundaries) the next
    ones in order take their places, so slow-settling trajectories do not leave the batch nearly empty.

    With `presettle_factor` c > 1 a trajectory first runs periods at the step c dt (c times cheaper)
    until its own period-to-period change falls below `presettle_tol` (or `max_settle_periods` such
    periods have run). It then continues at dt, and its first fine period is already checked against the
    last coarse one: when they agree within `settle_tol` that fine period is recorded. Only the fine
    steps count faults. A trajectory whose coarse run diverges, or ends in a state one of the plant's fault
    masks flags, starts again from rest at dt (counted in `presettle_rejected`). The recorded periods are
    always integrated at dt.

    Parameters
    ----------
    plant : the batched plant
    inp : the periodic inputs, one per trajectory
    dt_s, steps_per_period : RK4 step [s] and steps per period (dt_s * steps_per_period = T0)
    settle_tol : period-to-period max |change| of y [SI] below which a trajectory counts as settled
    min_settle_periods, max_settle_periods : bounds on periods run before recording (coarse periods count
        towards the minimum; the maximum bounds the coarse and the fine periods each)
    record_periods, record_samples_per_period : what is kept after settling
    x0 : initial states (B, n_states); default the plant's rest state
    on_period : called after every period with the number of trajectories that finished in it
    backend : 'eager' or 'compile' (see `step_function`)
    pool : most trajectories integrated together (default: all)
    presettle_factor : c, the coarse step's multiple of dt; 1 = no presettling. Must divide
        steps_per_period. Coarse periods are compared with each other and with the first fine one at the
        times both step grids sample (every lcm(stride, c) fine steps).
    presettle_tol : the coarse phase's settling tolerance [SI] (default settle_tol)
    check_every : dt-steps between the samples the settling checks compare (a multiple of the output
        stride; default the stride, i.e. every recorded sample). The virtual rig records every step but
        checks at the recipe's samples, so it settles exactly where simulate does.
    """
    b = inp.rows
    pool = min(pool or b, b)
    stride = steps_per_period // record_samples_per_period
    c = int(presettle_factor)
    if c < 1 or steps_per_period % c:
        raise ValueError(f"presettle_factor {c} must divide the {steps_per_period} steps per period")
    # coarse periods are checked at the times both grids sample: every `check` fine steps, i.e. every
    # check // stride-th recorded sample and every check // c-th coarse step (all of them when c | stride)
    check_every = stride if check_every is None else int(check_every)
    if check_every % stride:
        raise ValueError(f"check_every ({check_every} steps) must be a multiple of the output stride {stride}")
    sub = check_every // stride  # recorded samples per fine check sample
    check = math.lcm(check_every, c)
    every = check // stride
    n_check = steps_per_period // check
    coarse_tol = settle_tol if presettle_tol is None else presettle_tol
    nrec = record_samples_per_period
    full_x0 = None if x0 is None else x0.to(dtype=dtype, device=device)
    y_out = torch.full((b, record_periods * nrec), float("nan"), dtype=dtype, device=device)
    rec_count = torch.zeros(b, dtype=torch.long, device=device)
    periods_run = torch.zeros(b, dtype=torch.long, device=device)
    presettle_periods = torch.zeros(b, dtype=torch.long, device=device)
    presettle_rejected = torch.zeros(b, dtype=torch.bool, device=device)
    masks_of = fault_masks_of_parts(plant) if c > 1 and plant.fault_names else None
    settle_periods = torch.zeros(b, dtype=torch.long, device=device)
    converged = torch.zeros(b, dtype=torch.bool, device=device)
    diverged = torch.zeros(b, dtype=torch.bool, device=device)
    change_at = torch.full((b,), float("nan"), dtype=dtype, device=device)
    final = torch.full((b, plant.n_states), float("nan"), dtype=dtype, device=device)
    faults = {n: torch.zeros(b, dtype=torch.int32, device=device) for n in plant.fault_names}
    ar = torch.arange(nrec, device=device)

    # a compiled kernel synthesises a multisine itself from the features (F, B); otherwise the pool
    # carries its input table (2N, B). Either way the trajectory axis is the second. The coarse step
    # reads every c-th half-step row: the coarse half-step grid is a subset of the fine one.
    synth = synthesises_input(inp, backend)
    basis = inp.basis_closed if synth else None
    basis_c = basis[::c].contiguous() if synth and c > 1 else None
    active = torch.zeros(0, dtype=torch.long, device=device)
    x = torch.zeros(0, plant.n_states, dtype=dtype, device=device)
    rows_per_trajectory = inp.features.shape[1] if synth else 2 * steps_per_period
    table = torch.zeros(rows_per_trajectory, 0, dtype=dtype, device=device)
    prev = torch.zeros(0, nrec, dtype=dtype, device=device)  # the pool's previous period (NaN: none yet)
    nc = 0  # the pool's first nc rows are presettling at the coarse step, the rest run at dt
    queued = 0

    def regroup(active, x, table, prev, queued, order, n_coarse):
        """The pool's rows `order` (the first n_coarse of them still presettling), plus as many newcomers
        as fit, in one new copy of each pool tensor. Newcomers presettle in front when c > 1, else they go
        at the end."""
        k = min(pool - order.numel(), b - queued)
        new = torch.arange(queued, queued + k, device=device)
        x_new = plant.rest_state(k, dtype, device) if full_x0 is None else full_x0[new]
        rows = inp.features[new].T if synth else inp.half_step_table(new)
        front = c > 1
        m = order.numel()

        def along0(t, fresh):
            out = torch.empty((m + k, *t.shape[1:]), dtype=t.dtype, device=device)
            torch.index_select(t, 0, order, out=out[k:] if front else out[:m])
            (out[:k] if front else out[m:]).copy_(fresh)
            return out

        kept = table.index_select(1, order)
        table = torch.cat([rows, kept] if front else [kept, rows], dim=1) if k else kept
        nan = torch.full((k, nrec), float("nan"), dtype=dtype, device=device)
        return (
            along0(active, new),
            along0(x, x_new),
            table,
            along0(prev, nan),
            queued + k,
            n_coarse + (k if front else 0),
        )

    def columns(t, lo, hi):
        t = t[:, lo:hi]
        return t.contiguous() if synth else t  # a compiled kernel gets contiguous features

    active, x, table, prev, queued, nc = regroup(active, x, table, prev, queued, active, 0)
    while active.numel():
        p_all = active.numel()
        keep_coarse = torch.zeros(0, dtype=torch.bool, device=device)
        if nc:
            coarse_rows = table[::c, :nc] if not synth else columns(table, 0, nc)
            xc, yc = rk4_period(plant, x[:nc], coarse_rows, c * dt_s, check // c, None, backend, basis_c)
            ac = active[:nc]
            presettle_periods[ac] += 1
            pc = presettle_periods[ac]
            bad_c = ~(torch.isfinite(xc).all(dim=1) & torch.isfinite(yc).all(dim=1))
            change_c = (yc - prev[:nc, :n_check]).abs().amax(dim=1)
            if masks_of is not None:  # a coarse state the plant flags (a fault) is no start for the fine run
                bad_c |= torch.stack(masks_of(xc.unbind(dim=1)), dim=0).any(dim=0)
            keep_coarse = ~bad_c & ~((pc >= 2) & (change_c < coarse_tol)) & (pc < max_settle_periods)
            if bad_c.any():  # start again from rest (or x0) at the fine step, with no previous period
                presettle_rejected[ac[bad_c]] = True
                rest = plant.rest_state(int(bad_c.sum()), dtype, device) if full_x0 is None else full_x0[ac[bad_c]]
                xc[bad_c] = rest
                yc[bad_c] = float("nan")
            # in place, not a concatenation: a copy of prev (P x samples) costs ~0.1 s at 65 536 rows
            x[:nc] = xc
            prev[:nc, :n_check] = yc  # a coarse row's prev holds its check samples first
        finished = torch.zeros(p_all - nc, dtype=torch.bool, device=device)
        # A period of dt-steps costs ~2 000 kernel calls whatever its batch, so while trajectories are still
        # presettling, the fine ones wait until they fill half the pool: run a few at a time, the fine
        # periods were overhead-bound (a mean fine batch of 3 600 of a pool of 65 536, 2.9e7 instead of
        # 4.4e7 traj-steps/s, EHA, measured). Waiting changes nothing for them: their inputs are periodic.
        fine_waits = nc > 0 and p_all - nc < pool // 2
        if not fine_waits and p_all > nc:
            af = active[nc:]
            f_act = {n: torch.zeros(af.numel(), dtype=torch.int32, device=device) for n in plant.fault_names}
            xf, yp = rk4_period(
                plant, x[nc:], columns(table, nc, p_all), dt_s, stride, f_act if f_act else None, backend, basis
            )
            for n, cnt in f_act.items():
                faults[n].index_add_(0, af, cnt)
            periods_run[af] += 1
            period = periods_run[af]
            bad = ~(torch.isfinite(xf).all(dim=1) & torch.isfinite(yp).all(dim=1))
            recording = rec_count[af] > 0
            change = (yp[:, ::sub] - prev[nc:, ::sub]).abs().amax(dim=1)
            # the coarse periods count towards the minimum, unless the run was rejected and restarted from rest
            presettled = torch.where(presettle_rejected[af], 0, presettle_periods[af])
            if every > 1:  # a first fine period is checked against its coarse one at the common times
                first = (period == 1) & (presettled > 0)
                vs_coarse = (yp[:, ::every] - prev[nc:, :n_check]).abs().amax(dim=1)
                change = torch.where(first, vs_coarse, change)
            checked = (period + presettled) >= min_settle_periods
            settled = ~recording & ~bad & checked & (change < settle_tol)
            forced = ~recording & ~bad & ~settled & (period >= max_settle_periods)
            start = settled | forced
            rows = af[start]
            settle_periods[rows] = period[start] - 1
            converged[rows] = settled[start]
            change_at[rows] = change[start]
            take = (start | recording) & ~bad
            t_rows = af[take]
            cols = rec_count[t_rows][:, None] * nrec + ar[None, :]
            y_out[t_rows[:, None], cols] = yp[take]
            rec_count[t_rows] += 1
            diverged[af[bad]] = True
            finished = bad | (rec_count[af] >= record_periods)
            final[af[finished]] = xf[finished]
            x[nc:] = xf
            prev[nc:] = yp
        n_fin = int(finished.sum())
        if on_period is not None and n_fin:
            on_period(n_fin)
        n_keep = int(keep_coarse.sum())
        if n_fin or n_keep < nc:
            # the new layout: still-coarse rows, then the rows that just left the coarse step, then the fine
            # rows still running
            idx = torch.arange(p_all, device=device)
            order = torch.cat([idx[:nc][keep_coarse], idx[:nc][~keep_coarse], idx[nc:][~finished]])
            active, x, table, prev, queued, nc = regroup(active, x, table, prev, queued, order, n_keep)

    return ChunkResult(
        y=y_out.cpu().numpy().astype(np.float64),
        settle_periods=settle_periods.cpu().numpy(),
        converged=converged.cpu().numpy(),
        diverged=diverged.cpu().numpy(),
        change=change_at.cpu().numpy().astype(np.float64),
        faults={n: cnt.cpu().numpy() for n, cnt in faults.items()},
        final_state=final.cpu().numpy().astype(np.float64),
        presettle_periods=presettle_periods.cpu().numpy(),
        presettle_rejected=presettle_rejected.cpu().numpy(),
    )


def settle_with(
    plant: BatchedPlant, inp: PeriodicInput, solver, steps_per_period: int, on_period=None, check_every=None
) -> ChunkResult:
    """settle_chunk with every setting taken from a validated Solver (one pool of solver.chunk_size)."""
    return settle_chunk(
        plant,
        inp,
        dt_s=solver.dt_s,
        steps_per_period=steps_per_period,
        settle_tol=solver.settle_tol,
        min_settle_periods=solver.min_settle_periods,
        max_settle_periods=solver.max_settle_periods,
        record_periods=solver.record_periods,
        record_samples_per_period=solver.record_samples_per_period,
        dtype=DTYPES[solver.dtype],
        device=solver.device,
        on_period=on_period,
        backend=solver.backend,
        pool=solver.chunk_size,
        presettle_factor=solver.presettle_factor,
        presettle_tol=solver.presettle_tol,
        check_every=check_every,
    )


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
    stride = steps_per_period // samples_per_period
    idx = torch.arange(inp.rows, device=device)
    table = inp.half_step_table(idx)
    x = plant.rest_state(inp.rows, dtype, device) if x0 is None else x0.to(dtype=dtype, device=device)
    faults = {n: torch.zeros(inp.rows, dtype=torch.int32, device=device) for n in plant.fault_names}
    ys = []
    for _ in range(periods):
        x, yp = rk4_period(plant, x, table, dt_s, stride, faults if faults else None, backend)
        ys.append(yp)
    y = torch.cat(ys, dim=1).cpu().numpy().astype(np.float64)
    return y, x.cpu().numpy().astype(np.float64), {n: c.cpu().numpy() for n, c in faults.items()}
