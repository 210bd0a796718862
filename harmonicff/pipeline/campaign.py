"""acquire --budget: a sequential campaign on a rig, from a space-filling start to where G's inputs live.

Round 0 plays a Latin Hypercube of the recipe's excitation (or, with a prior model, G's inputs of the
prior already). Every later round trains a small ensemble on everything recorded, proposes signals near
G's inputs for fresh references of the class (`sequential.propose`), has the rig play them through the
adapter, and imports them with every check `import` makes. Before a round is trained on, the ensemble's
error on it is measured: that is the surrogate's error where G's inputs live, on data it has not seen,
and the campaign stops when it no longer improves (`stop_improvement`) or the rig-time budget is spent.

Every round is an artifact: its folder under the campaign's (proposal, recordings, rig.json) and its
import artifact; after each round the recordings so far are committed as one `campaign` artifact (the
data stage spectra reads). A campaign killed at any point and started again with the same command
replays nothing the rig recorded: a round whose rig.json exists is imported, not played; a round
proposed but not played is played as proposed. The campaign's folder is named by its rig too, so the
same command on another rig (or the virtual rig at another --snr) runs its own campaign and never
imports what the first rig recorded. At the end the campaign's spectra and surrogate are
made, so `fit-generator`, `validate` and `export` follow as on simulated data.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import zarr
from pydantic import ValidationError

from ..adapters import RIG_JSON, RigAdapter, play_on, played_by, read_rig_run, recorded_on, rig_digest
from ..errors import IntegrityError, UserError
from ..learning import training_envelope
from ..modelio import load_surrogate
from ..progress import ProgressSink, SilentProgress
from ..resources import campaign_round_memory, require_resources, require_training_fits
from ..results import CalibrationRecord, CampaignMetrics, calibration_line
from ..rigfiles import EXCITATION_JSON, read_json_object, write_text_in
from ..schemas import Campaign, Recipe, first_error
from ..sequential import (
    Proposal,
    cap_to_excitation,
    neighbour_order,
    new_data_error,
    propose,
    start_design,
    train_ensemble,
)
from ..spectral import averaged_coefficient_variance
from ..store import Store, canonical_json, folder_label
from ..zarrio import DERIVED_COORDINATES, label_coordinates
from .common import holds_store, open_zarr
from .excite import default_rate_hz, export_features, export_samples_per_period, feature_table
from .importing import run_import
from .lifecycle import StageResult, StageSpec, pinned_threads, run_stage

STAGE = "campaign"
ROUND_JSON = "round.json"
CALIBRATION_JSON = "calibration.json"  # the prior's parameters fitted to round 0 (calibrate_prior)
MIN_ROUND = 10  # a round of fewer signals does not move a surrogate: the budget is spent
SAFETY = 0.95  # share of a round's budget planned: what is left after it carries the next round


@dataclass
class RoundRecord:
    """One round of a campaign: what was proposed, what the rig took, how the surrogate did on it."""

    index: int
    folder: str
    import_key: str
    signals: int
    usable: int
    rig_seconds: float
    per_signal_s: list[float] = field(default_factory=list)
    targeted: int = 0
    explored: int = 0
    capped: int = 0
    new_data_mse: float | None = None  # the ensemble of the earlier rounds on this round [report unit^2]


@dataclass
class CampaignResult:
    """What a campaign made: its data artifact, the spectra and surrogate on it, the rounds, why it stopped."""

    campaign: StageResult
    spectra: StageResult
    surrogate: StageResult
    rounds: list[RoundRecord]
    stopped: str
    prior: StageResult | None = None

    @property
    def calibration(self) -> dict | None:
        """calibrate_prior: the fit, as the campaign's metrics record it (`CampaignMetrics.calibration`)."""
        return self.campaign.metrics.calibration


def campaign_plan(
    budget_s: float,
    rounds: int | None = None,
    prior_params: dict | None = None,
    prior_samples: int = 0,
    *,
    recipe: Recipe | None = None,
    **more,
) -> Campaign:
    """The campaign of `acquire --budget` (UserError for values the schema refuses).

    Parameters
    ----------
    budget_s : rig time the campaign may use [s]
    rounds : rounds planned (None: the recipe's [campaign] table, else the schema's default)
    prior_params, prior_samples : the prior model (the recipe's plant with these parameters [SI]) and how
        many signals are simulated on it (0: no prior)
    recipe : whose [campaign] table (`Recipe.campaign`) gives what neither `rounds` nor `more` sets
    **more : other `Campaign` settings; they override the recipe's table
    """
    given = {"budget_s": budget_s, "prior_params": prior_params or {}, "prior_samples": prior_samples, **more}
    raw = {**(recipe.campaign if recipe is not None else {}), **given}
    if rounds is not None:
        raw["rounds"] = rounds
    if raw["prior_params"] and not prior_samples:
        raise UserError("--prior-param describes a prior model: give --prior-samples N (signals simulated on it)")
    # given for this campaign, not a recipe's [campaign] default (which applies where its need is met):
    # option -> (what it does, whether what it needs is there, what to give)
    with_prior = (bool(prior_samples), "--prior-param and --prior-samples")
    rough = ("sizes the rough prior that a calibration replaces after round 0", bool(raw.get("calibrate_prior")),
             "--calibrate-prior (without it the rough prior is the prior: size it with --prior-samples and "
             "--prior-epochs)")  # fmt: skip
    needs = {
        "fine_tune_lr": ("sets the final surrogate's fine-tune from the prior", *with_prior),
        "fine_tune_epochs": ("sets the final surrogate's fine-tune from the prior", *with_prior),
        "prior_epochs": ("sets the prior's pre-training", *with_prior),
        **dict.fromkeys(ROUGH_PRIOR, rough),
    }
    for name, (what, met, fix) in needs.items():
        if more.get(name) is not None and not met:
            raise UserError(f"--{name.replace('_', '-')} {what}: give {fix}")
    if more.get("calibrate_prior") and not raw["prior_params"]:
        raise UserError(
            "--calibrate-prior fits the prior model's rough parameters to the rig: name them with --prior-param "
            "NAME=VALUE and give --prior-samples N"
        )
    try:
        return Campaign(**raw)
    except ValidationError as exc:
        raise UserError(f"campaign {first_error(exc)}") from None


OPT_IN = {
    "polish_proposals": False,
    "reference_pool": 1,
    "prior_members": 1,
    "reference_density": "uniform",
    "calibrate_prior": False,
    "rough_prior_samples": None,
    "rough_prior_epochs": None,
}  # options added later, and their defaults
ROUGH_PRIOR = {"rough_prior_samples": "prior_samples", "rough_prior_epochs": "prior_epochs"}  # and what they size
FINAL_ONLY = {
    "fine_tune_lr",
    "fine_tune_epochs",
}  # options only the final surrogate depends on: in its key, not the campaign's


def plan_config(plan: Campaign) -> dict:
    """The plan as its keys record it: the options added later (`OPT_IN`) only when they differ from
    their defaults, so a campaign planned before they existed keeps its folder and its key; the final
    surrogate's own settings (`FINAL_ONLY`) never (its key has them: a refit replays nothing); the prior's
    networks and its calibration only with a prior, the rough prior's size only with a calibration and
    where it is not the prior's own (a recipe's [campaign] table may set them for campaigns that have none)."""
    off = {k for k, default in OPT_IN.items() if getattr(plan, k) == default} | FINAL_ONLY
    if not plan.prior_samples:
        off |= {"prior_members", "calibrate_prior"}
    if not (plan.prior_samples and plan.calibrate_prior):
        off |= set(ROUGH_PRIOR)
    off |= {name for name, of in ROUGH_PRIOR.items() if getattr(plan, name) == getattr(plan, of)}  # the same prior
    return plan.model_dump(mode="json", exclude=off)


def rough_prior_plan(plan: Campaign) -> Campaign:
    """The plan the prior that proposes round 0 is trained by: a calibrated campaign's rough prior at its
    own size (`rough_prior_samples`, `rough_prior_epochs`) where set, since the calibrated prior replaces
    it before round 1; otherwise the plan itself (that prior is the campaign's prior)."""
    if not plan.calibrate_prior:
        return plan
    sized = {of: getattr(plan, name) for name, of in ROUGH_PRIOR.items() if getattr(plan, name) is not None}
    return plan.model_copy(update=sized)


def campaign_folder(store: Store, recipe: Recipe, plan: Campaign, rate_hz: float, adapter: RigAdapter) -> Path:
    """Where a campaign keeps its rounds: under the store, named by the recipe, the plan and the rate, then
    by the rig (`adapters.rig_digest`): a campaign on another rig is another campaign, never a resume."""
    what = {"recipe": recipe.model_dump(mode="json"), "plan": plan_config(plan), "rate_hz": rate_hz}
    digest = hashlib.sha256(canonical_json(what).encode()).hexdigest()[:16]
    return store.root / "campaigns" / f"{folder_label(recipe.name)}-{digest}-rig{rig_digest(adapter)}"


def _other_rigs(root: Path) -> list[Path]:
    """The same campaign's folders on other rigs (same recipe, plan and rate), which this one does not read."""
    stem = root.name.rsplit("-rig", 1)[0]
    return sorted(p for p in root.parent.glob(f"{stem}-rig*") if p != root and p.is_dir())


def round_spectra(art) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(U, Y, usable) of an import artifact, as spectra computes them."""
    from .spectra import spectra_block

    g = open_zarr(art)
    h, p = int(g.attrs["grid"]["harmonics"]), int(g.attrs["solver"]["record_periods"])
    _, _, U, Y, ok = spectra_block(g, 0, g["u"].shape[0], h, p)
    return U, Y, ok


def round_noise_variance(art) -> np.ndarray:
    """(N, 2H+1) variance of each recording's averaged output spectrum that its noise alone explains [SI
    output unit^2]: from the scatter of its logged periods (`spectral.averaged_coefficient_variance`)."""
    g = open_zarr(art)
    h, p = int(g.attrs["grid"]["harmonics"]), int(g.attrs["solver"]["record_periods"])
    return averaged_coefficient_variance(g["y"][:], h, p)


def signal_cost_s(rounds: list[RoundRecord], recipe: Recipe, plan: Campaign) -> float:
    """Rig seconds one more signal is planned at: the 90th percentile of the last round's (the signals
    most like the next ones: a start from rest costs other settling than a chain of G's inputs), else
    a cautious guess (half the recipe's longest settling plus the logged periods)."""
    if rounds and rounds[-1].per_signal_s:
        return float(np.quantile(rounds[-1].per_signal_s, 0.9))
    return (recipe.solver.max_settle_periods / 2 + plan.record_periods) * recipe.grid.period_s


LAST_SHARE = 0.75  # of what is left, the last planned round spends this; top-up rounds then spend the rest
TOP_UPS = 2  # rounds after the planned ones, while at least MIN_ROUND signals fit


def round_size(index: int, plan: Campaign, spent_s: float, cost_s: float, like_last: bool = True) -> int:
    """Signals in round `index` at `cost_s` rig seconds each.

    The start gets start_fraction of the budget, each later round an equal share of what is left over
    the rounds left, and the last planned one LAST_SHARE of it. Top-up rounds (index >= rounds) spend
    what is then left: all of it when `cost_s` was measured on signals like theirs (`like_last`: the
    round before was near G's inputs too), else LAST_SHARE of it. So the budget is a limit, not a
    target the last round overshoots because its signals settle slower than the ones it was planned on.
    """
    left = plan.budget_s - spent_s
    if index == 0:
        share = plan.start_fraction * plan.budget_s
    elif index < plan.rounds - 1:
        share = left / (plan.rounds - index)
    elif index == plan.rounds - 1 or not like_last:
        share = LAST_SHARE * left
    else:
        share = left
    return max(0, math.floor(SAFETY * min(share, left) / cost_s))


@holds_store
def run_campaign(
    recipe: Recipe,
    store: Store,
    adapter: RigAdapter,
    plan: Campaign,
    *,
    scale: str = "",
    rate_hz: float | None = None,
    progress: ProgressSink | None = None,
) -> CampaignResult:
    """Run (or resume) a sequential campaign on the rig until its budget is spent or it stops improving.

    Parameters
    ----------
    recipe : the plant spec (a rig or a plant harmonicff simulates), grid, excitation, networks
    adapter : the rig (`adapters.CommandAdapter`, `adapters.virtual_adapter()`, `opcua.OpcUaAdapter`)
    plan : the campaign: budget [s], rounds, ensemble, candidates, prior model (`campaign_plan(budget_s,
        recipe=recipe)` applies the recipe's [campaign] table, as `acquire --budget` does; a `Campaign`
        made by hand has the schema's defaults)
    rate_hz : the rig's sample rate for the exported signals [Hz] (default: the recipe's)

    Returns
    -------
    CampaignResult : the campaign artifact (all rounds' recordings, rig seconds, per-round figures), its
    spectra and surrogate (fine-tuned from the prior's when the plan has one), and why it stopped
    """
    progress = progress or SilentProgress()
    final, recipe = recipe, one_network(recipe)  # the rounds, and every key of theirs, do not depend on it
    rate = float(rate_hz) if rate_hz is not None else default_rate_hz(recipe)
    samples = export_samples_per_period(recipe, rate)
    root = campaign_folder(store, recipe, plan, rate, adapter)
    if not root.is_dir() and (others := _other_rigs(root)):
        progress.log(
            f"campaign: {len(others)} folder(s) hold this campaign on another rig ({others[0]}); "
            f"this rig starts its own in {root}"
        )
    first_cost_s = signal_cost_s([], recipe, plan)
    if not (root / "round_000" / EXCITATION_JSON).is_file():  # the largest round, before anything is written
        _require_round_fits(recipe, plan, 0, round_size(0, plan, 0.0, first_cost_s), samples)
    _require_training_fits(final, plan, first_cost_s)
    if not (root / "round_000" / RIG_JSON).is_file():  # the rig is needed: a wrong one is said before the prior
        adapter.check_reachable()
    prior = _first_prior(recipe, plan, store, scale, progress) if plan.prior_samples else None
    root.mkdir(parents=True, exist_ok=True)
    with pinned_threads(root):  # every round trains as the campaign's first process did
        prior_state = load_surrogate(prior.artifact.file("model.pt"))[0].state_dict() if prior else None
        display_scale = None
        rounds: list[RoundRecord] = []
        data: list[tuple[np.ndarray, np.ndarray]] = []
        imports: list[StageResult] = []
        result, stopped = None, f"all {plan.rounds} rounds and {TOP_UPS} top-ups played"
        calibration = None
        for r in range(plan.rounds + TOP_UPS):
            folder = root / f"round_{r:03d}"
            models = None
            if not (folder / EXCITATION_JSON).is_file():
                spent = sum(x.rig_seconds for x in rounds)
                like = bool(rounds) and rounds[-1].targeted > 0
                n = round_size(r, plan, spent, signal_cost_s(rounds, recipe, plan), like)
                if n < MIN_ROUND:
                    stopped = f"budget spent ({spent:.0f} of {plan.budget_s:.0f} s)"
                    break
                _require_round_fits(recipe, plan, r, n, samples)
                models, proposal = _proposal(recipe, plan, r, n, data, prior, prior_state, display_scale, progress)
                export_features(
                    recipe, folder, proposal.features, feature_table(proposal.features, recipe.grid.bins),
                    scale=scale, rate_hz=rate, force=True, note=f"campaign round {r}",
                    record_periods=plan.record_periods,
                )  # fmt: skip
                _write_round_note(folder, proposal)
            run, imp = _play_and_import(folder, adapter, store, recipe, scale, plan, progress, r)
            attrs = open_zarr(imp.artifact).attrs
            display_scale, unit = float(attrs["display_scale"]), str(attrs["display_unit"])
            U, Y, ok = round_spectra(imp.artifact)
            record = _round_record(
                r, folder, imp, run, U, Y, ok, data, models, recipe, plan, prior_state, display_scale
            )
            rounds.append(record)
            imports.append(imp)
            data.append((U[ok], Y[ok]))
            progress.log(_round_line(record, rounds))
            if r == 0 and plan.calibrate_prior and prior is not None:  # before round 1 proposes with the prior
                noise = round_noise_variance(imp.artifact)[ok]
                calibration = _calibration(root, recipe, plan, U[ok], Y[ok], noise, (display_scale, unit), progress)
                fitted = plan.model_copy(update={"prior_params": calibration["params"]})
                prior = _prior_surrogate(recipe, fitted, store, scale, progress)
                prior_state = load_surrogate(prior.artifact.file("model.pt"))[0].state_dict()
            result = _commit(store, recipe, plan, scale, imports, rounds, calibration)
            errs = [x.new_data_mse for x in rounds if x.new_data_mse is not None]
            if plan.stop_improvement and len(errs) >= 2 and errs[-1] > (1 - plan.stop_improvement) * errs[-2]:
                stopped = f"the surrogate's error on new rounds stopped improving ({errs[-2]:.3g} -> {errs[-1]:.3g})"
                break
        if result is None:
            raise UserError(
                f"a budget of {plan.budget_s:g} s buys fewer than {MIN_ROUND} signals here (about "
                f"{signal_cost_s([], recipe, plan):.3g} s each): raise --budget"
            )
        if prior is not None:
            final = fine_tuning(final, plan)
        return _finish(store, final, result, rounds, stopped, prior, progress)


def _round_line(record: RoundRecord, rounds: list[RoundRecord]) -> str:
    """What a round played, for the log: its signals and rig time, those it scaled, the surrogate on it."""
    said = [
        f"round {record.index}: {record.signals} signals, {record.rig_seconds:.0f} s of rig time "
        f"({sum(x.rig_seconds for x in rounds) / 3600:.3g} h in all)"
    ]
    if record.capped:
        said.append(f"{record.capped} scaled into the excitation's ranges or under the actuator limit")
    if record.new_data_mse is not None:
        said.append(f"surrogate MSE on it before training {record.new_data_mse:.3g}")
    return ", ".join(said)


def fine_tuning(recipe: Recipe, plan: Campaign) -> Recipe:
    """The recipe whose surrogate section the final surrogate is fine-tuned from the prior with: the plan's
    fine_tune_lr and fine_tune_epochs where it sets them (0 epochs: the prior kept; patience then moot)."""
    update = {} if plan.fine_tune_lr is None else {"lr": plan.fine_tune_lr}
    if plan.fine_tune_epochs is not None:
        update |= {
            "epochs": plan.fine_tune_epochs,
            "patience": max(1, min(recipe.surrogate.patience, plan.fine_tune_epochs)),
        }
    return recipe.model_copy(update={"surrogate": recipe.surrogate.model_copy(update=update)}) if update else recipe


def _require_round_fits(recipe: Recipe, plan: Campaign, r: int, n: int, samples_per_period: int) -> None:
    """UserError, before round r is proposed, if its n signals (at samples_per_period exported samples)
    cannot be held in memory: a budget typed a thousand times too large says so, not MemoryError."""
    grid = recipe.grid
    memory = campaign_round_memory(n, grid.n_features, len(grid.bins), samples_per_period, plan.record_periods)
    what = f"campaign round {r} of {n:,} signals (--budget {plan.budget_s:g} s)"
    require_resources(memory, None, Path("."), what, fix="lower --budget")


def _require_training_fits(final: Recipe, plan: Campaign, cost_s: float) -> None:
    """UserError, before the rig plays, if the surrogates the campaign trains (each round's ensemble, the
    final surrogate) cannot fit in memory on the signals its budget buys: not an OS kill at round 1."""
    signals = int(plan.budget_s / max(cost_s, 1e-9)) + 1
    members = max(final.surrogate.members, plan.ensemble)
    require_training_fits(final.surrogate, final.grid.n_features, signals, "the campaign's surrogates", members)


def one_network(recipe: Recipe) -> Recipe:
    """The recipe with a one-network surrogate: what a campaign's rounds, its artifact and its prior are
    keyed by. An ensemble (`surrogate.members`) is only the final surrogate's, so asking for one on a
    campaign already played replays nothing and re-imports nothing: only the final fit runs again."""
    return recipe.model_copy(update={"surrogate": recipe.surrogate.model_copy(update={"members": 1})})


def _proposal(recipe, plan, r, n, data, prior, prior_state, display_scale, progress) -> tuple[list, Proposal]:
    """The ensemble trained on the rounds so far (None for a plain start) and round r's proposal."""
    if r == 0 and prior is None:
        feats, capped = start_design(recipe, n, seed=recipe.excitation.seed + 1 + plan.seed), 0
        if recipe.generator.peak_input_limit is not None:  # the rig's limit holds for every round it plays
            feats, capped = cap_to_excitation(feats, recipe)
        return None, Proposal(feats[neighbour_order(feats)], 0, n, capped, float("nan"))
    if r == 0:  # the prior alone: G's inputs of the rough model, inside the envelope it was trained on
        model, payload = load_surrogate(prior.artifact.file("model.pt"))
        models, env, scale = [model], payload["envelope"], float(payload["display_scale"])
    else:
        progress.log(f"round {r}: training {plan.ensemble} surrogates on {sum(len(d[0]) for d in data)} recordings")
        models = round_ensemble(data, recipe, plan, r, prior_state)
        env, scale = training_envelope(np.concatenate([d[0] for d in data])), display_scale
    progress.log(f"round {r}: proposing {n} signals near G's inputs")
    return models, propose(models, env, recipe, plan, n, r, scale, progress)


def round_ensemble(data: list, recipe: Recipe, plan: Campaign, r: int, prior_state: dict | None) -> list:
    """The ensemble round r proposes with: trained on rounds 0..r-1 (seeded by the plan and the round, so
    a resumed campaign trains the same one), fine-tuned from the prior's weights when there is one."""
    U = np.concatenate([d[0] for d in data])
    Y = np.concatenate([d[1] for d in data])
    seed = 1000 * plan.seed + 100 * r
    return train_ensemble(U, Y, recipe, plan.ensemble, seed, prior_state, epochs=plan.ensemble_epochs)


def _play_and_import(folder, adapter, store, recipe, scale, plan, progress, r):
    """Round r played (or read back) and imported; a rig fault names the round and what is kept."""
    try:
        run = _play(folder, adapter, progress, r)
        imp = run_import(
            folder, store, recipe=recipe, scale=scale, periods=plan.record_periods, progress=progress,
            rig=run.manifest(),
        )  # fmt: skip
    except UserError as exc:
        kept = f"rounds 0..{r - 1} are kept, their artifacts intact" if r else "nothing was recorded before it"
        stale = (folder / RIG_JSON).is_file()
        raise UserError(
            f"campaign round {r}: {exc}. {kept[0].upper() + kept[1:]}; fix the rig and rerun the same command: it "
            f"resumes at round {r}" + (f" (remove {folder / RIG_JSON} to play the round again)" if stale else "")
        ) from None
    return run, imp


def _play(folder: Path, adapter: RigAdapter, progress: ProgressSink, r: int):
    """The rig's account of the round: read back if this rig played it (nothing is replayed), else played
    now. A round recorded by a rig that is not this one is refused: a campaign does not mix rigs."""
    if recorded_on(folder, adapter):
        progress.log(f"round {r}: recorded already ({folder}); importing, playing nothing")
        return read_rig_run(folder, adapter.name, 0.0)
    if (folder / RIG_JSON).is_file():
        who = played_by(folder)
        raise UserError(
            f"{folder} was recorded "
            + ("by a rig it does not name (no valid played_by.json)" if who is None else f"on another rig ({who})")
            + f", not on this one ({adapter.identity()}): a campaign does not mix rigs' recordings"
        )
    progress.log(f"round {r}: playing on the {adapter.name} rig ({folder})")
    return play_on(adapter, folder)


def _write_round_note(folder: Path, proposal: Proposal) -> None:
    note = {k: v for k, v in asdict(proposal).items() if k != "features"}
    note["disagreement_median"] = None if math.isnan(proposal.disagreement_median) else proposal.disagreement_median
    write_text_in(folder, "proposal.json", json.dumps(note, indent=2))


def _round_record(r, folder, imp, run, U, Y, ok, data, models, recipe, plan, prior_state, display_scale) -> RoundRecord:
    """The round's record (round.json), with the earlier rounds' ensemble's error on it: measured now if
    the ensemble is at hand, read back if a killed run measured it, else retrained (seeded: the same)."""
    path = folder / ROUND_JSON
    saved = _numbers_of(path, ("new_data_mse",), float)
    note = _numbers_of(folder / "proposal.json", ("targeted", "explored", "capped"), int)
    err = saved.get("new_data_mse")
    if err is None and ok.any() and (models is not None or r > 0):  # round 0 with a prior: the prior's error
        if models is None:
            models = round_ensemble(data, recipe, plan, r, prior_state)
        err = new_data_error(models, U[ok], Y[ok], display_scale)
    per = list(run.per_signal_s) or [run.rig_seconds / max(1, int(imp.metrics.signals))] * int(imp.metrics.signals)
    rec = RoundRecord(
        r, folder.name, imp.artifact.key, int(imp.metrics.signals), int(imp.metrics.usable), float(run.rig_seconds),
        per, note.get("targeted", 0), note.get("explored", 0), note.get("capped", 0), err,
    )  # fmt: skip
    write_text_in(folder, ROUND_JSON, json.dumps(asdict(rec), indent=2))
    return rec


def _numbers_of(path: Path, names: tuple[str, ...], kind: type) -> dict:
    """The named numbers of a round's own record (absent file: none), checked: a round.json or
    proposal.json that was edited into something else is an integrity error naming it."""
    if not path.is_file():
        return {}
    raw = read_json_object(path, "a campaign round's record")
    out = {}
    for name in names:
        v = raw.get(name)
        if v is None:
            continue
        x = finite_number(v)
        if x is None or x < 0 or (kind is int and x != int(x)):
            raise IntegrityError(f"{path}: {name} is {v!r:.40}, not a number >= 0; remove the file and rerun")
        out[name] = kind(x)
    return out


def finite_number(v) -> float | None:
    """v as a float if a JSON file's value is a finite number (not a bool, not an integer too large for a
    float), else None: what a campaign reads back from its own records is checked by this alone."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    try:
        x = float(v)
    except OverflowError:
        return None
    return x if math.isfinite(x) else None


def _commit(
    store, recipe, plan, scale, imports: list[StageResult], rounds: list[RoundRecord], calibration: dict | None
) -> StageResult:
    """The campaign artifact of the rounds so far: their recordings as one data set, keyed by the rounds'
    import keys and the plan (the calibration, a function of round 0's recordings and the plan, is in
    its metrics)."""
    config = {
        "recipe": recipe.model_dump(mode="json"),
        "plan": plan_config(plan),
        "rounds": [i.artifact.key for i in imports],
    }
    first = imports[0].artifact
    extra = {
        "rig": {**first.manifest.get("rig", {}), "rig_seconds": sum(r.rig_seconds for r in rounds)},
        "source": str(Path(first.manifest.get("source", "")).parent),
    }
    spec = StageSpec(STAGE, config, {}, recipe.name, scale, recipe.model_dump(mode="json"), extra=extra)
    return run_stage(store, spec, lambda tmp: _merge_into(tmp, imports, rounds, calibration))


def _merge_into(
    tmp: Path, imports: list[StageResult], rounds: list[RoundRecord], calibration: dict | None = None
) -> CampaignMetrics:
    srcs = [open_zarr(i.artifact) for i in imports]
    g = zarr.open_group(str(tmp / "data.zarr"), mode="w")
    first = srcs[0]
    for name in sorted(set(first.array_keys()) - set(DERIVED_COORDINATES)):
        a0 = first[name]
        dims = tuple(a0.metadata.dimension_names or ())
        if dims and dims[0] == "sample":
            data = np.concatenate([s[name][:] for s in srcs])
        else:
            data = a0[:]
            for j, s in enumerate(srcs[1:], 1):
                if name not in s or s[name].shape != data.shape or not np.array_equal(s[name][:], data):
                    raise IntegrityError(
                        f"round {j} of the campaign recorded {name} differently from round 0 (another rate or "
                        f"record length): a campaign's rounds must share them; start a new campaign"
                    )
        chunks = (min(8192, max(1, len(data))),) + data.shape[1:] if dims and dims[0] == "sample" else data.shape
        a = g.create_array(name, shape=data.shape, dtype=data.dtype, chunks=chunks, dimension_names=dims or None)
        a[:] = data
        a.attrs.update(dict(a0.attrs))
    r_of = np.concatenate([np.full(s["u"].shape[0], j, dtype=np.int64) for j, s in enumerate(srcs)])
    a = g.create_array(
        "round", shape=r_of.shape, dtype="int64", chunks=(min(8192, len(r_of)),), dimension_names=("sample",)
    )
    a[:] = r_of
    label_coordinates(g, float(first.attrs["grid"]["f0_hz"]))
    per = np.concatenate([np.asarray(r.per_signal_s, dtype=np.float64) for r in rounds])
    metrics = CampaignMetrics(
        unit=str(first.attrs["display_unit"]),
        rounds=len(rounds),
        signals=int(sum(r.signals for r in rounds)),
        usable=int(sum(r.usable for r in rounds)),
        rig_seconds=float(sum(r.rig_seconds for r in rounds)),
        rig_seconds_per_signal_median=float(np.median(per)) if per.size else None,
        rig_seconds_per_signal_p90=float(np.quantile(per, 0.9)) if per.size else None,
        rig_seconds_per_signal_max=float(per.max()) if per.size else None,
        new_data_mse=[r.new_data_mse for r in rounds],
        round_signals=[r.signals for r in rounds],
        round_rig_seconds=[r.rig_seconds for r in rounds],
        calibration=calibration,
    )
    g.attrs.update({**dict(first.attrs), "stage": STAGE, "metrics": metrics.model_dump(mode="json")})
    return metrics


def _first_prior(recipe: Recipe, plan: Campaign, store: Store, scale: str, progress) -> StageResult:
    """The prior round 0 proposes with (`rough_prior_plan`), its messages naming the option that sized it."""
    first = rough_prior_plan(plan)
    option = "--prior-samples" if first.prior_samples == plan.prior_samples else "--rough-prior-samples"
    return _prior_surrogate(recipe, first, store, scale, progress, option)


def _prior_surrogate(
    recipe: Recipe, plan: Campaign, store: Store, scale: str, progress, option: str = "--prior-samples"
) -> StageResult:
    """The prior: a surrogate trained on `prior_samples` signals simulated on the rough model (the
    recipe's plant with `prior_params`), cached like any simulate/spectra/surrogate chain; `option` is the
    flag that sized it, for the messages."""
    from ..recipes import with_plant_overrides
    from .simulate import run_simulate, simulate_needs
    from .spectra import run_spectra
    from .surrogate import MIN_USABLE, run_fit_surrogate

    rough = with_plant_overrides(recipe, dict(plan.prior_params), "--prior-param")
    # pre-trained like a laptop-scale run: the rig's network (to fine-tune it), on many cheap signals
    pre = {"epochs": plan.prior_epochs, "patience": plan.prior_epochs, "batch_size": plan.prior_batch_size}
    pre["members"] = plan.prior_members  # each member of a later ensemble starts from its own
    rough = rough.model_copy(
        update={
            "excitation": rough.excitation.model_copy(update={"samples": plan.prior_samples}),
            "surrogate": rough.surrogate.model_copy(update=pre),
        }
    )
    what = f"the prior ({plan.prior_samples:,} simulated signals)"
    require_resources(simulate_needs(rough), None, store.root, what, fix=f"lower {option}")
    progress.log(f"prior: simulating {plan.prior_samples} signals on the rough model {dict(plan.prior_params)}")
    sim = run_simulate(rough, store, scale=scale, progress=progress)
    spec = run_spectra(store, from_key=sim.artifact.key, progress=progress)
    if spec.metrics.usable < MIN_USABLE:  # the surrogate's own message names no prior option
        raise UserError(
            f"the prior: only {spec.metrics.usable} of its {plan.prior_samples:,} simulated signals are usable "
            f"(the rest did not settle or diverged on the rough model {dict(plan.prior_params)}); a surrogate "
            f"needs {MIN_USABLE}: raise {option} (a prior is cheap: thousands of signals take minutes)"
        )
    return run_fit_surrogate(store, from_key=spec.artifact.key, recipe=rough, progress=progress)


def _finish(store, recipe, result, rounds, stopped, prior, progress) -> CampaignResult:
    from .spectra import run_spectra
    from .surrogate import run_fit_surrogate

    spec = run_spectra(store, from_key=result.artifact.key, progress=progress)
    prior_key = None if prior is None else prior.artifact.key
    sur = run_fit_surrogate(store, from_key=spec.artifact.key, recipe=recipe, progress=progress, prior_key=prior_key)
    return CampaignResult(result, spec, sur, rounds, stopped, prior)


def _calibration(
    root: Path, recipe: Recipe, plan: Campaign, U, Y, noise_var, display: tuple[float, str], progress
) -> dict:
    """calibrate_prior: the prior's parameters (the names of `plan.prior_params`) fitted to round 0's usable
    recordings (U, Y) [input unit, SI output unit] (`calibration.calibrate_plant`), as a record whose
    misfits are in the report unit (`display`: its scale from SI and its name), beside `rms_noise`, the
    misfit the recordings' noise alone gives (from `noise_var`, their spectra's noise variance [SI^2],
    over the rows fitted). Written to the campaign's calibration.json; a resumed campaign reads it back
    (checked) instead of fitting again: the fit plays the batch tens of times. The noise floor is a
    function of the recordings, so it is computed again, never read."""
    from ..calibration import calibrate_plant

    display_scale, unit = display
    path = root / CALIBRATION_JSON
    rows = calibration_rows(len(U))
    rms_noise = float(np.sqrt(np.mean(noise_var[rows]))) * display_scale
    if path.is_file():
        note = _calibration_of(path, plan, len(rows))
        progress.log(f"calibration: read back from {path}, fitting nothing")
    else:
        progress.log(
            f"calibration: fitting the prior's {', '.join(sorted(plan.prior_params))} to {len(rows)} of round 0's "
            f"{len(U)} usable recordings (each evaluation plays them all on the rough model)"
        )
        cal = calibrate_plant(recipe, dict(plan.prior_params), U[rows], Y[rows], max_ratio=CALIBRATION_RATIO)
        note = CalibrationRecord(  # the record CampaignMetrics checks strictly: plain floats, ints and names
            params=cal.params,
            start=cal.start,
            rms_start=cal.rms_start * display_scale,
            rms_fitted=cal.rms_fitted * display_scale,
            rms_noise=rms_noise,
            signals=cal.signals,
            evaluations=cal.evaluations,
            seconds=cal.seconds,
            at_bound=list(cal.at_bound),
        ).model_dump()
        write_text_in(root, CALIBRATION_JSON, json.dumps(note, indent=2))
    note["rms_noise"] = rms_noise
    progress.log(
        f"calibration: {calibration_line(note, unit)} ({note['evaluations']} evaluations, {note['seconds']:.0f} s)"
    )
    return note


CALIBRATION_RATIO = 2.0  # each calibrated parameter stays within this factor of the user's rough value
CALIBRATION_SIGNALS = 64  # a few parameters need far fewer than the 13 features x 64 residuals this gives


def calibration_rows(n: int) -> np.ndarray:
    """The rows of round 0's n usable recordings the calibration fits on: all of them up to
    CALIBRATION_SIGNALS, else that many spread evenly over the round (its play order walks the design, so
    every part of it is kept): each evaluation plays them all, and tens of evaluations make the fit."""
    if n <= CALIBRATION_SIGNALS:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, CALIBRATION_SIGNALS)).astype(np.int64))


def _calibration_of(path: Path, plan: Campaign, signals: int) -> dict:
    """A calibration.json read back, checked against the plan and round 0: an edited or foreign one is an
    integrity error naming the file (the prior every later round and the final surrogate start from
    would be built on it)."""
    raw = read_json_object(path, "a campaign's calibration")

    def bad(why: str) -> IntegrityError:
        return IntegrityError(f"{path}: {why}; remove the file and rerun: the calibration is fitted again")

    start, params = raw.get("start"), raw.get("params")
    names = set(plan.prior_params)
    for what, d in (("start", start), ("params", params)):
        if not isinstance(d, dict) or set(d) != names:
            raise bad(f"{what} must name the prior's parameters {sorted(names)}, got {str(d)[:80]}")
        for n, v in d.items():
            if (finite_number(v) or 0.0) <= 0:
                raise bad(f"{what}[{n!r}] is {v!r:.40}, not a number > 0")
    if any(float(start[n]) != float(plan.prior_params[n]) for n in names):
        raise bad(f"it was fitted from {start}, not from this campaign's prior {dict(plan.prior_params)}")
    for n in names:
        ratio = float(params[n]) / float(start[n])
        if not 1 / CALIBRATION_RATIO * (1 - 1e-9) <= ratio <= CALIBRATION_RATIO * (1 + 1e-9):
            raise bad(f"params[{n!r}] is {ratio:.3g} x the prior's, outside the fit's bounds (x{CALIBRATION_RATIO:g})")
    if raw.get("signals") != signals:
        raise bad(f"it was fitted on {raw.get('signals')!r:.20} recordings, round 0 gives it {signals}")
    out = {"params": {n: float(v) for n, v in params.items()}, "start": {n: float(v) for n, v in start.items()}}
    out["signals"] = signals
    for name, kind in (("rms_start", float), ("rms_fitted", float), ("evaluations", int), ("seconds", float)):
        v = raw.get(name)
        x = finite_number(v)
        if x is None or x < 0:
            raise bad(f"{name} is {v!r:.40}, not a number >= 0")
        out[name] = kind(x)
    at = raw.get("at_bound")
    if not isinstance(at, list) or not all(isinstance(n, str) and n in names for n in at):
        raise bad(f"at_bound must list some of {sorted(names)}, got {str(at)[:80]}")
    out["at_bound"] = [str(n) for n in at]
    return out
