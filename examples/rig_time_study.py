"""Rig-time study: tracking on the plant against the rig time a campaign spent, with and without a prior.

Each case runs a whole campaign against the virtual rig process (30 dB output noise, drift and clipping
checks on), then fit-generator and validate on the named references and the reference class, and
records the rig hours beside the compute seconds. Beside the campaigns: today's one-shot design (the
recipe's Latin Hypercube, played back to back) with as many signals as the same rig time buys.

    python examples/rig_time_study.py --plant friction --budgets 15min 30min 1h --seeds 0 1 2
    python examples/rig_time_study.py --plant eha --budgets 1h --prior 15min --one-shot 1h

Results: docs/results/<plant>/rig_time.json and .md, and rig_time.png.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from harmonicff.adapters import virtual_adapter
from harmonicff.cli_options import duration_s
from harmonicff.pipeline.acquire import run_acquire
from harmonicff.pipeline.campaign import campaign_plan, run_campaign
from harmonicff.pipeline.generator import run_fit_generator
from harmonicff.pipeline.spectra import run_spectra
from harmonicff.pipeline.surrogate import run_fit_surrogate
from harmonicff.pipeline.validate import run_validate
from harmonicff.recipes import load_recipe
from harmonicff.schemas import Campaign
from harmonicff.store import Store

REFS = {"friction": ["sin10deg", "sin7deg"], "eha": ["twoharm", "threeharm", "square45mm"]}
# the prior: the recipe's plant with the parameters that matter 20 % off (the rig is the recipe's plant)
PRIOR = {
    "friction": lambda p: {"a1": p.a1 * 1.2, "a2": p.a2 * 0.8, "alpha1": p.alpha1 * 1.2, "alpha2": p.alpha2 * 0.8},
    "eha": lambda p: {"beta": p.beta * 0.8, "P_s": p.P_s * 1.2, "C_d": p.C_d * 0.8},
}
PRIOR_SAMPLES = {"friction": 20000, "eha": 40000}
# drawn beside the points: the goal at 1 h, and the grid's limit (../shared/limits.md: the best
# input on the grid, bins zeroed; the EHA's with at most 4 components)
DEFAULT_START = Campaign.model_fields["start_fraction"].default  # a row names its start only when it is another
# drawn in colour in rig_time.png (median and min-max over seeds): no prior, the prior, today's design, and
# the calibrated prior as the README recommends it; every other variant is a grey point
HEADLINE = {
    "friction": [
        "campaign, surrogate of 4",
        "prior, surrogate of 4",
        "prior, surrogate of 4, calibrated prior",
        "one-shot",
    ],
    "eha": [
        "campaign",
        "prior",
        "prior, start 0.5, surrogate of 4, calibrated prior, prior of 160,000 signals x 400 epochs, "
        "the prior kept (no fine-tune)",
        "one-shot",
    ],
}
GOALS = {"sin10deg": 0.15, "sin7deg": 0.15, "twoharm": 1.8, "threeharm": 1.4}
LIMITS = {"sin10deg": 0.127, "sin7deg": 0.105, "twoharm": 1.35, "threeharm": 1.13}


def tracking(store: Store, rec, gen_key: str, plant: str) -> dict:
    row = {}
    for ref in REFS[plant]:
        m = run_validate(store, ref_name=ref, from_key=gen_key).metrics
        row[ref] = {"max_abs_error": m.max_abs_error, "max_error_at_input_bins": m.max_error_at_input_bins}
        row["class_time_mse"] = m.validation_references.time_mse
        row["unit"] = m.unit
    return row


@dataclass(frozen=True)
class Variant:
    """How a case differs from the plain campaign of its kind (each field: the option of the same name)."""

    judge: str = "model"
    pool: int = 1
    start_fraction: float | None = None
    members: int | None = None  # None: the rig scale's own
    prior_members: int | None = None  # None: the recipe's [campaign] table, else one
    reference_density: str = "uniform"
    calibrate: bool = False
    fine_tune_lr: float | None = None
    fine_tune_epochs: int | None = None
    prior_samples: int | None = None  # None: PRIOR_SAMPLES
    prior_epochs: int | None = None  # None: the recipe's [campaign] table, else the schema's
    rough_prior: tuple[int, int] | None = None  # calibrated: the rough prior's (signals, epochs); None: the prior's

    @classmethod
    def from_args(cls, a: argparse.Namespace) -> Variant:
        """The variant the command line asks for."""
        rough = None if a.rough_prior is None else tuple(a.rough_prior)
        same = ("judge", "start_fraction", "members", "prior_members", "reference_density", "fine_tune_lr")
        same += ("fine_tune_epochs", "prior_samples", "prior_epochs")
        return cls(
            pool=a.reference_pool, calibrate=a.calibrate_prior, rough_prior=rough, **{k: getattr(a, k) for k in same}
        )


def case_plan(plant: str, kind: str, budget_s: float, seed: int, rec, v: Variant) -> Campaign | None:
    """The campaign of a case on `rec` (None: the one-shot design); a prior's options apply to prior cases
    only, the rough prior's to calibrated ones."""
    if kind == "one-shot":
        return None
    prior = PRIOR[plant](rec.plant) if kind == "prior" else {}
    on_prior = {"prior_members": v.prior_members, "fine_tune_lr": v.fine_tune_lr}
    on_prior |= {"fine_tune_epochs": v.fine_tune_epochs, "prior_epochs": v.prior_epochs}
    more = {} if v.start_fraction is None else {"start_fraction": v.start_fraction}
    if kind == "prior":
        more |= {k: x for k, x in on_prior.items() if x is not None}
        more |= {"calibrate_prior": True} if v.calibrate else {}
        if v.rough_prior is not None and v.calibrate:  # it sizes nothing otherwise
            more |= {"rough_prior_samples": v.rough_prior[0], "rough_prior_epochs": v.rough_prior[1]}
    return campaign_plan(
        budget_s,
        prior_params=prior,
        prior_samples=(v.prior_samples or PRIOR_SAMPLES[plant]) if prior else 0,
        seed=seed,
        recipe=rec,
        reference_pool=v.pool,
        reference_density=v.reference_density,
        **more,
    )


def case_facts(kind: str, plan: Campaign | None, v: Variant) -> dict:
    """What a case is where its kind decides what a variant's option means, as its names and row record it:
    the start (the campaign's where it is not the schema's default, the flag, else the recipe's [campaign]
    table; the flag's for the one-shot design; None: the default), the prior's networks (the plan's, for a
    prior case only), whether the prior is calibrated and the rough prior's size (a calibrated prior case
    only: it sizes nothing otherwise)."""
    prior_case = kind == "prior"
    start = v.start_fraction if plan is None else plan.start_fraction
    calibrated = v.calibrate and prior_case
    return {
        "start_fraction": None if plan is not None and start == DEFAULT_START else start,
        "prior_members": plan.prior_members if prior_case else 1,
        "calibrated": calibrated,
        "rough_prior": list(v.rough_prior) if v.rough_prior is not None and calibrated else None,
    }


def case_names(kind: str, budget_s: float, seed: int, members: int, plan: Campaign | None, v: Variant) -> tuple:
    """A case's store folder and its row's label: the kind, budget and seed, then each way the case
    differs from the plain one (`members`: the final surrogate's networks). Both name cached stores and
    rows of rig_time.json, so a variant added later leaves every earlier name as it was: (folder, label)."""
    prior_case = kind == "prior"
    facts = case_facts(kind, plan, v)
    start_fraction, prior_members = facts["start_fraction"], facts["prior_members"]
    calibrated, rough = facts["calibrated"], facts["rough_prior"]
    name = f"{kind}-{int(budget_s)}s-seed{seed}" + ("" if v.judge == "model" else f"-{v.judge}-judge")
    start = "" if start_fraction is None else f"-start{start_fraction:g}"
    # a prior of one names no store or row differently: as before prior_members existed
    of_prior = "" if prior_members == 1 else f"-prior{prior_members}"
    density = v.reference_density != "uniform" and kind != "one-shot"
    # a prior of another size is another prior (and, calibrated, another campaign): its own store and row
    sized = (v.prior_samples is not None or v.prior_epochs is not None) and prior_case
    size = f"-prior{plan.prior_samples}x{plan.prior_epochs}" if sized else ""
    size += f"-rough{rough[0]}x{rough[1]}" if rough else ""  # another round 0: another campaign
    folder = name + ("" if v.pool == 1 else f"-pool{v.pool}") + start + of_prior
    # a calibrated prior is another campaign from round 1 on
    folder += (f"-{v.reference_density}" if density else "") + ("-calibrated" if calibrated else "") + size
    label = kind + ("" if v.judge == "model" else ", settling judged from the noisy output")
    label += "" if v.pool == 1 else f", reference pool {v.pool}"
    label += "" if start_fraction is None or kind == "one-shot" else f", start {start_fraction:g}"
    label += "" if members == 1 else f", surrogate of {members}"
    label += "" if prior_members == 1 else f", prior of {prior_members}"
    label += f", {v.reference_density} references" if density else ""
    label += ", calibrated prior" if calibrated else ""
    label += f", prior of {plan.prior_samples:,} signals x {plan.prior_epochs} epochs" if sized else ""
    label += f", rough prior of {rough[0]:,} x {rough[1]}" if rough else ""
    label += f", fine-tune lr {v.fine_tune_lr:g}" if v.fine_tune_lr is not None and prior_case else ""
    if v.fine_tune_epochs is not None and prior_case:
        kept = v.fine_tune_epochs == 0
        label += ", the prior kept (no fine-tune)" if kept else f", fine-tune {v.fine_tune_epochs} epochs"
    return folder, label


def one_case(plant: str, kind: str, budget_s: float, seed: int, root: Path, v: Variant = Variant()) -> dict:
    """Run one case (a campaign, a prior campaign or the one-shot design) and validate it: its row."""
    # an ensemble surrogate changes no round of a campaign: on the same store it refits, replaying nothing
    rec, scale = load_recipe(plant, "rig", {} if v.members is None else {"surrogate": {"members": v.members}})
    plan = case_plan(plant, kind, budget_s, seed, rec, v)
    folder, label = case_names(kind, budget_s, seed, rec.surrogate.members, plan, v)
    store = Store(root / folder)
    adapter = virtual_adapter(snr_db=30.0, seed=seed, chains="auto", judge=v.judge)
    t0, wall0 = time.perf_counter(), time.time()
    if plan is None:  # the recipe's design, as many signals as the campaign's rig time buys
        cost = {"friction": 6.1, "eha": 1.82}[plant]  # s per signal back to back (837 took 1.42 h; 2482, 1.26 h)
        n = int(budget_s / cost)
        one = rec.model_copy(update={"excitation": rec.excitation.model_copy(update={"samples": n, "seed": seed})})
        imp = run_acquire(one, store, adapter, scale=scale)
        spec = run_spectra(store, from_key=imp.artifact.key)
        sur = run_fit_surrogate(store, from_key=spec.artifact.key, recipe=one)
        rig_s, signals = imp.metrics.rig_seconds, imp.metrics.signals
    else:
        res = run_campaign(rec, store, adapter, plan, scale=scale)
        sur, rig_s, signals = res.surrogate, res.campaign.metrics.rig_seconds, res.campaign.metrics.signals
    t1 = time.perf_counter()
    gen = run_fit_generator(store, from_key=sur.artifact.key)
    t2 = time.perf_counter()
    prior_case = kind == "prior"
    facts = case_facts(kind, plan, v)
    row = {"kind": label, "reference_pool": v.pool, "start_fraction": facts["start_fraction"]}
    row["members"] = rec.surrogate.members
    row["prior_members"] = facts["prior_members"]
    row["reference_density"] = v.reference_density
    row["calibrated"] = facts["calibrated"]
    row["prior_samples"] = plan.prior_samples if plan is not None else 0
    row["prior_epochs"] = plan.prior_epochs if plan is not None and plan.prior_samples else None
    row["rough_prior"] = facts["rough_prior"]
    row["fine_tune_lr"] = v.fine_tune_lr if prior_case else None
    row["fine_tune_epochs"] = v.fine_tune_epochs if prior_case else None
    if row["calibrated"]:
        row["calibration"] = res.calibration
    row |= {"budget_s": budget_s, "seed": seed, "rig_seconds": rig_s, "signals": signals, "judge": v.judge}
    row |= {"surrogate_test_mse": sur.metrics.test_mse, "compute_s": {"acquire": t1 - t0, "generator": t2 - t1}}
    row |= tracking(store, rec, gen.artifact.key, plant)
    row["compute_s"]["validate"] = time.perf_counter() - t2
    # a case that validated now is timed from its start (its store may hold an earlier case's files, or a
    # prior chain copied in with their first times); one read whole from the cache reports the first run
    ran_now = any(p.stat().st_mtime >= wall0 for p in store.root.glob("validate/*/manifest.json"))
    row["timings"] = timings(store.root, since=wall0 if ran_now or v.members is not None else None)
    print(json.dumps(row), file=sys.stderr, flush=True)
    return row


def timings(root: Path, since: float | None = None) -> dict:
    """Wall seconds of a case from its store's files (so a rerun from the cache reports the first run):
    from the first file it wrote (`since`, the case's start, where the store holds an earlier case's
    files) to the last validate, the part the virtual rig's process took (export to rig.json, per
    batch), and the rest: harmonicff's own compute."""
    exports = [*root.glob("campaigns/*/round_*/excitation.json"), *root.glob("rig-runs/*/excitation.json")]
    if since is not None:
        exports = [e for e in exports if e.stat().st_mtime >= since]
    # the first file the case wrote (the store's lock database is rewritten all along: not its mtime)
    start = since or min(p.stat().st_mtime for p in root.rglob("*") if p.is_file() and p.name != ".store-lock")
    end = max(p.stat().st_mtime for p in root.glob("validate/*/manifest.json"))
    played = [e for e in exports if (e.parent / "rig.json").is_file()]
    rig = sum((e.parent / "rig.json").stat().st_mtime - e.stat().st_mtime for e in played)
    return {"wall_s": end - start, "virtual_rig_s": rig, "harmonicff_s": end - start - rig}


def spread(rows: list[dict], key, fmt: str = ".3g") -> str:
    """The median over seeds and, with more than one, (min–max)."""
    v = np.array([key(r) for r in rows])
    return f"{np.median(v):{fmt}} ({v.min():{fmt}}–{v.max():{fmt}})" if len(v) > 1 else f"{v[0]:{fmt}}"


def seed_spread(rows: list[dict], ref: str) -> tuple[list, list, list, list, str]:
    """A point per budget of one kind's rows: rig hours (median), max |e| on `ref` (median) and its distance
    to the min and the max over seeds, and the seed counts ("3", or "1/3" where budgets differ)."""
    hours, med, lo, hi, counts = [], [], [], [], set()
    for b in sorted({r["budget_s"] for r in rows}):
        g = [r for r in rows if r["budget_s"] == b]
        v = np.array([r[ref]["max_abs_error"] for r in g])
        hours.append(np.median([r["rig_seconds"] for r in g]) / 3600)
        med.append(np.median(v))
        lo.append(med[-1] - v.min())
        hi.append(v.max() - med[-1])
        counts.add(len(g))
    return hours, med, lo, hi, "/".join(str(n) for n in sorted(counts))


def write_report(plant: str, rows: list[dict], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "rig_time.json").write_text(json.dumps(rows, indent=2))
    unit = rows[0]["unit"]
    head = ["case", "seeds", "rig h", "signals", *[f"{r} max abs e / at its bins [{unit}]" for r in REFS[plant]]]
    head += [f"class time MSE [{unit}²]", "harmonicff compute min", "virtual rig sim min"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["kind"], r["budget_s"]), []).append(r)
    for (kind, budget), g in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1])):
        cells = [f"{kind} {budget / 3600:.3g} h", str(len(g)), spread(g, lambda r: r["rig_seconds"] / 3600)]
        cells.append(spread(g, lambda r: r["signals"], ".0f"))
        cells += [
            spread(g, lambda r, ref=ref: r[ref]["max_abs_error"])
            + " / "
            + spread(g, lambda r, ref=ref: r[ref]["max_error_at_input_bins"])
            for ref in REFS[plant]
        ]
        cells.append(spread(g, lambda r: r["class_time_mse"]))
        cells.append(spread(g, lambda r: r["timings"]["harmonicff_s"] / 60))
        cells.append(spread(g, lambda r: r["timings"]["virtual_rig_s"] / 60))
        lines.append("| " + " | ".join(cells) + " |")
    (out / "rig_time.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    from harmonicff.report import save

    plt, fig = draw(plant, rows)
    save(plt, fig, out / "rig_time.png")


def draw(plant: str, rows: list[dict]):
    """(pyplot, figure): max |e| on each named reference against rig time, a panel a reference; the
    `HEADLINE` kinds as a median and min-max bar a budget, every other row a grey point."""
    from harmonicff.report import figure, legend_outside, plain_pyplot

    unit = rows[0]["unit"]
    plt = plain_pyplot()
    fig, axes = figure(plt, 1, len(REFS[plant]), (5 * len(REFS[plant]) + 3, 3.6), sharey=False)
    headline = [k for k in HEADLINE[plant] if k in {r["kind"] for r in rows}]
    for ax, ref in zip(np.atleast_1d(axes), REFS[plant], strict=True):
        others = [(r["rig_seconds"] / 3600, r[ref]["max_abs_error"]) for r in rows if r["kind"] not in headline]
        if others:  # every variant is drawn, the ones the README recommends in colour
            x, y = zip(*others, strict=True)
            ax.plot(x, y, ".", color="0.7", label="other variants (rig_time.md)")
        for kind, marker in zip(headline, itertools.cycle("os^vD"), strict=False):
            hours, med, lo, hi, seeds = seed_spread([r for r in rows if r["kind"] == kind], ref)
            label = f"{kind} ({seeds} seed{'s' if seeds != '1' else ''})"
            ax.errorbar(hours, med, yerr=[lo, hi], fmt=marker + "-", capsize=3, label=label)
        if ref in GOALS:
            ax.axhline(GOALS[ref], color="k", ls="--", lw=1, label="goal")
            ax.axhline(LIMITS[ref], color="g", ls=":", lw=1, label="grid limit")
        top = 1.3 * max(1.0, max(r["rig_seconds"] for r in rows) / 3600)
        bottom = 0.7 * min(r["rig_seconds"] for r in rows) / 3600
        ax.set(xlabel="rig time [h]", ylabel=f"max |e| [{unit}]", title=ref, xscale="log", xlim=(bottom, top))
        ax.set_ylim(0, None)
        ticks = [t for t in (1 / 12, 0.25, 0.5, 1.0, 2.0, 4.0) if bottom <= t <= top]
        ax.set_xticks(ticks, [f"{t * 60:.0f} min" if t < 1 else f"{t:g} h" for t in ticks])
        ax.set_xticks([], minor=True)  # plain text ticks: the report's style draws no mathtext
        ax.grid(True, alpha=0.3)
    panels = list(np.atleast_1d(axes))
    legend_outside(panels[-1], panels[:-1])  # the last panel may have no goal lines: every panel's entries
    return plt, fig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plant", default="friction", choices=sorted(REFS))
    ap.add_argument("--budgets", nargs="*", default=["1h"], help="campaign budgets, e.g. 15min 1h")
    ap.add_argument("--prior", nargs="*", default=[], help="budgets of campaigns with the 20 %% off prior")
    ap.add_argument("--one-shot", nargs="*", default=[], help="rig times of the one-shot design beside them")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument(
        "--judge",
        choices=("model", "noisy"),
        default="model",
        help="the virtual rig judges settling from the model's output, or from the noisy output as a rig must",
    )
    ap.add_argument("--reference-pool", type=int, default=1, help="campaigns: class references drawn per signal")
    ap.add_argument(
        "--start-fraction", type=float, default=None, help="campaigns: share of the budget for the space-filling start"
    )
    ap.add_argument(
        "--members", type=int, default=None, help="the final surrogate's ensemble members (default: the rig scale's)"
    )
    ap.add_argument(
        "--prior-members",
        type=int,
        default=None,
        help="prior cases: networks the prior pre-trains, member k fine-tuned from member k (default: the "
        "recipe's [campaign] table, else 1)",
    )
    ap.add_argument(
        "--reference-density",
        choices=("uniform", "arcsine"),
        default="uniform",
        help="campaigns: how a round draws the class references it targets (Campaign.reference_density)",
    )
    ap.add_argument(
        "--calibrate-prior",
        action="store_true",
        help="prior cases: fit the prior's parameters to round 0, then pre-train it again (Campaign.calibrate_prior)",
    )
    ap.add_argument(
        "--fine-tune-lr",
        type=float,
        default=None,
        help="prior cases: learning rate of the final surrogate fine-tuned from the prior (Campaign.fine_tune_lr)",
    )
    ap.add_argument(
        "--fine-tune-epochs",
        type=int,
        default=None,
        help="prior cases: epochs of that fine-tune (0: the prior kept as it is; Campaign.fine_tune_epochs)",
    )
    ap.add_argument(
        "--prior-samples",
        type=int,
        default=None,
        help=f"prior cases: signals simulated on the prior model (default: {PRIOR_SAMPLES})",
    )
    ap.add_argument(
        "--prior-epochs",
        type=int,
        default=None,
        help="prior cases: epochs of the prior's pre-training (default: the recipe's [campaign] table, else the "
        "schema's; Campaign.prior_epochs)",
    )
    ap.add_argument(
        "--rough-prior",
        type=int,
        nargs=2,
        default=None,
        metavar=("SIGNALS", "EPOCHS"),
        help="calibrated prior cases: the rough prior's own signals and epochs (it proposes round 0 only; "
        "Campaign.rough_prior_samples, rough_prior_epochs; default: the prior's)",
    )
    ap.add_argument(
        "--merge",
        action="store_true",
        help="add this run's rows to OUT/<plant>/rig_time.json (a row of the same case, budget and seed "
        "replaced) and redraw the whole report from it; with no cases (`--budgets` given with no budget: its "
        "default is 1h), only redraw",
    )
    ap.add_argument("--work", default=".harmonicff-study", help="stores of the cases (cached between runs)")
    ap.add_argument("--out", default="docs/results")
    a = ap.parse_args()
    cases = [("campaign", b) for b in a.budgets] + [("prior", b) for b in a.prior]
    cases += [("one-shot", b) for b in a.one_shot]
    v = Variant.from_args(a)
    rows = [one_case(a.plant, k, duration_s(b), s, Path(a.work) / a.plant, v) for k, b in cases for s in a.seeds]
    out = Path(a.out) / a.plant
    if a.merge and (out / "rig_time.json").is_file():
        case = lambda r: (r["kind"], r["budget_s"], r["seed"])  # noqa: E731
        new = {case(r) for r in rows}
        rows = [r for r in json.loads((out / "rig_time.json").read_text()) if case(r) not in new] + rows
    if not rows:
        ap.error("no cases to run (give --budgets, --prior or --one-shot) and nothing to --merge with")
    write_report(a.plant, rows, out)


if __name__ == "__main__":
    main()
