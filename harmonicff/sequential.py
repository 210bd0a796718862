"""Sequential experiment design: where a campaign's next round of signals goes.

The inverse G needs the surrogate F accurate exactly where G's inputs live, for every reference of the
class. So each round trains a small ensemble of surrogates on everything recorded so far, trains G
through one of them, draws fresh references of the class, and proposes for each reference the
candidate near the input validate would play (G's, polished through F: that input itself, or a
perturbation of it) on which the ensemble disagrees most. A share of every round is drawn
space-filling from the recipe's excitation, so F stays sound around the path G takes while it moves.
Everything here is numerics on arrays: no files, no rig.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from . import excitation
from .learning import TrainingRun, fit_generator, member_state, split_indices, train_surrogate
from .nets import Surrogate
from .objective import feature_weights
from .polish import polish
from .progress import ProgressSink, SilentProgress
from .references import reference_class_features
from .schemas import Campaign, Recipe
from .spectral import scale_under_peak, to_complex


@dataclass
class Proposal:
    """A round's signals (packed input spectra, SI) and how they were chosen."""

    features: np.ndarray  # (S, 2H+1) [input unit]
    targeted: int  # signals proposed near G's inputs [-]
    explored: int  # signals drawn space-filling [-]
    capped: int  # proposals whose amplitudes were scaled into the excitation's ranges [-]
    disagreement_median: float  # ensemble spread of the chosen candidates [report unit^2]


def neighbour_order(features: np.ndarray) -> np.ndarray:
    """A play order in which neighbours are close: the greedy nearest-neighbour tour through the inputs
    (packed spectra), from the first. A signal then starts near its own steady state, and settles sooner
    (friction, G's inputs of a round: 2.08 instead of 2.35 settling periods per signal)."""
    s = len(features)
    if s < 3:
        return np.arange(s)
    f = np.asarray(features, dtype=np.float64)
    left = np.ones(s, dtype=bool)
    order = np.empty(s, dtype=np.int64)
    order[0], left[0] = 0, False
    for i in range(1, s):
        d = np.where(left, ((f - f[order[i - 1]]) ** 2).sum(axis=1), np.inf)
        order[i] = int(np.argmin(d))
        left[order[i]] = False
    return order


def start_design(recipe: Recipe, n: int, seed: int) -> np.ndarray:
    """n space-filling signals from the recipe's excitation (its Latin Hypercube, drawn with `seed`)."""
    exc = recipe.excitation.model_copy(update={"samples": int(n), "seed": int(seed)})
    return excitation.design(recipe.grid, exc).features(recipe.grid.harmonics)


def train_ensemble(
    U: np.ndarray,
    Y: np.ndarray,
    recipe: Recipe,
    members: int,
    seed: int,
    init_state: dict | None = None,
    progress: ProgressSink | None = None,
    epochs: int | None = None,
) -> list[Surrogate]:
    """`members` surrogates on (U, Y), each with its own split and initial weights (seed + member), all
    fine-tuned from `init_state` when given (a prior's weights: member k from the prior's member k, the
    prior's first where it has fewer); `epochs` overrides the recipe's (a round's ensemble only ranks
    candidates: it may train shorter than the final surrogate)."""
    progress = progress or SilentProgress()
    out = []
    for k in range(members):
        short = {"epochs": epochs, "patience": min(recipe.surrogate.patience, epochs)} if epochs else {}
        cfg = recipe.surrogate.model_copy(update={"seed": seed + k, "test_fraction": 0.0, "members": 1, **short})
        tr, va, _ = split_indices(len(U), cfg.val_fraction, 0.0, cfg.seed)
        init = None if init_state is None else member_state(init_state, k)
        model, _res = train_surrogate(U, Y, tr, va, cfg, TrainingRun(progress, init_state=init))
        out.append(model.eval())
    return out


def predictions(models: list[Surrogate], U: np.ndarray) -> np.ndarray:
    """(members, S, 2H+1) predicted output spectra [SI]."""
    with torch.no_grad():
        u = torch.as_tensor(U, dtype=torch.float64)
        return np.stack([m(u).numpy() for m in models])


def new_data_error(models: list[Surrogate], U: np.ndarray, Y: np.ndarray, scale: float) -> float:
    """MSE of the ensemble's mean prediction on data it was not trained on [report unit^2]."""
    return float(np.mean(((predictions(models, U).mean(axis=0) - Y) * scale) ** 2))


def cap_to_excitation(features: np.ndarray, recipe: Recipe) -> tuple[np.ndarray, int]:
    """Scale each proposal into the excitation's declared input ranges (the user's safe region): every AC
    bin amplitude at most ac_amplitude's top, DC inside dc_amplitude, and |u(t)| at every instant at most
    the generator's actuator limit (the AC part scaled, the DC kept: `spectral.scale_under_peak`).
    Returns the proposals and how many were changed (counted, reported)."""
    exc, gen = recipe.excitation, recipe.generator
    out = features.copy()
    dc, ck = to_complex(out)
    amp = np.abs(ck)
    top = exc.ac_amplitude[1]
    factor = np.where(amp > top, top / np.maximum(amp, 1e-300), 1.0)
    ck = ck * factor
    dc_new = np.clip(dc, exc.dc_amplitude[0], exc.dc_amplitude[1]) if recipe.grid.include_dc else np.zeros_like(dc)
    out[:, 0] = dc_new
    out[:, 1::2], out[:, 2::2] = ck.real, ck.imag
    changed = (factor < 1).any(axis=1) | (dc_new != dc)
    if gen.peak_input_limit is not None:  # the true peak, not a sampled one: the rig plays between samples
        out, over = scale_under_peak(out, recipe.grid.harmonics, gen.peak_input_limit)
        changed |= over
    return out, int(changed.sum())


def uncertain_rows(models: list[Surrogate], U: np.ndarray, n: int, display_scale: float, seed: list[int]) -> np.ndarray:
    """`n` of the rows of U (inputs, packed), drawn without replacement with probability proportional
    to the ensemble's disagreement on them (variance over the members, summed over the output's
    features, report unit^2) plus a uniform tenth: the uncertain ones mostly, never only the most
    extreme ones."""
    score = predictions(models, U).var(axis=0).sum(axis=1) * display_scale**2
    total = float(score.sum())
    p = np.full(len(U), 1.0 / len(U))
    if total > 0 and np.all(np.isfinite(score)):
        p = 0.9 * score / total + 0.1 * p
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    return np.sort(rng.choice(len(U), size=n, replace=False, p=p))


def propose(
    models: list[Surrogate],
    env: dict,
    recipe: Recipe,
    plan: Campaign,
    n: int,
    round_index: int,
    display_scale: float,
    progress: ProgressSink | None = None,
) -> Proposal:
    """The next round's `n` signals, given the ensemble trained on the inputs U recorded so far.

    Parameters
    ----------
    models : the ensemble (its first member is the F that G is trained through)
    env : the training envelope of the data so far (`envelope`): it bounds G's inputs
    plan : the campaign (candidates, perturbation, explore_fraction, seed)
    round_index : which round this is (seeds its draws)
    display_scale : report unit per SI unit of y (disagreement in report unit^2)
    """
    progress = progress or SilentProgress()
    rng = np.random.default_rng(np.random.SeedSequence([plan.seed, round_index, 7]))
    explored = int(round(n * plan.explore_fraction))
    targeted = n - explored
    parts = [start_design(recipe, explored, seed=10_000 * (plan.seed + 1) + round_index)] if explored else []
    spread = float("nan")
    if targeted:
        rc = recipe.generator.references
        gen, _, _, _, _ = fit_generator(models[0], recipe.grid, recipe.generator, env, display_scale, progress)
        drawn = targeted * plan.reference_pool
        seed = rc.seed + 1009 * (round_index + 1) + plan.seed
        refs = reference_class_features(recipe.grid, rc, drawn, seed=seed, density=plan.reference_density)
        polishing = plan.polish_proposals and recipe.validation.polish
        if plan.reference_pool > 1 or not polishing:  # polish runs G itself
            with torch.no_grad():
                u_star = gen(torch.as_tensor(refs)).numpy()
        if plan.reference_pool > 1:  # the class references whose G input the ensemble is least sure of
            keep = uncertain_rows(models, u_star, targeted, display_scale, [plan.seed, round_index, 11])
            refs, u_star = refs[keep], u_star[keep]
        if polishing:  # where validate's inputs will be, not G's
            weights = feature_weights(recipe.grid.harmonics, recipe.generator.bin_weights)
            u_star = polish(models[0], gen, refs, weights, display_scale, recipe.validation.polish_iterations).best()[0]
        c = plan.candidates
        rms = np.sqrt(np.mean(u_star**2, axis=0, keepdims=True))  # per packed feature, over the round
        rms[:, 1:] = np.sqrt(0.5 * (rms[:, 1::2] ** 2 + rms[:, 2::2] ** 2)).repeat(2, axis=1)  # shift-invariant
        noise = rng.standard_normal((targeted, c, u_star.shape[1]))
        noise[:, 0] = 0.0  # the first candidate is G's input itself
        cand = (u_star[:, None, :] + plan.perturbation * rms[None] * noise).reshape(targeted * c, -1)
        pred = predictions(models, cand) * display_scale
        score = pred.var(axis=0).sum(axis=1).reshape(targeted, c)
        pick = score.argmax(axis=1)
        parts.append(cand.reshape(targeted, c, -1)[np.arange(targeted), pick])
        spread = float(np.median(score[np.arange(targeted), pick]))
    feats, capped = cap_to_excitation(np.concatenate(parts), recipe)
    return Proposal(feats[neighbour_order(feats)], targeted, explored, capped, spread)
