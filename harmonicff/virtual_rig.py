"""A virtual test rig: plays an excitation export on the physics model and records like a data logger.

It is the stand-in for a real rig in tests and examples: the logger's sample rate need not divide the
period, white noise can be added to y at a chosen SNR, the converter can clip, and rows can go missing.
Each recording starts once the trajectory has settled (as a rig waits settle_s) and carries t_s from the
start of the excitation, so `harmonicff import` sees what it would see from a rig.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import zarr
from scipy.interpolate import CubicSpline

from .errors import UserError
from .integrate import DTYPES
from .periodic_input import MultisineInput
from .plants import build_plant, require_simulator
from .rigfiles import write_recording_meta
from .schemas import Recipe
from .settling import SettleRule, settle
from .spectral import synthesis_matrix


@dataclass
class VirtualRecording:
    """What the virtual rig logged: time, input and output per signal, as a real rig would."""

    t_s: list[np.ndarray]
    u: list[np.ndarray]
    y: list[np.ndarray]
    noise_std: np.ndarray  # (S,) std of the white noise added to y [SI]
    settle_periods: np.ndarray  # (S,) periods played before the first recorded sample


@dataclass
class SteadyState:
    """One settled period of y per input, sampled at every solver step, and when it was reached."""

    u_features: np.ndarray  # (S, 2H+1)
    y_period: np.ndarray  # (S, steps_per_period) [SI]
    settle_periods: np.ndarray  # (S,)
    converged: np.ndarray  # (S,) bool: judged settled within the allowance (else recorded anyway)
    final_state: np.ndarray | None = None  # (S, n_states) after the recorded period [SI]


@dataclass
class RigLog:
    """What the virtual rig knows of a batch it recorded, per signal."""

    noise_std: np.ndarray  # (S,) the output noise added [SI]
    periods_played: np.ndarray  # (S,) periods played before the recorded ones [-]
    converged: np.ndarray  # (S,) bool: judged settled within the allowance


def fine_samples(recipe: Recipe, at_least: int = 1000) -> int:
    """Samples per period kept of the settled y: every step, or the fewest dividing the steps that reach
    `at_least` (the logger interpolates this periodic spline; 1000 per period is far below its noise)."""
    n = recipe.steps_per_period
    return min(d for d in range(1, n + 1) if n % d == 0 and (d >= at_least or d == n))


def steady_state(
    recipe: Recipe,
    u_features: np.ndarray,
    samples_per_period: int | None = None,
    x0: torch.Tensor | None = None,
    judge_snr_db: float | None = None,
    judge_seed: int = 0,
) -> SteadyState:
    """Run every input to periodic steady state on the physics model (the expensive part of a recording),
    from rest or from the states `x0` (B, n). `judge_snr_db`: judge settling from the output as the
    logger sees it, with noise at that SNR (`settling.SettleRule.judge_snr_db`); None: from the model's."""
    require_simulator(recipe.plant, "the virtual rig")
    plant = build_plant(recipe.plant)
    n = recipe.steps_per_period
    m = samples_per_period or n
    sol = recipe.solver.model_copy(update={"record_periods": 1, "record_samples_per_period": m})
    inp = MultisineInput(u_features, recipe.grid.harmonics, n, DTYPES[sol.dtype], sol.device)
    # settle by the checks simulate makes (on the recipe's recorded samples), so the rig's steady state is
    # the one simulate records, not one a tolerance away
    every = n // recipe.solver.record_samples_per_period
    rule = SettleRule.from_solver(sol, n, check_every=every if every % (n // m) == 0 else None)
    if judge_snr_db is not None:
        rule = replace(rule, judge_snr_db=judge_snr_db, judge_harmonics=recipe.grid.harmonics, judge_seed=judge_seed)
    with torch.inference_mode():
        res = settle(plant, inp, rule, x0=x0)
    # the time played before the recorded period: the coarse presettling periods are periods of the rig too
    return SteadyState(
        np.asarray(u_features), res.y, res.settle_periods + res.presettle_periods, res.converged, res.final_state
    )


def back_to_back(
    recipe: Recipe,
    u_features: np.ndarray,
    chains: int,
    samples_per_period: int,
    judge_snr_db: float | None = None,
    judge_seed: int = 0,
) -> SteadyState:
    """Play the inputs back to back, each from where the one before left the plant (at a period boundary,
    after its recorded period), in the order given, cut into `chains` contiguous stretches played side by
    side (chain c: signals c*L .. c*L+L-1): a chain is one rig playing its list without returning to
    rest. Each signal costs its own settling from where its predecessor left the plant (judged as
    `steady_state` says)."""
    s = len(u_features)
    length = -(-s // chains)
    y = np.zeros((s, samples_per_period))
    periods = np.zeros(s, dtype=np.int64)
    converged = np.zeros(s, dtype=bool)
    final = None
    for step in range(length):
        rows = np.arange(step, s, length)  # the step-th signal of every chain still playing (the last is shortest)
        x0 = None if final is None else torch.as_tensor(final[: len(rows)])
        st = steady_state(recipe, u_features[rows], samples_per_period, x0, judge_snr_db, judge_seed + step)
        y[rows], periods[rows], converged[rows], final = st.y_period, st.settle_periods, st.converged, st.final_state
    return SteadyState(np.asarray(u_features), y, periods, converged, final)


def log(
    recipe: Recipe,
    steady: SteadyState,
    *,
    rate_hz: float,
    periods: int,
    snr_db: float | None = None,
    clip_y: tuple[float, float] | None = None,
    drop_fraction: float = 0.0,
    seed: int = 0,
    start_s: float | None = None,
) -> VirtualRecording:
    """What a data logger at `rate_hz` records of the settled plant over `periods` periods.

    Parameters
    ----------
    snr_db : white noise on y with variance var(y) / 10**(snr_db / 10); None = no noise.
    clip_y : the logger's range for y [SI]; values outside are saturated to it.
    drop_fraction : share of rows removed at random (isolated missing samples).
    start_s : when every logger starts (as a rig waits settle_s); default: as each trajectory settles.
    """
    h, period = recipe.grid.harmonics, recipe.grid.period_s
    n = steady.y_period.shape[1]
    rng = np.random.default_rng(seed)
    t_fine = np.arange(n + 1) * period / n
    s = len(steady.u_features)
    ts, us, ys, noise = [], [], [], np.zeros(s)
    for i in range(s):
        t0 = steady.settle_periods[i] * period if start_s is None else start_s
        spline = CubicSpline(t_fine, np.append(steady.y_period[i], steady.y_period[i, 0]), bc_type="periodic")
        # a logger does not start on a period boundary: a few samples either side of the periods asked for
        j = np.arange(int(np.floor(t0 * rate_hz)) - 3, int(np.ceil((t0 + periods * period) * rate_hz)) + 3)
        t = j / rate_hz
        y = spline(np.mod(t, period))  # y is periodic from the settling time on, in phase with u
        u = steady.u_features[i] @ synthesis_matrix(h, 2 * np.pi * t / period).T
        if snr_db is not None:
            noise[i] = np.sqrt(np.var(y) / 10 ** (snr_db / 10))
            y = y + noise[i] * rng.standard_normal(y.shape)
        if clip_y is not None:
            y = np.clip(y, *clip_y)
        if drop_fraction:
            keep = rng.random(t.size) >= drop_fraction
            t, u, y = t[keep], u[keep], y[keep]
        ts.append(t)
        us.append(u)
        ys.append(y)
    return VirtualRecording(ts, us, ys, noise, steady.settle_periods)


def record(recipe: Recipe, u_features: np.ndarray, **logger) -> VirtualRecording:
    """Play packed input features (S, 2H+1) to steady state and log them (keywords of `log`)."""
    return log(recipe, steady_state(recipe, u_features), **logger)


RECORD_CHUNK = 8192  # signals logged per block: memory stays bounded
# zarr allocates a whole chunk even for a few rows: 8192 rows of a long log (1 MHz, 4 periods) would be a
# 262 GB buffer for 3 signals. Below this size a chunk keeps its 8192 rows, so the usual logs' bytes stay.
MAX_CHUNK_BYTES = 256 * 2**20


def record_to_zarr(
    folder,
    recipe: Recipe,
    u_features: np.ndarray,
    *,
    rate_hz: float,
    periods: int,
    start_s: float,
    snr_db: float | None = None,
    seed: int = 0,
    chunk: int = RECORD_CHUNK,
    on_chunk=None,
    chains: int | None = None,
    judge: str = "model",
) -> RigLog:
    """Record every input into folder/recordings.zarr (one time base from start_s), chunk by chunk so
    memory stays bounded. `chains`: play back to back in that many chains (`back_to_back`), each
    recording from the moment its signal settled, else each signal from rest. `judge`: settled as the
    model's output says ("model"), or as the noisy output at `snr_db` shows it ("noisy", what a rig
    can judge). A signal not judged settled within the recipe's `max_settle_periods` is recorded
    anyway and listed as `unsettled` in recording.json, so import counts it and does not use it: the
    logged periods repeat one period, so they cannot show the drift a real rig's log would."""
    if judge not in ("model", "noisy"):
        raise UserError(f"the settling judgement is 'model' or 'noisy', got {judge!r}")
    if judge == "noisy" and snr_db is None:
        raise UserError("judging settling from the noisy output needs an SNR (--snr): there is no noise")
    judge_snr = snr_db if judge == "noisy" else None
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    plant = build_plant(recipe.plant)
    s = len(u_features)
    g = None
    noise = np.zeros(s)
    played = np.zeros(s, dtype=np.int64)
    converged = np.zeros(s, dtype=bool)
    fine = fine_samples(recipe)
    for lo in range(0, s, chunk):
        hi = min(s, lo + chunk)
        steady = (
            back_to_back(recipe, u_features[lo:hi], chains, fine, judge_snr, seed + lo)
            if chains
            else steady_state(recipe, u_features[lo:hi], fine, None, judge_snr, seed + lo)
        )
        played[lo:hi], converged[lo:hi] = steady.settle_periods, steady.converged
        vr = log(recipe, steady, rate_hz=rate_hz, periods=periods, snr_db=snr_db, seed=seed + lo, start_s=start_s)
        if g is None:
            m = len(vr.t_s[0])
            rows = max(1, min(chunk, MAX_CHUNK_BYTES // (8 * m)))
            g = zarr.open_group(str(folder / "recordings.zarr"), mode="w")
            for name in ("u", "y"):
                g.create_array(name, shape=(s, m), dtype="float64", chunks=(rows, m))
            g.create_array("t_s", shape=(m,), dtype="float64")[:] = vr.t_s[0]
        g["u"][lo:hi] = np.stack(vr.u)
        g["y"][lo:hi] = np.stack(vr.y)
        noise[lo:hi] = vr.noise_std
        if on_chunk is not None:
            on_chunk(hi - lo)
    write_recording_meta(
        folder,
        rate_hz,
        plant.input_unit,
        plant.output_unit,
        settled_by_rig=bool(chains),
        unsettled=np.flatnonzero(~converged).tolist(),
    )
    return RigLog(noise, played, converged)
