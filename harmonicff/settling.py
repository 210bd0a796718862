"""Running a batch of trajectories to periodic steady state in a pool of fixed slots.

Every input is periodic in T0 = 1/f0 and the step divides T0 into N whole steps. A trajectory runs
period by period until the largest period-to-period change of its output falls below `settle_tol`
(after `min_settle_periods`), then `record_periods` whole periods are kept at
`record_samples_per_period` samples each. One that has not settled after `max_settle_periods` is
recorded anyway and flagged `converged = False`; one whose state becomes non-finite is stopped and
flagged `diverged`.

At most `pool` trajectories are integrated at once, each in a slot of the `Pool`. A trajectory that
finishes frees its slot at a period boundary and the next one in order takes it, in place: nothing
is reordered, so a chunk costs what its trajectories need, not chunk size x worst case, and the slots
stay full until the queue runs dry. Only then is the pool compacted to its live slots.

Presettling (`presettle_factor` c > 1) first settles a trajectory at the step c dt, whose half-step
grid is every c-th point of the fine one, then continues at dt (see `SettleRule`). A trajectory's
numbers never depend on the slot or the batch it ran in: every operation is elementwise over the
trajectory axis.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from .integrate import DTYPES, fault_masks_of_parts, rk4_period
from .periodic_input import PeriodicInput, synthesises_input
from .plants.base import BatchedPlant, as_batched
from .spectral import analyse, to_complex


@dataclass(frozen=True)
class SettleRule:
    """How trajectories are integrated, judged settled and recorded.

    Parameters
    ----------
    dt_s : RK4 step [s]; `dt_s * steps_per_period` is the period T0
    steps_per_period : RK4 steps in one period [-]
    settle_tol : period-to-period max |change| of y below which a trajectory counts as settled [SI]
    min_settle_periods, max_settle_periods : bounds on the periods run before recording [-] (coarse
        periods count towards the minimum; the maximum bounds the coarse and the fine periods each)
    record_periods, record_samples_per_period : what is kept after settling [-]
    dtype, device : the torch dtype and device of the integration
    backend : 'eager' or 'compile' (see `integrate.step_function`)
    pool : most trajectories integrated together [-] (None: all of them)
    presettle_factor : c, the coarse step's multiple of dt [-]; 1 = no presettling. Must divide
        steps_per_period. A coarse period is compared with the previous one, and the first fine period
        with the last coarse one, at the times both step grids sample (every lcm(check_every, c) steps);
        when the first fine period agrees with the coarse one within settle_tol it is recorded. Only fine
        steps count faults. A trajectory whose coarse run diverges, or ends in a state one of the plant's
        fault masks flags, starts again from rest at dt (counted in `presettle_rejected`).
    presettle_tol : the coarse phase's settling tolerance [SI] (None: settle_tol)
    check_every : dt-steps between the samples the settling checks compare [-], a multiple of the
        output stride (None: the stride, every recorded sample). The virtual rig records every step but
        checks at the recipe's samples, so it settles exactly where simulate does.
    judge_snr_db : judge settling as a rig sees it (the virtual rig's `--judge noisy`): each checked
        period is observed with white noise at this SNR added (variance var(y) / 10**(snr/10), as the
        logger adds it), and its harmonic coefficients 0..`judge_harmonics` are compared with those of
        the previous period, observed with noise of its own. A trajectory is settled when the largest
        change is below settle_tol plus what the noise alone gives (`noise_allowance`). None: judge from
        the model's own output, sample by sample (simulate).
    judge_harmonics : H of that comparison (the grid's harmonics) [-]
    judge_seed : seed of the judgement's noise [-]
    """

    dt_s: float
    steps_per_period: int
    settle_tol: float
    min_settle_periods: int
    max_settle_periods: int
    record_periods: int
    record_samples_per_period: int
    dtype: torch.dtype = torch.float64
    device: str = "cpu"
    backend: str = "eager"
    pool: int | None = None
    presettle_factor: int = 1
    presettle_tol: float | None = None
    check_every: int | None = None
    judge_snr_db: float | None = None
    judge_harmonics: int = 0
    judge_seed: int = 0

    def __post_init__(self):
        c, n = int(self.presettle_factor), self.steps_per_period
        if c < 1 or n % c:
            raise ValueError(f"presettle_factor {c} must divide the {n} steps per period")
        if self.check_every is not None and self.check_every % self.stride:
            raise ValueError(
                f"check_every ({self.check_every} steps) must be a multiple of the output stride {self.stride}"
            )
        if self.judge_snr_db is not None and self.judge_harmonics < 1:
            raise ValueError("judging from a noisy output needs judge_harmonics >= 1 (the grid's harmonics)")

    @classmethod
    def from_solver(cls, solver, steps_per_period: int, check_every: int | None = None) -> SettleRule:
        """The rule of a validated `schemas.Solver` (its pool is `chunk_size`)."""
        return cls(
            dt_s=solver.dt_s,
            steps_per_period=steps_per_period,
            settle_tol=solver.settle_tol,
            min_settle_periods=solver.min_settle_periods,
            max_settle_periods=solver.max_settle_periods,
            record_periods=solver.record_periods,
            record_samples_per_period=solver.record_samples_per_period,
            dtype=DTYPES[solver.dtype],
            device=solver.device,
            backend=solver.backend,
            pool=solver.chunk_size,
            presettle_factor=solver.presettle_factor,
            presettle_tol=solver.presettle_tol,
            check_every=check_every,
        )

    @property
    def stride(self) -> int:
        """dt-steps between recorded samples."""
        return self.steps_per_period // self.record_samples_per_period

    @property
    def fine_check(self) -> int:
        """Recorded samples between the samples a fine period is checked at."""
        return (self.stride if self.check_every is None else self.check_every) // self.stride

    @property
    def common_check(self) -> int:
        """dt-steps between the samples both step grids have (the coarse checks)."""
        return math.lcm(self.stride if self.check_every is None else self.check_every, self.presettle_factor)

    @property
    def coarse_tol(self) -> float:
        return self.settle_tol if self.presettle_tol is None else self.presettle_tol


JUDGE_FALSE_ALARM = 1e-3  # chance that noise alone holds back a settled trajectory at one check


def noise_allowance(noise_std: torch.Tensor, samples: int, harmonics: int) -> torch.Tensor:
    """What noise alone gives to the largest change of harmonic coefficients 0..H between two periods,
    each observed over `samples` equally spaced samples with white noise of `noise_std` [SI]: the
    1 - JUDGE_FALSE_ALARM quantile (a union bound over the H+1 coefficients).

    A coefficient c_k = (2/n) sum y_i exp(-j k theta_i) carries noise of variance 2 sigma^2/n in its
    real and its imaginary part, so the change between two periods has 4 sigma^2/n in each and
    P(|change| > r) = exp(-r^2 n / (8 sigma^2)); the mean (k = 0) varies less, so the bound holds for it.
    """
    return noise_std * math.sqrt(8.0 * math.log((harmonics + 1) / JUDGE_FALSE_ALARM) / samples)


def _coefficients(y: torch.Tensor, harmonics: int) -> torch.Tensor:
    """Harmonic coefficients 0..H of periods sampled at equally spaced times (rows of y), as x = c_0 +
    sum Re(c_k e^{j k theta}): c_0 the mean, c_k = (2/n) sum y_i exp(-j k theta_i)."""
    dc, ck = to_complex(analyse(y, harmonics, 1))
    return torch.cat([dc[:, None].to(ck.dtype), ck], dim=1)


def finite_rows(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(B,) bool: rows of the state x (B, n) and the samples y (B, m) in which every entry is finite.

    From the rows' sums: a sum is finite exactly when all its terms are (a NaN, or infinities of either
    sign, make it NaN or infinite), unless it overflows the dtype (3.4e38 in float32, 1.8e308 in
    float64), which no trajectory short of diverging reaches. The sums read each entry once, where
    torch.isfinite(...).all(dim=1) writes and reads a mask as large as y: the pool checks every period
    (docs: README, Performance)."""
    return torch.isfinite(x.sum(dim=1) + y.sum(dim=1))


def largest_change(y: torch.Tensor, prev: torch.Tensor) -> torch.Tensor:
    """(B,) max over a row of |y - prev| [SI]; NaN where prev holds NaN (no previous period yet).
    The difference is made absolute in place: one temporary of y's size instead of two."""
    d = y - prev
    return d.abs_().amax(dim=1)


@dataclass
class Outputs:
    """Steady state of a batch of trajectories (numpy, CPU), one entry per trajectory."""

    y: np.ndarray  # (B, record_periods * samples_per_period) measured output, SI
    settle_periods: np.ndarray  # (B,) periods run before the first recorded one
    converged: np.ndarray  # (B,) bool: settled below tolerance
    diverged: np.ndarray  # (B,) bool: state became non-finite
    change: np.ndarray  # (B,) period-to-period change at the settling check, SI
    faults: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (B,) int32 step counts
    final_state: np.ndarray | None = None  # (B, n_states)
    presettle_periods: np.ndarray | None = None  # (B,) coarse-step periods run before the fine ones
    presettle_rejected: np.ndarray | None = None  # (B,) bool: coarse run diverged or ended on a fault; rerun at dt


class _Record:
    """Per-trajectory results while the pool runs, as torch tensors indexed by trajectory."""

    def __init__(self, b: int, plant: BatchedPlant, rule: SettleRule):
        def full(value, dtype, *shape):
            return torch.full((b, *shape), value, dtype=dtype, device=rule.device)

        long, flag = torch.long, torch.bool
        self.y = full(float("nan"), rule.dtype, rule.record_periods * rule.record_samples_per_period)
        self.recorded = full(0, long)  # whole periods recorded so far
        self.periods = full(0, long)  # fine periods run
        self.presettle_periods = full(0, long)
        self.presettle_rejected = full(False, flag)
        self.settle_periods = full(0, long)
        self.converged = full(False, flag)
        self.diverged = full(False, flag)
        self.change = full(float("nan"), rule.dtype)
        self.final = full(float("nan"), rule.dtype, plant.n_states)
        self.faults = {n: full(0, torch.int32) for n in plant.fault_names}

    def outputs(self) -> Outputs:
        def np_(t, as64=False):
            a = t.cpu().numpy()
            return a.astype(np.float64) if as64 else a

        return Outputs(
            y=np_(self.y, True),
            settle_periods=np_(self.settle_periods),
            converged=np_(self.converged),
            diverged=np_(self.diverged),
            change=np_(self.change, True),
            faults={n: np_(c) for n, c in self.faults.items()},
            final_state=np_(self.final, True),
            presettle_periods=np_(self.presettle_periods),
            presettle_rejected=np_(self.presettle_rejected),
        )


class Pool:
    """Fixed slots of trajectories being settled, with one method per phase of a period.

    Each slot carries a trajectory's state `x`, its input columns (`inputs`: a compiled kernel's
    features (F, P), else the half-step table (2N, P)), the samples of its previous period `prev` (NaN:
    none yet) and whether it is still presettling (`coarse`). `traj` names the trajectory in each slot
    (-1: free).
    """

    def __init__(self, plant: BatchedPlant, inp: PeriodicInput, rule: SettleRule, x0: torch.Tensor | None):
        self.plant, self.inp, self.rule = as_batched(plant), inp, rule
        plant = self.plant
        self.out = _Record(inp.rows, plant, rule)
        self.x0 = None if x0 is None else x0.to(dtype=rule.dtype, device=rule.device)
        self.size = min(rule.pool or inp.rows, inp.rows)
        self.capacity = self.size  # the pool's size before any compaction
        self.queued = 0
        self.synth = synthesises_input(inp, rule.backend)
        c = rule.presettle_factor
        self.basis = inp.basis_closed if self.synth else None
        self.basis_coarse = self.basis[::c].contiguous() if self.synth and c > 1 else None
        self.coarse_masks = fault_masks_of_parts(plant) if c > 1 and plant.fault_names else None
        dev, dt = rule.device, rule.dtype
        n_cols = inp.features.shape[1] if self.synth else 2 * rule.steps_per_period
        self.traj = torch.full((self.size,), -1, dtype=torch.long, device=dev)
        self.x = torch.zeros(self.size, plant.n_states, dtype=dt, device=dev)
        self.inputs = torch.zeros(n_cols, self.size, dtype=dt, device=dev)
        self.prev = torch.full((self.size, rule.record_samples_per_period), float("nan"), dtype=dt, device=dev)
        self.coarse = torch.zeros(self.size, dtype=torch.bool, device=dev)
        self.judge_noise = None if rule.judge_snr_db is None else torch.Generator(dev).manual_seed(rule.judge_seed)

    # ------------------------------------------------------------------------------------- phases
    def refill(self) -> None:
        """Load the next trajectories in order into the free slots: rest (or x0), no previous period."""
        free = torch.nonzero(self.traj < 0).flatten()
        k = min(free.numel(), self.inp.rows - self.queued)
        if k == 0:
            return
        slots = free[:k]
        new = torch.arange(self.queued, self.queued + k, device=self.rule.device)
        self.queued += k
        self.traj[slots] = new
        rest = self.plant.rest_state(k, self.rule.dtype, self.rule.device) if self.x0 is None else self.x0[new]
        self.x[slots] = rest
        cols = self.inp.features[new].T if self.synth else self.inp.half_step_table(new)
        self.inputs.index_copy_(1, slots, cols)
        self.prev[slots] = float("nan")
        self.coarse[slots] = self.rule.presettle_factor > 1

    def coarse_period(self) -> None:
        """One period at c dt for the presettling slots; those that settle, run out of periods or are
        rejected continue at dt."""
        slots = torch.nonzero(self.coarse).flatten()
        if slots.numel() == 0:
            return
        rule, out, c = self.rule, self.out, self.rule.presettle_factor
        check = rule.common_check
        n_check = rule.steps_per_period // check
        inputs = self.inputs[:, slots] if self.synth else self.inputs[::c][:, slots]
        xc, yc = rk4_period(
            self.plant,
            self.x[slots],
            inputs,
            dt=c * rule.dt_s,
            stride=check // c,
            backend=rule.backend,
            basis=self.basis_coarse,
        )
        traj = self.traj[slots]
        out.presettle_periods[traj] += 1
        pc = out.presettle_periods[traj]
        bad = ~finite_rows(xc, yc)
        change = largest_change(yc, self.prev[slots, :n_check])
        if self.coarse_masks is not None:  # a coarse state the plant flags (a fault) is no start for the fine run
            bad |= torch.stack(self.coarse_masks(xc.unbind(dim=1)), dim=0).any(dim=0)
        done = bad | ((pc >= 2) & (change < rule.coarse_tol)) | (pc >= rule.max_settle_periods)
        if bad.any():  # start again from rest (or x0) at the fine step, with no previous period
            out.presettle_rejected[traj[bad]] = True
            n_bad = int(bad.sum())
            xc[bad] = self.plant.rest_state(n_bad, rule.dtype, rule.device) if self.x0 is None else self.x0[traj[bad]]
            yc[bad] = float("nan")
        self.x[slots] = xc
        self.prev[slots, :n_check] = yc  # a presettling slot's prev holds its check samples first
        self.coarse[slots[done]] = False

    def fine_period(self) -> int:
        """One period at dt for the slots past presettling: judge, record, retire. Returns how many
        trajectories finished."""
        live = (self.traj >= 0) & ~self.coarse
        n_fine, n_coarse = int(live.sum()), int(self.coarse.sum())
        # A period of dt-steps costs ~2 000 kernel calls whatever its batch, so while trajectories are still
        # presettling, the fine ones wait until they fill half the pool: a few at a time, the fine periods
        # are overhead-bound. Waiting changes nothing for them: their inputs are periodic.
        if n_fine == 0 or (n_coarse and n_fine < self.capacity // 2):
            return 0
        whole = n_fine == self.size  # every slot: no gather, no scatter
        slots = None if whole else torch.nonzero(live).flatten()

        def pick(t, dim=0):
            return t if whole else t.index_select(dim, slots)

        rule, out = self.rule, self.out
        traj = pick(self.traj)
        counts = {n: torch.zeros(n_fine, dtype=torch.int32, device=rule.device) for n in self.plant.fault_names}
        prev = pick(self.prev)
        xf, yp = rk4_period(
            self.plant,
            pick(self.x),
            pick(self.inputs, 1),
            dt=rule.dt_s,
            stride=rule.stride,
            faults=counts or None,
            backend=rule.backend,
            basis=self.basis,
        )
        for n, cnt in counts.items():
            out.faults[n].index_add_(0, traj, cnt)
        finished = self._judge(traj, xf, yp, prev)
        if whole:
            self.x, self.prev = xf, yp
        else:
            self.x[slots], self.prev[slots] = xf, yp
        self.traj[slots[finished] if slots is not None else finished] = -1
        return int(finished.sum())

    def _judge(self, traj, xf, yp, prev) -> torch.Tensor:
        """Settling check of a fine period and what is recorded; returns which trajectories finished."""
        rule, out = self.rule, self.out
        sub, nrec = rule.fine_check, rule.record_samples_per_period
        out.periods[traj] += 1
        period = out.periods[traj]
        bad = ~finite_rows(xf, yp)
        recording = out.recorded[traj] > 0
        change = largest_change(yp[:, ::sub], prev[:, ::sub])
        # the coarse periods count towards the minimum, unless the run was rejected and restarted from rest
        presettled = torch.where(out.presettle_rejected[traj], 0, out.presettle_periods[traj])
        every = rule.common_check // rule.stride
        if every > 1:  # a first fine period is checked against its coarse one at the common times
            n_check = rule.steps_per_period // rule.common_check
            vs_coarse = largest_change(yp[:, ::every], prev[:, :n_check])
            change = torch.where((period == 1) & (presettled > 0), vs_coarse, change)
        tol = rule.settle_tol
        if self.judge_noise is not None:  # as a rig sees it; a first fine period after presettling
            change, tol = self._noisy_change(yp[:, ::sub], prev[:, ::sub])  # has NaN there: not settled
        checked = (period + presettled) >= rule.min_settle_periods
        settled = ~recording & ~bad & checked & (change < tol)
        forced = ~recording & ~bad & ~settled & (period >= rule.max_settle_periods)
        start = settled | forced
        first = traj[start]
        out.settle_periods[first] = period[start] - 1
        out.converged[first] = settled[start]
        out.change[first] = change[start]
        take = (start | recording) & ~bad
        rows = traj[take]
        cols = out.recorded[rows][:, None] * nrec + torch.arange(nrec, device=rule.device)[None, :]
        out.y[rows[:, None], cols] = yp[take]
        out.recorded[rows] += 1
        out.diverged[traj[bad]] = True
        finished = bad | (out.recorded[traj] >= rule.record_periods)
        out.final[traj[finished]] = xf[finished]
        return finished

    def _noisy_change(self, y: torch.Tensor, prev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(largest change of the noisy periods' coefficients, settle_tol + the noise's allowance), per row."""
        rule = self.rule
        std = torch.sqrt(y.var(dim=1) / 10 ** (rule.judge_snr_db / 10))

        def seen(v):
            noise = torch.randn(v.shape, generator=self.judge_noise, dtype=v.dtype, device=v.device)
            return _coefficients(v + std[:, None] * noise, rule.judge_harmonics)

        change = (seen(y) - seen(prev)).abs().amax(dim=1)  # complex: no in-place abs (largest_change)
        return change, rule.settle_tol + noise_allowance(std, y.shape[1], rule.judge_harmonics)

    def compact(self) -> None:
        """Once the queue is empty, shrink the pool to its live slots (the fine phase then needs no gather)."""
        live = torch.nonzero(self.traj >= 0).flatten()
        if self.queued < self.inp.rows or live.numel() == self.size:
            return
        self.traj, self.x, self.prev, self.coarse = (t[live] for t in (self.traj, self.x, self.prev, self.coarse))
        self.inputs = self.inputs[:, live]
        self.size = live.numel()

    @property
    def running(self) -> bool:
        return bool((self.traj >= 0).any())


def settle(
    plant: BatchedPlant,
    inp: PeriodicInput,
    rule: SettleRule,
    *,
    x0: torch.Tensor | None = None,
    on_period: Callable[[int], None] | None = None,
) -> Outputs:
    """Run every trajectory of `inp` to periodic steady state and record whole periods.

    Parameters
    ----------
    plant : the batched plant
    inp : the periodic inputs, one per trajectory
    rule : the step, the settling rule and the pool (`SettleRule.from_solver` for a recipe's)
    x0 : initial states (B, n_states) [SI]; default the plant's rest state
    on_period : called after every period with the number of trajectories that finished in it

    Returns
    -------
    Outputs : per trajectory, the recorded output [SI], the periods run and the flags
    """
    pool = Pool(plant, inp, rule, x0)
    pool.refill()
    while pool.running:
        pool.coarse_period()
        finished = pool.fine_period()
        if on_period is not None and finished:
            on_period(finished)
        pool.refill()
        pool.compact()
    return pool.out.outputs()
