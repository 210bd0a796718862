"""Refine one task through the virtual rig (30 dB output noise) from a campaign's generator, and validate
the refined input on the plant: the rig seconds the trials took against the error before and after.

    python examples/refine_rig_study.py --store study/eha/campaign-3600s-seed1 --refs twoharm threeharm \
        --seed 1 --out docs/results/eha/refine_rig.json

`--store` is a store a campaign and fit-generator wrote (e.g. one case of `rig_time_study.py`); its
newest generator is refined. `--sets N` refines the N component sets the surrogate ranks best and keeps
the one the rig tracks best; `--match input-bins` zeroes the input's own bins instead of fitting the grid;
`--rig-periods N` logs N periods a trial (more average the noise out of the measured harmonics, for more
rig time). Rows already in `--out` for the same generator, reference, sets, match and periods are
replaced, new ones appended.

`--rejudge OUT --class N` judges the class rows of `--out` (refined from the draw of N) again from the
trials they recorded, as refine judges them now, with `--store` the folder their stores are in: each
trial on the plant at the limit's own tolerance beside its tracking from the rig's record; nothing is
played (`--figure` draws the first row's store's rows at `--rig-periods` from them).

`--summary` prints, for each generator with class rows in `--out` (and `--rows`), how many of the
class-limit study's references are within 1.2x their limit, each at its best refined row or, if none, its
open loop; `--figure` then draws `--seed`'s generator's best row of each reference refined:

    python examples/refine_rig_study.py --summary --out docs/results/eha/refine_class_stop51.json \
        --rows docs/results/eha/refine_class_stop50.json docs/results/eha/refine_class_stop49.json \
        --limits docs/results/eha/class_limit.json --seed 1 --figure docs/results/eha/refine_class_stop51.png

`--class N` refines the N references of the class `class_limit_study.py` draws (validate's seed: no
stage trained on them; `--only I J` picks some by index), each as a reference file of one period;
`--limits` names that study's JSON, and each row gets its reference's limit from the result of the same
generator (and `--figure` draws them against it, with the rig's resolution: `noise_rss`):

    python examples/refine_rig_study.py --store W --class 20 --only 0 2 --limits docs/results/eha/class_limit.json \
        --figure docs/results/eha/refine_class.png
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from harmonicff.adapters import virtual_adapter
from harmonicff.pipeline.common import recipe_of
from harmonicff.pipeline.refine import TRACKING, TRACKING_SE, returned_trial, rig_tracking, run_refine
from harmonicff.pipeline.rig_trial import RigTrials, trial_recipe
from harmonicff.pipeline.validate import run_validate
from harmonicff.plants import build_plant
from harmonicff.spectral import synthesise
from harmonicff.store import MANIFEST, Artifact, Store, read_manifest

sys.path.insert(0, str(Path(__file__).parent))
from class_limit_study import class_references, max_errors, steady_spectra  # noqa: E402

CLASS_FILE_SAMPLES = 1024  # samples of one period in a class reference's file: its grid part, exactly


def refine_row(
    store: Store,
    gen_key: str,
    ref: str,
    trials: int,
    seed: int,
    sets: int = 1,
    match: str = "grid",
    rig_periods: int = 4,
    ref_file: Path | None = None,
) -> dict:
    """Validate, refine on the virtual rig and validate again the task `ref` (a named reference, or the
    reference in `ref_file`, then `ref` only names the row)."""
    t0 = time.perf_counter()
    task = {"ref_name": ref} if ref_file is None else {"ref_file": ref_file}
    before = run_validate(store, from_key=gen_key, **task).metrics
    rig = virtual_adapter(snr_db=30.0, seed=seed)
    how = {"trials": trials, "sets": sets, "match": match, "rig_periods": rig_periods}
    refined = run_refine(store, from_key=gen_key, rig=rig, **how, **task)
    after = run_validate(store, from_key=refined.artifact.key, **task).metrics
    history = json.loads(refined.artifact.file("report.json").read_text())["history"]
    return {
        "seed": seed,
        "reference": ref,
        "unit": after.unit,
        "generator": gen_key,
        "refine": refined.artifact.key,
        "trials": refined.metrics.trials,
        "sets": sets,
        "match": match,
        "rig_periods": rig_periods,
        "input_bins": refined.metrics.input_bins,
        "result_trial": refined.metrics.result_trial,
        "set_results": [r.model_dump() for r in refined.metrics.sets or []],
        "rig_seconds": refined.metrics.rig_seconds,
        "before_max_abs_error": before.max_abs_error,
        "before_max_error_at_input_bins": before.max_error_at_input_bins,
        "after_max_abs_error": after.max_abs_error,
        "after_max_error_at_input_bins": after.max_error_at_input_bins,
        "noise_rss": noise_rss(history),
        "compute_s": time.perf_counter() - t0,
    }


def noise_rss(history: list[dict]) -> float:
    """The rig's resolution of a max |e| from harmonics: the root sum square over the grid's bins of each
    bin's standard error, the median over a refine's trials [the report unit]. An error under it is not
    told apart from the noise of one trial."""
    return float(np.median([np.sqrt(np.sum(np.square(t["noise_per_bin"]))) for t in history]))


def rejudge(row: dict, stores: Path, n_class: int) -> dict:
    """A class row's recorded rig trials judged again, none played: each trial's input on the plant at the
    class-limit study's tolerance (the limit's own, `rig_trial.trial_recipe`'s) and its tracking from its
    record as refine judges it today (`refine.rig_tracking`); the trial refine returned then (the last one
    J_FF kept: stop 47's rule), the one it returns today (`refine.returned_trial`: the lower of the start
    and the last kept one, by J_FF where their tracking is within the noise, unless another beats it beyond
    the noise; J_FF as the trial recorded it), the lowest tracking (stop 48's rule),
    and the best of them on the plant [the report unit]."""
    store = Store(stores / row["store"])
    # refine's format was 5 then: its artifact no longer verifies as this version's, and is read as data
    folder = store.folder("refine", row["refine"])
    art = Artifact("refine", row["refine"], folder, read_manifest(folder / MANIFEST))
    history = json.loads(art.file("report.json").read_text())["history"]
    recipe = recipe_of(art)
    ref = class_references(recipe, n_class)[int(row["reference"].split()[1])]  # the draw depends on its size
    u = np.array([h["u_features"] for h in history])
    _, y, _ = steady_spectra(trial_recipe(recipe), u)
    scale = build_plant(recipe.plant).display_scale
    on_plant = max_errors(recipe, np.repeat(ref[None], len(u), 0), y)
    root = store.root / "rig-runs" / f"refine-{art.key[:16]}"
    trials = RigTrials(virtual_adapter(snr_db=30.0, seed=row["seed"]), recipe, store, root, periods=row["rig_periods"])
    records = []
    for i, h in enumerate(history):
        t = trials(h["trial"], np.asarray(h["u_features"]))
        if not t.replayed:
            raise RuntimeError(f"trial {h['trial']} of {row['reference']} was not recorded in {root}")
        peak, _, peak_se = rig_tracking(t.spectrum, t.spectrum_se, ref, len(t.t_s))
        records.append({TRACKING: peak, TRACKING_SE: peak_se, "j_ff_measured": h["j_ff_measured"], "trial": i})
    tracking = np.array([r[TRACKING] for r in records])
    then = [h for h in history if h["step"] == 0.0 or h.get("kept")][-1]["trial"]
    now = returned_trial(records, records[then], "grid")["trial"]
    lowest = int(np.argmin(tracking))
    same = {k: row[k] for k in ("reference", "unit", "store", "rig_periods", "limit", "noise_rss")}
    return same | {
        "on_plant": (on_plant * scale).tolist(),
        "tracking": (tracking * scale).tolist(),
        "returned_then": then,
        "returned_now": now,
        "returned_lowest": lowest,
        "then": float(on_plant[then] * scale),
        "now": float(on_plant[now] * scale),
        "lowest": float(on_plant[lowest] * scale),
        "best": float(on_plant.min() * scale),
    }


def rejudge_rows(rows: list[dict], stores: Path, n_class: int, out: Path, figure_path, periods: int) -> None:
    """`rejudge` each of `rows`, printed and written to `out` as each is judged, then how many are within
    1.2x of their limit; with `figure_path`, the first row's store's rows at `periods` drawn: trial 0
    (validate's input) and the returned trial on the plant."""
    judged = []
    for r in rows:
        judged.append(rejudge(r, stores, n_class))
        j, lim = judged[-1], judged[-1]["limit"]
        then, now = f"{j['then']:.3g} ({j['then'] / lim:.2f}x)", f"{j['now']:.3g} ({j['now'] / lim:.2f}x)"
        where = f"{j['reference']:>9} {j['store']} {j['rig_periods']} periods, limit {lim:.3g}"
        print(f"{where}: returned then {then}, now {now}", flush=True)
        out.write_text(json.dumps(judged, indent=2))
    for k in ("then", "lowest", "now", "best"):
        print(f"{k}: {sum(j[k] <= 1.2 * j['limit'] for j in judged)} of {len(judged)} rows within 1.2x")
    if figure_path:
        drawn = [j for j in judged if j["store"] == judged[0]["store"] and j["rig_periods"] == periods]
        figure(
            [j | {"before_max_abs_error": j["on_plant"][0], "after_max_abs_error": j["now"]} for j in drawn],
            figure_path,
        )


def class_reference_files(recipe, n: int, only: list[int] | None, folder: Path) -> dict[str, Path]:
    """The class-limit study's n class references (those in `only`, by index), each written to `folder` as
    a reference file of one period of samples [the plant's SI output unit]: {"class i": its file}."""
    feats = class_references(recipe, n)
    picked = range(n) if only is None else only
    files = {}
    for i in picked:
        y = synthesise(feats[i][None, :], recipe.grid.harmonics, CLASS_FILE_SAMPLES)[0]
        path = folder / f"class{i}.toml"
        path.write_text(f'name = "class {i}"\n[samples]\nvalues = [{", ".join(repr(float(v)) for v in y)}]\n')
        files[f"class {i}"] = path
    return files


def with_limits(rows: list[dict], limits: list[dict]) -> None:
    """Each row's reference's limit from the class-limit study's result of the row's generator, and the
    refined max |e| against it, where the study has one."""
    for row in rows:
        for res in limits:
            if res["generator"] != row["generator"]:
                continue
            lim = {r["reference"]: r for r in res["rows"]}.get(row["reference"])
            if lim is not None:
                row["limit"], row["open_loop_study"] = lim["limit"], lim["open_loop"]
                row["after_ratio"] = row["after_max_abs_error"] / lim["limit"]


def class_summary(rows: list[dict], limits: list[dict], within: float = 1.2) -> list[dict]:
    """Each generator of the class-limit study's `limits` with class rows in `rows`: every class reference
    at its best refined ratio over the rows of it (any sets and periods) or, where none was refined, at
    its open loop (the study's); how many are within `within` x their limit, the ratios' median and max,
    the excess over the limit (median and max, [the report unit]) and the refined rows' rig seconds."""
    out = []
    for res in limits:
        mine = best_by_reference(rows, res["generator"])
        if not mine:
            continue
        per_ref = []
        for lim in (r for r in res["rows"] if r["reference"].startswith("class ")):
            best = mine.get(lim["reference"])
            after = best["after_max_abs_error"] if best else lim["open_loop"]
            per_ref.append((lim["reference"], after / lim["limit"], max(after - lim["limit"], 0.0), best))
        ratio = np.array([p[1] for p in per_ref])
        excess = np.array([p[2] for p in per_ref])
        rig = [p[3]["rig_seconds"] for p in per_ref if p[3]]
        out.append({
            "generator": res["generator"], "store": res.get("store"), "references": len(per_ref),
            "refined": len(rig), "within": int(np.sum(ratio <= within)), "ratio_median": float(np.median(ratio)),
            "ratio_max": float(ratio.max()), "excess_median": float(np.median(excess)),
            "excess_max": float(excess.max()), "rig_seconds": [min(rig), max(rig)],
            "misses": [p[0] for p in per_ref if p[1] > within],
        })  # fmt: skip
    return out


def best_by_reference(rows: list[dict], generator: str) -> dict[str, dict]:
    """The generator's best row (lowest ratio to its limit, over any sets and periods) of each class
    reference refined, by reference name."""
    best = {}
    for r in rows:
        if r["generator"] == generator and "after_ratio" in r and r["reference"].startswith("class "):
            if r["reference"] not in best or r["after_ratio"] < best[r["reference"]]["after_ratio"]:
                best[r["reference"]] = r
    return best


def best_rows(rows: list[dict], generator: str) -> list[dict]:
    """`best_by_reference` in class order, each row named with the levers it took (periods a trial other
    than 16, sets other than 1): what `--summary --figure` draws."""
    out = []
    for name, r in sorted(best_by_reference(rows, generator).items(), key=lambda kv: int(kv[0].split()[1])):
        _, _, sets, _, periods = case(r)
        levers = ([f"{periods} periods"] if periods != 16 else []) + ([f"{sets} sets"] if sets > 1 else [])
        out.append({**r, "reference": name + (f" ({', '.join(levers)})" if levers else "")})
    return out


def figure(rows: list[dict], path: Path) -> None:
    """`draw(rows)` saved as a PNG at `path`."""
    import matplotlib.pyplot as plt

    fig = draw(rows)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def draw(rows: list[dict]):
    """Each row with a limit: its open loop (validate's input, hollow) and the refined input (filled) on the
    plant against the reference's limit, joined; the rig's resolution as a cross; the limit and 1.2x it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5))
    lim = np.array([r["limit"] for r in rows])
    before = np.array([r["before_max_abs_error"] for r in rows])
    after = np.array([r["after_max_abs_error"] for r in rows])
    for x, y0, y1 in zip(lim, before, after, strict=True):
        ax.plot([x, x], [y0, y1], color="0.6", lw=0.8)
    ax.scatter(lim, before, facecolors="none", edgecolors="C0", label="open loop (validate's input)")
    ax.scatter(lim, after, color="C1", label="refined on the rig, then played on the plant")
    resolution = [r.get("noise_rss", np.nan) for r in rows]  # rows from before it was recorded have none
    ax.scatter(lim, resolution, marker="x", color="0.3", label="the rig's resolution (noise rss)")
    for r in rows:
        ax.annotate(r["reference"], (r["limit"], r["after_max_abs_error"]), fontsize=7, xytext=(3, -9),
                    textcoords="offset points")  # fmt: skip
    x = np.array([lim.min() / 1.5, lim.max() * 1.5])
    ax.plot(x, x, "k-", lw=0.8, label="the grid's limit")
    ax.plot(x, 1.2 * x, "k--", lw=0.8, label="1.2x the limit")
    unit = rows[0]["unit"]
    ax.set(xscale="log", yscale="log", xlabel=f"limit: best input on the grid [{unit}]", ylabel=f"max |e| [{unit}]")
    ax.set(title="refine on the rig, references of the class")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def case(row: dict) -> tuple:
    """What a row measured: its generator, reference, sets, match and periods logged per trial (rows from
    before name none of the last three)."""
    return (
        row["generator"],
        row["reference"],
        row.get("sets", 1),
        row.get("match", "input-bins"),
        row.get("rig_periods", 4),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--store", type=Path, default=None, help="the campaign's store (not with --summary)")
    ap.add_argument("--refs", nargs="+", default=[], help="named references")
    ap.add_argument("--class", dest="n_class", type=int, default=0, help="the class-limit study's N class references")
    ap.add_argument("--only", type=int, nargs="+", default=None, help="with --class: these of them (index)")
    ap.add_argument("--limits", type=Path, default=None, help="the class-limit study's JSON: each row's limit")
    ap.add_argument("--trials", type=int, default=12, help="trials after the first")
    ap.add_argument("--seed", type=int, default=0, help="the virtual rig's noise seed")
    ap.add_argument("--sets", type=int, default=1, help="component sets refined (F's lowest J_FF first)")
    ap.add_argument("--match", default="grid", help="grid or input-bins (refine --match)")
    ap.add_argument("--rig-periods", type=int, default=4, help="periods the rig logs per trial (refine --rig-periods)")
    ap.add_argument("--out", type=Path, default=None, help="a JSON list of rows to add to")
    ap.add_argument("--figure", type=Path, default=None, help="with --limits: the rows against their limits (PNG)")
    ap.add_argument(
        "--rejudge",
        type=Path,
        default=None,
        help="judge the class rows of --out again from their recorded trials (`rejudge`), --store the folder "
        "of their stores, and write them here; nothing is played. With --figure, the first row's store's rows "
        "at --rig-periods are drawn, on the plant at the limit's tolerance",
    )
    ap.add_argument(
        "--summary",
        action="store_true",
        help="print each generator's class from the rows of --out (and --rows) and --limits (`class_summary`); "
        "nothing is played. With --figure, --seed's generator's best row of each class reference is drawn",
    )
    ap.add_argument("--rows", type=Path, nargs="+", default=[], help="with --summary: more JSON lists of rows")
    a = ap.parse_args()
    if a.summary:
        if not (a.out and a.limits):
            ap.error("--summary reads --out (the rows) and --limits (the class-limit study)")
        rows = [r for f in (a.out, *a.rows) for r in json.loads(f.read_text())]
        for line in class_summary(rows, json.loads(a.limits.read_text())):
            print(json.dumps(line))
        if a.figure:
            gens = {r["generator"] for r in rows if r.get("seed") == a.seed and r["reference"].startswith("class ")}
            if len(gens) != 1:
                ap.error(f"--figure with --summary draws one generator: the rows of --seed {a.seed} name {len(gens)}")
            figure(best_rows(rows, gens.pop()), a.figure)
        return
    if a.store is None:
        ap.error("--store is needed to refine or rejudge")
    if a.rejudge:
        if a.n_class < 1:
            ap.error("--rejudge needs --class N, the draw its rows were refined from")
        rows = [r for r in json.loads(a.out.read_text()) if r["reference"].startswith("class ")]
        rejudge_rows(rows, a.store, a.n_class, a.rejudge, a.figure, a.rig_periods)
        return
    if not a.refs and a.n_class < 1:
        ap.error("give --refs NAME ... or --class N (N >= 1)")
    if a.only is not None and (a.n_class < 1 or not all(0 <= i < a.n_class for i in a.only)):
        ap.error(f"--only takes indices of the --class draw, 0 to {a.n_class - 1}")
    store = Store(a.store)
    gen = store.latest("generator")
    limits = json.loads(a.limits.read_text()) if a.limits else []
    rows = json.loads(a.out.read_text()) if a.out and a.out.exists() else []
    with tempfile.TemporaryDirectory() as folder:
        tasks = {r: None for r in a.refs}
        if a.n_class:
            tasks |= class_reference_files(recipe_of(gen), a.n_class, a.only, Path(folder))
        for ref, ref_file in tasks.items():
            row = refine_row(store, gen.key, ref, a.trials, a.seed, a.sets, a.match, a.rig_periods, ref_file)
            with_limits([row], limits)
            print(json.dumps(row), flush=True)
            rows = [r for r in rows if case(r) != case(row)] + [row]
            if a.out:  # after every row: a killed study keeps what it measured
                a.out.parent.mkdir(parents=True, exist_ok=True)
                a.out.write_text(json.dumps(rows, indent=2))
    if a.figure:
        this_run = (a.sets, a.match, a.rig_periods)  # one row a reference: those refined as this run refines
        figure([r for r in rows if "limit" in r and r["generator"] == gen.key and case(r)[2:] == this_run], a.figure)


if __name__ == "__main__":
    main()
