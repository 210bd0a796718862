"""Simulation benchmark: our batched kernel vs a plain numpy RK4 vs scipy's solve_ivp, side by side.

Everything is measured in one process on the same inputs (the recipe's excitation design), so the ratios
hold even on a noisy machine. Throughput is reported two ways:

- trajectory-steps/s over one period at each batch size (the kernel's raw speed), and
- trajectories/s to periodic steady state at the recipe's settling rule (what a data set costs),

and the projected time for the paper's data sets (1.28 M friction, 4.54 M EHA signals) follows from the
latter. scipy's LSODA (what solve_ivp(method="LSODA") runs, rtol 1e-8) runs a sample of the inputs,
spread over the design, to steady state the way a user of it would: from rest, in one continuous run,
until the recipe's own period-to-period rule holds (settle_tol on y at the recorded sample times,
min/max_settle_periods), plus the recorded periods. Its cost per trajectory is
what our trajectories/s is compared with. (Our kernel may presettle at a coarser step, which changes the
physical time it integrates, so "the same time span" is no longer the same work.)
"""

from __future__ import annotations

import math
import resource
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.integrate import LSODA

from .devices import require_device
from .errors import UserError
from .excitation import design
from .integrate import DTYPES, rk4_period
from .periodic_input import MultisineInput, synthesises_input
from .plants import build_plant, require_simulator
from .resources import require_resources, simulate_memory
from .schemas import Recipe
from .settling import SettleRule, settle
from .spectral import synthesis_matrix

PAPER_SIGNALS = {"friction": 1_280_000, "eha": 4_540_000}


def numpy_derivative(p):
    """Vectorised numpy right-hand side (an independent transcription of the paper's equations)."""
    if p.kind == "friction":

        def f(x, u):
            v = x[:, 1]
            fr = p.alpha1 * np.tanh(p.beta1 * v) + p.alpha2 * (np.tanh(p.beta2 * v) - np.tanh(p.beta3 * v))
            return np.stack([v, p.a1 * u - p.a1 * (fr + p.alpha3 * v) - p.a2 * x[:, 0]], axis=1)

        return f
    co = p.C_d * p.W / math.sqrt(p.rho)

    def g(s, u):
        x, v, p1, p2, xs, vs = s.T
        pos = xs >= 0
        a1 = np.where(pos, p.P_s - p1, p1 - p.P_r)
        a2 = np.where(pos, p2 - p.P_r, p.P_s - p2)
        q1 = co * xs * np.sqrt(np.maximum(2 * a1, 0))
        q2 = co * xs * np.sqrt(np.maximum(2 * a2, 0))
        leak = p.C_i * (p1 - p2)
        return np.stack(
            [
                v,
                (-p.b_p * v - p.k_p * x + p.A_p * (p1 - p2)) / p.m_p,
                p.beta / (p.V0 + p.A_p * x) * (q1 - p.A_p * v - leak - p.C_e * p1),
                p.beta / (p.V0 - p.A_p * x) * (-q2 + p.A_p * v + leak - p.C_e * p2),
                vs,
                -2 * p.zeta * p.omega_n * vs - p.omega_n**2 * xs + p.k_b * p.omega_n**2 * u,
            ],
            axis=1,
        )

    return g


def numpy_rk4_period(f, x, table, dt):
    """One period of plain batched RK4 in numpy: the state (B, n) after the 2N half steps of `table`
    (2N, B), step `dt` [s]."""
    n = table.shape[0] // 2
    for s in range(n):
        u0, uh, u1 = table[2 * s], table[2 * s + 1], table[(2 * s + 2) % (2 * n)]
        k1 = f(x, u0)
        k2 = f(x + 0.5 * dt * k1, uh)
        k3 = f(x + 0.5 * dt * k2, uh)
        k4 = f(x + dt * k3, u1)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


@dataclass
class BenchRow:
    """One row of the benchmark table: throughput in traj-steps/s and trajectories/s."""

    plant: str
    method: str
    batch: int
    traj_steps_per_s: float | None
    traj_per_s: float | None
    note: str = ""


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far [MB]."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def solve_ivp_to_steady_state(recipe: Recipe, plant, f, features: np.ndarray) -> tuple[int, np.ndarray]:
    """Integrate one input from rest with scipy's LSODA (rtol 1e-8), the solver solve_ivp(method="LSODA")
    runs, stepped in one continuous run so its step size carries over from period to period. y is read
    from its dense output at the recorded sample times, and the run stops when the recipe's settling rule
    holds, after the rest of the recorded periods. Returns the periods integrated and y of the period
    that passed the rule [SI]."""
    sol = recipe.solver
    h = recipe.grid.harmonics
    w0 = 2 * math.pi * recipe.grid.f0_hz
    period = recipe.grid.period_s
    spp = sol.record_samples_per_period
    t_rec = np.arange(spp) * period / spp

    def rhs(t, x):
        u = float(synthesis_matrix(h, np.array([w0 * t]))[0] @ features)
        return f(x[None, :], np.array([u]))[0]

    x0 = plant.rest_state(1, torch.float64, "cpu")[0].numpy()
    t_end = (sol.max_settle_periods + sol.record_periods) * period
    ode = LSODA(rhs, 0.0, x0, t_end, rtol=1e-8, atol=1e-10 * np.maximum(1, np.abs(x0)))

    def step_past(t):
        while ode.t < t:
            if ode.step() is not None:
                raise RuntimeError(f"LSODA failed at t = {ode.t:g} s")

    prev, periods, states, settled_at = None, 0, [], None
    while True:
        # step until the end of the current period, sampling the states at its sample times
        t0_period = periods * period
        samples = t0_period + t_rec
        j = 0
        while j < spp:
            step_past(samples[j])
            if ode.t_old is None:  # t = 0, before the first step
                states.append(ode.y.copy())
                j += 1
                continue
            dense = ode.dense_output()
            k = np.searchsorted(samples, ode.t, side="right")
            states.extend(dense(samples[j:k]).T)
            j = k
        step_past(t0_period + period)
        periods += 1
        y = plant.output(torch.as_tensor(np.array(states))).numpy()
        states = []
        if settled_at is None:
            rule = prev is not None and periods >= sol.min_settle_periods and np.abs(y - prev).max() < sol.settle_tol
            if rule or periods >= sol.max_settle_periods:
                settled_at, y_settled = periods, y
        if settled_at is not None and periods >= settled_at + sol.record_periods - 1:
            return periods, y_settled
        prev = y


def one_period_rate(recipe: Recipe, plant, feats: np.ndarray) -> float:
    """traj-steps/s of the kernel simulate runs, over one period of `feats` (after a warm-up / compile)."""
    sol, n, h = recipe.solver, recipe.steps_per_period, recipe.grid.harmonics
    dtype, b = DTYPES[sol.dtype], len(feats)
    stride = n // sol.record_samples_per_period
    inp = MultisineInput(feats, h, n, dtype, sol.device)
    x = plant.rest_state(b, dtype, sol.device)
    faults = {nm: torch.zeros(b, dtype=torch.int32, device=sol.device) for nm in plant.fault_names} or None
    # compiled, the kernel synthesises the input from the features; eager, it reads a table
    if synthesises_input(inp, sol.backend):
        data, basis = inp.features.T.contiguous(), inp.basis_closed
        warm = (data, basis[: 2 * stride + 1])
    else:
        data, basis = inp.half_step_table(torch.arange(b, device=sol.device)), None
        warm = (data[: 2 * stride], None)
    kw = dict(dt=sol.dt_s, stride=stride, faults=faults, backend=sol.backend)
    rk4_period(plant, x, warm[0], basis=warm[1], **kw)  # compile
    best = math.inf
    for _ in range(2):  # the first full period also pays the allocator's growth: the faster of two
        t0 = time.perf_counter()
        rk4_period(plant, x, data, basis=basis, **kw)
        best = min(best, time.perf_counter() - t0)
    return b * n / best


def bench_plant(
    recipe: Recipe, batches: list[int], settle_batch: int, ivp_samples: int, numpy_batch: int, log=print
) -> tuple[list[BenchRow], dict]:
    """Benchmark one plant; returns the rows and a summary with ratios and projections.

    The one-period kernel is timed at each of `batches` and at the pool's own batch, which is what the
    run to steady state of `settle_batch` trajectories is held to (`steady_vs_one_period`).
    """
    require_simulator(recipe.plant, "bench")
    require_device(recipe.solver.device)
    sizes = {"--batch": min(batches), "--settle-batch": settle_batch, "--numpy-batch": numpy_batch}
    for flag, size in (sizes | {"--ivp-samples": ivp_samples}).items():
        if size < 1:
            raise UserError(f"{flag} must be a whole number of trajectories >= 1, got {size}")
    if ivp_samples > settle_batch:  # its rows are drawn from that batch: more were cut to it, unsaid
        raise UserError(
            f"--ivp-samples {ivp_samples} is more than the --settle-batch ({settle_batch}) its trajectories are "
            f"drawn from; LSODA takes about a second a trajectory, so the default 10 is enough for its ratio"
        )
    plant = build_plant(recipe.plant)
    sol, n, h = recipe.solver, recipe.steps_per_period, recipe.grid.harmonics
    big = max(batches + [settle_batch, numpy_batch, ivp_samples])
    memory = simulate_memory(big, recipe.grid.n_features, len(recipe.grid.bins), sol.record_samples_per_period, big, 16)
    require_resources(memory, None, Path("."), f"bench at {big:,} trajectories", fix="lower the batch sizes")
    feats = design(recipe.grid, recipe.excitation.model_copy(update={"samples": big})).features(h)
    ours = f"harmonicff ({sol.dtype}, {sol.backend}, {sol.device})"
    pool = min(sol.chunk_size, settle_batch)
    rows: list[BenchRow] = []
    one_period: dict[int, float] = {}
    with torch.inference_mode():
        for b in sorted(set(batches) | {pool}):
            one_period[b] = one_period_rate(recipe, plant, feats[:b])
            rows.append(BenchRow(recipe.name, ours, b, one_period[b], None, "one period"))
            log(f"  {recipe.name}: kernel batch {b}: {one_period[b]:.3g} traj-steps/s")
        res, t_settle = _settle(recipe, plant, feats[:settle_batch])
    c = sol.presettle_factor
    fine_periods = res.settle_periods + sol.record_periods
    # the cost of a trajectory in periods of dt-steps: the coarse periods cost 1/c each
    periods = fine_periods + res.presettle_periods / c
    tps = settle_batch / t_settle
    steady = float(periods.sum() * n / t_settle)
    pre = f", {np.mean(res.presettle_periods):.1f} periods at {c} x dt first" if c > 1 else ""
    note = f"to steady state (pool {pool}), {np.mean(fine_periods):.2f} periods at dt{pre}"
    rows.append(BenchRow(recipe.name, ours, settle_batch, steady, tps, note))
    log(f"  {recipe.name}: to steady state: {tps:.3g} traj/s")
    np_steps = _numpy_rate(recipe, plant, feats[:numpy_batch])
    rows.append(
        BenchRow(
            recipe.name,
            "numpy RK4 (float64)",
            numpy_batch,
            np_steps,
            np_steps / (periods.mean() * n),
            "one period; traj/s projected at the same cost in periods",
        )
    )
    log(f"  {recipe.name}: numpy RK4: {np_steps:.3g} traj-steps/s")
    t_ivp, ivp_periods = _solve_ivp_cost(recipe, plant, feats[:settle_batch], ivp_samples, log)
    rows.append(
        BenchRow(
            recipe.name,
            "scipy LSODA (solve_ivp's, rtol 1e-8)",
            1,
            None,
            1 / t_ivp,
            f"{len(ivp_periods)} trajectories to steady state, {t_ivp:.3g} s and "
            f"{np.mean(ivp_periods):.1f} periods each",
        )
    )
    log(f"  {recipe.name}: solve_ivp: {t_ivp:.3g} s per trajectory")
    paper = PAPER_SIGNALS.get(recipe.plant.kind)
    summary = {
        "plant": recipe.name,
        "steady_vs_one_period": steady / one_period[pool],
        "pool": pool,
        "speedup_vs_solve_ivp": tps * t_ivp,
        "speedup_vs_numpy": steady / np_steps,
        "traj_per_s": tps,
        "projected_paper_dataset_s": paper / tps if paper else None,
        "paper_signals": paper,
        "median_periods": float(np.median(periods)),
        "ivp_periods_mean": float(np.mean(ivp_periods)),
        "peak_rss_mb": peak_rss_mb(),
    }
    return rows, summary


def _settle(recipe: Recipe, plant, feats: np.ndarray):
    """(Outputs, seconds) of settling `feats` by the recipe's rule, the coarse kernel compiled first."""
    sol, n, h = recipe.solver, recipe.steps_per_period, recipe.grid.harmonics
    dtype, rule = DTYPES[sol.dtype], SettleRule.from_solver(sol, n)
    if sol.presettle_factor > 1:  # compile the coarse step's kernel before the clock starts: settle 2 trajectories
        settle(plant, MultisineInput(feats[:2], h, n, dtype, sol.device), rule)
    inp = MultisineInput(feats, h, n, dtype, sol.device)
    t0 = time.perf_counter()
    res = settle(plant, inp, rule)
    return res, time.perf_counter() - t0


def _numpy_rate(recipe: Recipe, plant, feats: np.ndarray) -> float:
    """traj-steps/s of a plain batched numpy RK4 over one period of `feats`."""
    n, h = recipe.steps_per_period, recipe.grid.harmonics
    f = numpy_derivative(recipe.plant)
    th = 2 * np.pi * np.arange(2 * n) / (2 * n)
    table = synthesis_matrix(h, th) @ feats.T
    x0 = plant.rest_state(len(feats), torch.float64, "cpu").numpy()
    t0 = time.perf_counter()
    numpy_rk4_period(f, x0, table, recipe.solver.dt_s)
    return len(feats) * n / (time.perf_counter() - t0)


def _solve_ivp_cost(recipe: Recipe, plant, feats: np.ndarray, samples: int, log=print) -> tuple[float, list[int]]:
    """(seconds per trajectory, periods each) of LSODA to steady state on `samples` rows spread over
    `feats`: its rows are ordered by combination, and the first ones (one component) settle slower."""
    f = numpy_derivative(recipe.plant)
    rows = np.unique(np.linspace(0, len(feats) - 1, samples).round().astype(int))
    t0 = time.perf_counter()
    periods = []
    for j, i in enumerate(rows):
        periods.append(solve_ivp_to_steady_state(recipe, plant, f, feats[i])[0])
        if j == 0 and len(rows) > 1:  # a large --ivp-samples takes hours: say so before it does
            took = time.perf_counter() - t0
            log(f"  {recipe.name}: solve_ivp: the first trajectory took {took:.3g} s; {len(rows)} take about "
                f"{took * len(rows) / 60:.3g} min")  # fmt: skip
    return (time.perf_counter() - t0) / len(rows), periods


def format_report(rows: list[BenchRow], summaries: list[dict]) -> str:
    """The benchmark as two markdown tables: the rows, and per plant the ratios and projections."""
    lines = ["| plant | method | batch | traj-steps/s | traj/s | note |", "|---|---|---|---|---|---|"]
    for r in rows:
        tss = f"{r.traj_steps_per_s:.3g}" if r.traj_steps_per_s else ""
        tps = f"{r.traj_per_s:.3g}" if r.traj_per_s else ""
        lines.append(f"| {r.plant} | {r.method} | {r.batch} | {tss} | {tps} | {r.note} |")
    lines += [
        "",
        "| plant | to steady state / one period at the pool's batch | × solve_ivp per trajectory | × numpy RK4 "
        "| projected paper data set | peak RSS |",
        "|---|---|---|---|---|---|",
    ]
    for s in summaries:
        proj = s["projected_paper_dataset_s"]
        lines.append(
            f"| {s['plant']} | {s['steady_vs_one_period']:.2f}× (pool {s['pool']}) | "
            f"{s['speedup_vs_solve_ivp']:.0f}× | {s['speedup_vs_numpy']:.1f}× | "
            f"{s['paper_signals']:,} signals in {proj / 60:.1f} min | {s['peak_rss_mb']:.0f} MB |"
        )
    return "\n".join(lines)
