"""Play inputs on the physics plant: from rest, a fixed number of periods, everything recorded."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from .integrate import simulate_periods
from .periodic_input import MultisineInput
from .plants import build_plant, require_simulator
from .schemas import Recipe
from .spectral import synthesis_matrix, synthesise


@dataclass
class Played:
    """One input played on the plant: full trace and steady-state measures (SI)."""

    u_features: np.ndarray
    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    faults: dict
    input_unit: str = ""
    output_unit: str = ""
    periods: int = 0  # periods played from rest

    def rows(self, part: slice) -> Played:
        """The inputs `part` of this batch, as if played alone for the same periods (the plant's
        trajectories do not interact, so their rows are what a batch of them only would record)."""
        return replace(
            self,
            u_features=self.u_features[part],
            y=self.y[part],
            u=self.u[part],
            faults={k: c[part] for k, c in self.faults.items()},
        )


STEADY_CHUNK = 5  # periods played at a time past the minimum while an output still changes


def steady_limit(recipe: Recipe) -> int:
    """The most periods `play(..., until_steady=True)` plays: the larger of validation.settle_periods
    and solver.max_settle_periods before the measured window, plus validation.measure_periods."""
    v = recipe.validation
    return max(v.settle_periods, recipe.solver.max_settle_periods) + v.measure_periods


def last_period_change(y: np.ndarray, samples_per_period: int) -> np.ndarray:
    """How far each played output is from a periodic steady state: the largest |change| of each row of
    y (B, periods * samples_per_period) between its last two periods [SI] (NaN with fewer than two)."""
    y = np.atleast_2d(y)
    n = samples_per_period
    if y.shape[1] < 2 * n:
        return np.full(y.shape[0], np.nan)
    return np.max(np.abs(y[:, -n:] - y[:, -2 * n : -n]), axis=1)


def transient_left(y: np.ndarray, samples_per_period: int) -> np.ndarray:
    """How far each played output's last period still is from its periodic steady state, estimated from
    how its period-to-period changes decay [SI] (B,).

    A stable plant settles on its slowest mode, so its changes shrink by a ratio rho a period; what is
    left after the last one is then their geometric tail, d rho / (1 - rho), d the last change (the
    largest |change| over a period's samples). rho is the larger of the last two ratios of changes: the
    first periods from rest mix modes, and one ratio there can be far below the decay to come. A change
    that did not shrink (rho >= 1) leaves an unbounded estimate (inf); fewer than four periods, NaN; a
    last change within a thousand float64 roundings of the output's size, none (0: what is left is the
    integration's rounding, whose changes do not decay). A small last change alone is no bound: at
    rho = 0.75 three times it is left."""
    y = np.atleast_2d(y)
    n = samples_per_period
    if y.shape[1] < 4 * n:
        return np.full(y.shape[0], np.nan)
    last4 = y[:, -4 * n :].reshape(y.shape[0], 4, n)
    d = np.max(np.abs(np.diff(last4, axis=1)), axis=2)[:, ::-1].T  # the last change first, (3, B)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratios = [np.where(b > 0, a / b, np.where(a > 0, np.inf, 0.0)) for a, b in ((d[0], d[1]), (d[1], d[2]))]
        rho = np.maximum(*ratios)
        tail = np.where(rho < 1, d[0] * rho / (1 - rho), np.inf)
    rounding = 1e3 * np.finfo(np.float64).eps * np.max(np.abs(y[:, -n:]), axis=1)
    return np.where(d[0] <= rounding, 0.0, tail)


TRANSIENT_SHARE = 0.05  # a measured max |e| is played on for until the transient left is under this share of it


def play_to_steady(recipe: Recipe, u_features: np.ndarray, references: np.ndarray | None = None) -> Played:
    """Inputs (B, F) played as validate and refine measure them: `validation.settle_periods` and the
    measured window, on until steady (`play(..., until_steady=True)`), at the recorded sample rate.

    With `references` (B, F) [SI] (a row of NaN: none for that input), on also until each input's
    transient left (`transient_left`) is under TRANSIENT_SHARE of its max |e| against its reference's
    grid part over the last period: a change under solver.settle_tol leaves a transient of several
    times it, which is much of an error not far above it. Up to `steady_limit(recipe)` periods either way."""
    v = recipe.validation
    spp = recipe.solver.record_samples_per_period
    settled = None
    if references is not None:
        refs = np.atleast_2d(np.asarray(references, dtype=np.float64))
        judged = ~np.isnan(refs).any(axis=1)
        yr = synthesise(refs[judged], recipe.grid.harmonics, spp)  # a whole period: the same wherever it starts

        def settled(y: np.ndarray) -> bool:  # too few periods to tell (NaN): not yet
            max_e = np.max(np.abs(y[judged, -spp:] - yr), axis=1)
            return bool(np.all(transient_left(y[judged], spp) <= TRANSIENT_SHARE * max_e))

    periods = v.settle_periods + v.measure_periods
    return play_from(recipe, u_features, periods, spp, until_steady=True, settled=settled)[0]


def play(
    recipe: Recipe, u_features: np.ndarray, periods: int, samples_per_period: int, *, until_steady: bool = False
) -> Played:
    """Simulate packed input features (B, F) from rest for `periods` periods.

    With `until_steady`, play on past them, `STEADY_CHUNK` periods at a time, while any output still
    changes between its last two periods by solver.settle_tol [SI] or more, up to `steady_limit(recipe)`
    periods in all: the whole batch, so every row has the same periods (`Played.periods`). Whether the
    last ones are steady is for the caller to check (`last_period_change`)."""
    return play_from(recipe, u_features, periods, samples_per_period, until_steady=until_steady)[0]


def play_from(
    recipe: Recipe,
    u_features: np.ndarray,
    periods: int,
    samples_per_period: int,
    *,
    x0: np.ndarray | None = None,
    until_steady: bool = False,
    settled=None,
) -> tuple[Played, np.ndarray]:
    """`play`, from the plant state `x0` (B, states) instead of rest (None: rest); also returns the state
    at the end of the last period played, from which a later play can go on. `settled` (y so far ->
    bool), with `until_steady`: a rule the batch must meet too before it stops."""
    require_simulator(recipe.plant, "playing an input on the plant")
    plant = build_plant(recipe.plant)
    dt = recipe.validation.dt_s or recipe.solver.dt_s
    n = round(recipe.grid.period_s / dt)
    u_features = np.atleast_2d(u_features)
    inp = MultisineInput(u_features, recipe.grid.harmonics, n, torch.float64, "cpu")
    run = {"dt_s": dt, "steps_per_period": n, "samples_per_period": samples_per_period}
    limit = max(periods, steady_limit(recipe)) if until_steady else periods
    start = None if x0 is None else torch.as_tensor(x0)
    # inference mode, not no_grad: no autograd state at all, so the kernel's many small ops dispatch faster
    with torch.inference_mode():
        y, x, faults = simulate_periods(plant, inp, periods=periods, x0=start, **run)
        played = periods

        def steady(y):
            if not np.all(last_period_change(y, samples_per_period) < recipe.solver.settle_tol):
                return False
            return settled is None or settled(y)

        while played < limit and not steady(y):
            more = min(STEADY_CHUNK, limit - played)  # on from the last state: as if played in one run
            y_more, x, counts = simulate_periods(plant, inp, periods=more, x0=torch.as_tensor(x), **run)
            y = np.concatenate([y, y_more], axis=1)
            faults = {k: faults[k] + counts[k] for k in faults}
            played += more
    t = np.arange(played * samples_per_period) * recipe.grid.period_s / samples_per_period
    u = u_features @ synthesis_matrix(recipe.grid.harmonics, 2 * np.pi * recipe.grid.f0_hz * t).T
    return Played(u_features, t, y, u, faults, plant.input_unit, plant.output_unit, played), x
