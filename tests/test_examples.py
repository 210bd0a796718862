"""The example scripts chain the CLI end to end at the quick scale, for both case studies."""

import json
import os
import subprocess

import numpy as np
import pytest
import torch

from .conftest import PLANTS, REPO


# the EHA script costs ~1 min (eager EHA play-back in every validate): slow; the friction one and the rig
# workflow below run in the default suite
@pytest.mark.parametrize("plant", [PLANTS[0], pytest.param(PLANTS[1], marks=pytest.mark.slow)])
def test_example_script_quick(tmp_path, plant):
    env = dict(os.environ, SCALE="quick", STORE=str(tmp_path / "st"))
    p = subprocess.run(
        ["bash", str(REPO / "examples" / f"{plant}.sh")], env=env, capture_output=True, text=True, cwd=tmp_path
    )
    assert p.returncode == 0, p.stderr
    from harmonicff.store import Store

    st = Store(tmp_path / "st")
    for stage in ("simulate", "spectra", "surrogate", "generator"):
        assert st.latest(stage, plant).plant == plant  # every stage's artifact is there
    refs = {a.manifest["config"]["reference"] for a in st.artifacts("validate")}
    assert refs == ({"sin7deg", "sin10deg"} if plant == "friction" else {"twoharm", "threeharm", "square45mm"})
    assert "max |e|" in p.stderr  # the validation table reached the user


@pytest.mark.slow  # 37 s; test_acquire runs the virtual rig process and import in the default run
def test_rig_workflow_script_quick(tmp_path):
    """examples/rig.sh: excite -> virtual rig (30 dB, 333.3 Hz) -> import -> ... -> validate -> export."""
    env = dict(os.environ, SCALE="quick", STORE=str(tmp_path / "st"), RUN=str(tmp_path / "run"))
    p = subprocess.run(
        ["bash", str(REPO / "examples" / "rig.sh")], env=env, capture_output=True, text=True, cwd=tmp_path
    )
    assert p.returncode == 0, p.stderr
    from harmonicff.store import Store

    st = Store(tmp_path / "st")
    assert not st.artifacts("simulate")  # nothing was simulated by the pipeline: the data came in by import
    imp = st.latest("import", "friction").manifest["metrics"]
    assert imp["resampled"] and imp["periods"] == 4
    assert abs(imp["snr_db_y_median"] - 30.0) < 1.0  # the spline resampling shaves a little noise off
    val = st.latest("validate", "friction")
    assert val.manifest["metrics"]["data"]["source"] == "import"
    assert "estimated SNR of y" in val.file("report.md").read_text()
    # validate played the recipe's model, not the rig: the report and the command say so
    assert "of the recipe's plant model, simulated, not of the rig" in val.file("report.md").read_text()
    assert "these errors are of the recipe's plant model" in p.stderr
    assert (tmp_path / "run" / "feedforward" / "sin10deg.csv").is_file()


@pytest.mark.slow  # 68 s; test_campaign runs a campaign through the virtual rig process in the default run
def test_campaign_script_quick(tmp_path):
    """examples/campaign.sh at the quick scale: acquire --budget on the virtual rig process, then
    fit-generator, validate and export on the campaign's data, within the budget."""
    env = dict(os.environ, SCALE="quick", STORE=str(tmp_path / "st"), OUT=str(tmp_path / "ff"))
    p = subprocess.run(
        ["bash", str(REPO / "examples" / "campaign.sh")], env=env, capture_output=True, text=True, cwd=tmp_path
    )
    assert p.returncode == 0, p.stderr
    from harmonicff.store import Store

    st = Store(tmp_path / "st")
    assert not st.artifacts("simulate")  # the data came from the rig
    camp = st.latest("campaign", "friction").manifest["metrics"]
    assert 0 < camp["rig_seconds"] <= 500 and camp["rounds"] >= 2
    val = st.latest("validate", "friction").manifest["metrics"]
    assert val["data"]["source"] == "campaign" and val["data"]["rig_seconds"] == camp["rig_seconds"]
    assert {p.name for p in (tmp_path / "ff").glob("*.csv")} == {"sin10deg.csv", "sin7deg.csv"}


@pytest.mark.slow  # ~1 min: the study's LM and refine, each on the physics plant
def test_the_class_limit_studys_plant_lm_finds_the_limit_refine_and_limits_md_find(quick_runs):
    """examples/class_limit_study.py: its Levenberg-Marquardt on the plant's steady state (finite
    differences, the virtual rig's settling pool) reaches the max |e| that refine reaches on the physics
    plant from the same generator by another method (the surrogate's Jacobian with Broyden updates,
    played through playback), and the one ../shared/limits.md gives for sin10deg (0.127 deg, bins zeroed),
    from an open loop that the quick scale leaves 20x above it."""
    from harmonicff.pipeline.refine import run_refine

    study = _example("class_limit_study")
    st = quick_runs["friction"][0]
    res = study.study(st, 1, ["sin10deg"], 1, 8)
    row = res["rows"][-1]
    res_refine = run_refine(st, ref_name="sin10deg", trials=10)
    refined = res_refine.metrics
    last = json.loads((res_refine.artifact.path / "report.json").read_text())["history"][-1]
    assert row["open_loop"] > 10 * row["limit"]
    assert row["open_loop"] == pytest.approx(refined.initial_max_abs_error, rel=1e-3)  # the same input
    # both solve the grid's least squares: refine's last trial is at the LM's optimum; what refine returns
    # is the trial with the lowest max |e| (one on the way there may be lower: 0.1262 against 0.1268)
    assert last["j_ff_measured"] < 1e-12 and row["limit"] == pytest.approx(last["max_abs_error"], rel=1e-5)
    assert refined.max_abs_error <= last["max_abs_error"]
    assert row["limit"] == pytest.approx(0.127, rel=0.02)
    assert res["class_references"] == 1 and res["rows"][0]["limit"] <= res["rows"][0]["open_loop"]


def _example(name: str):
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location(name, REPO / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # a dataclass in it looks its module up there
    spec.loader.exec_module(module)
    return module


def test_the_class_limit_figure_draws_every_generator_in_its_json():
    """class_limit.png once drew the first five results of its JSON and dropped the rest without a word."""
    study = _example("class_limit_study")

    def rows(k):  # three class references and one named, distinct per generator
        cls = [{"reference": f"class {i}", "open_loop": 0.2 + 0.01 * k + i, "limit": 0.1 + i} for i in range(3)]
        return cls + [{"reference": "sin10deg", "open_loop": 0.15 + 0.01 * k, "limit": 0.127}]

    results = [
        {"store": f"gen{k}", "unit": "deg", "class_references": 3, "within_1_2": k, "rows": rows(k)} for k in range(7)
    ]
    fig = study.draw(results)
    ax = fig.axes[0]
    series = [c for c in ax.collections if not c.get_label().startswith("_")]
    assert [c.get_label() for c in series] == [f"gen{k}: {k} of 3 within 1.2x" for k in range(7)]
    assert [len(c.get_offsets()) for c in series] == [3] * 7  # the named reference drawn apart, in black
    assert [t.get_text() for t in ax.texts] == ["sin10deg"]  # labelled once, not once a generator


@pytest.mark.parametrize("plant", PLANTS)
def test_the_rig_time_figure_draws_the_median_and_spread_of_each_headline_case(plant):
    """rig_time.png: a HEADLINE kind is a point a budget at the median over seeds, its bar the min-max;
    every other row is a grey point, none left out."""
    study = _example("rig_time_study")
    refs = study.REFS[plant]

    def row(kind, budget, seed, err):
        r = {"kind": kind, "budget_s": budget, "seed": seed, "rig_seconds": 0.97 * budget, "unit": "u"}
        return r | {ref: {"max_abs_error": err * (1 + j)} for j, ref in enumerate(refs)}

    head = study.HEADLINE[plant][0]
    rows = [row(head, 900.0, s, e) for s, e in enumerate([0.4, 0.1, 0.2])] + [row(head, 3600.0, 0, 0.3)]
    rows += [row("a variant", 900.0, s, 0.5) for s in range(2)]
    hours, med, lo, hi, seeds = study.seed_spread(rows[:4], refs[0])
    assert hours == pytest.approx([0.97 * 900 / 3600, 0.97]) and seeds == "1/3"
    assert med == pytest.approx([0.2, 0.3]) and lo == pytest.approx([0.1, 0.0]) and hi == pytest.approx([0.2, 0.0])
    _, fig = study.draw(plant, rows)
    for ax, ref in zip(fig.axes[: len(refs)], refs, strict=True):
        grey = [ln for ln in ax.lines if ln.get_label().startswith("other variants")]
        assert len(grey) == 1 and len(grey[0].get_xdata()) == 2  # both variant rows
        bars = [c for c in ax.containers if c.get_label().startswith(head)]
        assert len(bars) == 1 and bars[0].get_label() == f"{head} (1/3 seeds)"
        scale = 1 + refs.index(ref)
        assert list(bars[0].lines[0].get_ydata()) == pytest.approx([0.2 * scale, 0.3 * scale])


@pytest.mark.parametrize(
    ("plant", "kind", "budget_s", "seed", "variant", "folder", "label"),
    [
        # the friction rig scale's surrogate of 4 names the row, not the store (the campaign does not depend on it)
        ("friction", "campaign", 3600.0, 0, {}, "campaign-3600s-seed0", "campaign, surrogate of 4"),
        ("friction", "campaign", 3600.0, 0, {"members": 1}, "campaign-3600s-seed0", "campaign"),
        ("friction", "campaign", 3600.0, 1, {"judge": "noisy", "members": 1}, "campaign-3600s-seed1-noisy-judge",
         "campaign, settling judged from the noisy output"),
        ("friction", "prior", 900.0, 2, {"members": 4, "calibrate": True}, "prior-900s-seed2-calibrated",
         "prior, surrogate of 4, calibrated prior"),
        ("friction", "one-shot", 3600.0, 0, {"members": 1}, "one-shot-3600s-seed0", "one-shot"),
        # the EHA's rig scale has a surrogate of 4 and its [campaign] table a start of 0.5: named as such
        ("eha", "campaign", 3600.0, 1, {"pool": 4}, "campaign-3600s-seed1-pool4-start0.5",
         "campaign, reference pool 4, start 0.5, surrogate of 4"),
        ("eha", "campaign", 3600.0, 1, {"start_fraction": 0.5, "members": 4}, "campaign-3600s-seed1-start0.5",
         "campaign, start 0.5, surrogate of 4"),
        ("eha", "prior", 900.0, 0, {"start_fraction": 0.5, "members": 8, "prior_members": 4},
         "prior-900s-seed0-start0.5-prior4", "prior, start 0.5, surrogate of 8, prior of 4"),
        ("eha", "prior", 900.0, 0, {"start_fraction": 0.5, "members": 4, "reference_density": "arcsine"},
         "prior-900s-seed0-start0.5-arcsine", "prior, start 0.5, surrogate of 4, arcsine references"),
        ("eha", "prior", 900.0, 2,
         {"start_fraction": 0.5, "members": 4, "calibrate": True, "fine_tune_epochs": 0, "prior_samples": 160000,
          "prior_epochs": 400},
         "prior-900s-seed2-start0.5-calibrated-prior160000x400",
         "prior, start 0.5, surrogate of 4, calibrated prior, prior of 160,000 signals x 400 epochs, the prior kept "
         "(no fine-tune)"),
        ("eha", "prior", 900.0, 0,
         {"start_fraction": 0.5, "members": 4, "calibrate": True, "fine_tune_epochs": 0, "prior_samples": 160000,
          "prior_epochs": 400, "rough_prior": (40000, 200)},
         "prior-900s-seed0-start0.5-calibrated-prior160000x400-rough40000x200",
         "prior, start 0.5, surrogate of 4, calibrated prior, prior of 160,000 signals x 400 epochs, rough prior of "
         "40,000 x 200, the prior kept (no fine-tune)"),
        # options of a prior case name nothing on a campaign without one; the rough prior nothing uncalibrated
        ("eha", "campaign", 900.0, 0, {"calibrate": True, "fine_tune_epochs": 0, "rough_prior": (5, 5)},
         "campaign-900s-seed0-start0.5", "campaign, start 0.5, surrogate of 4"),
        ("friction", "prior", 900.0, 0, {"rough_prior": (5, 5)}, "prior-900s-seed0", "prior, surrogate of 4"),
    ],
)  # fmt: skip
def test_the_rig_time_study_names_each_case_as_its_stores_and_rows_are_named(
    plant, kind, budget_s, seed, variant, folder, label
):
    """case_plan and case_names give the store folders and row labels the study's results and the README
    name (cached stores are found by them, rig_time.json's rows and the figure's headline by the label)."""
    from harmonicff.recipes import load_recipe

    study = _example("rig_time_study")
    v = study.Variant(**variant)
    rec, _ = load_recipe(plant, "rig", {} if v.members is None else {"surrogate": {"members": v.members}})
    plan = study.case_plan(plant, kind, budget_s, seed, rec, v)
    assert study.case_names(kind, budget_s, seed, rec.surrogate.members, plan, v) == (folder, label)
    assert (plan is None) == (kind == "one-shot")
    if plan is not None:
        assert (plan.budget_s, plan.seed, plan.reference_pool) == (budget_s, seed, v.pool)
        assert plan.prior_samples == (v.prior_samples or study.PRIOR_SAMPLES[plant] if kind == "prior" else 0)


@pytest.mark.parametrize("plant", PLANTS)
def test_the_refine_rig_study_refines_the_class_limit_studys_references_as_files(plant, tmp_path):
    """refine_rig_study --class N --only I: each file holds the class-limit study's reference I, read back
    on the grid to rounding; --limits gives a row its reference's limit from the result of its own
    generator only."""
    from harmonicff.recipes import load_recipe
    from harmonicff.references import reference_from_file

    study = _example("refine_rig_study")
    rec, _ = load_recipe(plant, "quick")
    feats = study.class_references(rec, 6)
    files = study.class_reference_files(rec, 6, [4, 1], tmp_path)
    assert list(files) == ["class 4", "class 1"]
    for name, path in files.items():
        ref = reference_from_file(path, rec.grid, "m" if plant == "eha" else "rad")
        i = int(name.split()[1])
        assert ref.name == name and np.max(np.abs(ref.features - feats[i])) < 1e-12 * np.max(np.abs(feats[i]))
    limits = [
        {"generator": "g1", "rows": [{"reference": "class 1", "limit": 0.5, "open_loop": 0.9}]},
        {"generator": "g2", "rows": [{"reference": "class 1", "limit": 0.25, "open_loop": 0.4}]},
    ]
    rows = [{"generator": g, "reference": r, "after_max_abs_error": 0.3} for g, r in [("g2", "class 1"), ("g2", "x")]]
    study.with_limits(rows, limits)
    assert rows[0]["limit"] == 0.25 and rows[0]["open_loop_study"] == 0.4 and rows[0]["after_ratio"] == 1.2
    assert "limit" not in rows[1]
    drawn = [dict(rows[0], before_max_abs_error=0.4, noise_rss=0.05, unit="mm", reference=f"class {i}") for i in (1, 2)]
    ax = study.draw(drawn).axes[0]
    points = {c.get_label(): c.get_offsets().data.tolist() for c in ax.collections}
    assert points["open loop (validate's input)"] == [[0.25, 0.4]] * 2
    assert points["refined on the rig, then played on the plant"] == [[0.25, 0.3]] * 2
    assert points["the rig's resolution (noise rss)"] == [[0.25, 0.05]] * 2
    assert [t.get_text() for t in ax.texts] == ["class 1", "class 2"]
    history = [{"noise_per_bin": [0.03, 0.04]}, {"noise_per_bin": [0.0, 0.0]}, {"noise_per_bin": [0.06, 0.08]}]
    assert study.noise_rss(history) == pytest.approx(0.05)  # the median trial's sqrt(0.03^2 + 0.04^2)


def test_the_refine_rig_studys_summary_counts_each_class_reference_once_at_its_best_or_open_loop():
    """refine_rig_study.class_summary: a reference refined twice counts once, at its better row; one not
    refined counts at the class-limit study's open loop; another generator's rows and named references are
    not counted."""
    study = _example("refine_rig_study")
    limits = [
        {"generator": "g", "store": "s", "rows": [
            {"reference": "class 0", "limit": 0.01, "open_loop": 0.15},
            {"reference": "class 1", "limit": 1.0, "open_loop": 1.10},
            {"reference": "class 2", "limit": 0.5, "open_loop": 0.70},
            {"reference": "twoharm", "limit": 1.35, "open_loop": 9.0},
        ]},
        {"generator": "other", "rows": [{"reference": "class 0", "limit": 1.0, "open_loop": 1.0}]},
    ]  # fmt: skip

    def row(ref, after, rig, gen="g"):
        return {"generator": gen, "reference": ref, "after_max_abs_error": after, "after_ratio": 0.0,
                "rig_seconds": rig}  # fmt: skip

    rows = [row("class 0", 0.0143, 109.0), row("class 0", 0.0106, 234.0), row("class 2", 0.80, 60.0),
            row("class 1", 0.5, 1.0, gen="h")]  # fmt: skip
    for r in rows:
        r["after_ratio"] = r["after_max_abs_error"] / {"class 0": 0.01, "class 1": 1.0, "class 2": 0.5}[r["reference"]]
    (line,) = study.class_summary(rows, limits)
    assert line["references"] == 3 and line["refined"] == 2 and line["misses"] == ["class 2"]
    assert line["within"] == 2  # class 0 at 1.06 (its better row), class 1 at its open loop 1.10
    assert line["ratio_max"] == pytest.approx(1.6) and line["ratio_median"] == pytest.approx(1.1)
    assert line["excess_max"] == pytest.approx(0.3) and line["excess_median"] == pytest.approx(0.1)
    assert line["rig_seconds"] == [60.0, 234.0]
    # what --summary --figure draws: the same best row of each reference, named with its levers, in class order
    rows[0] |= {"rig_periods": 16, "sets": 1}
    rows[1] |= {"rig_periods": 64, "sets": 3}
    rows[2] |= {"rig_periods": 16, "sets": 1}
    best = study.best_rows(rows, "g")
    assert [(r["reference"], r["rig_seconds"]) for r in best] == [
        ("class 0 (64 periods, 3 sets)", 234.0),
        ("class 2", 60.0),
    ]


@pytest.mark.parametrize("plant", PLANTS)
def test_the_class_limit_study_says_what_f_predicts_and_how_far_it_is_from_the_plant(plant):
    """class_limit_study.surrogate_account: an F whose output is the plant's spectrum plus a DC offset d
    predicts zero error where the reference is the plant's output, and is off the plant's by exactly |d|."""
    from harmonicff.recipes import load_recipe

    study = _example("class_limit_study")
    rec, _ = load_recipe(plant, "quick")
    rng = np.random.default_rng(3)
    fy = rng.normal(0.0, 0.01, (5, 2 * rec.grid.harmonics + 1))
    u = rng.normal(0.0, 1.0, fy.shape)
    for d in (0.0, 2.5e-3, -7e-3):

        def offset(x, d=d):
            return torch.as_tensor(fy + d * (np.arange(fy.shape[1]) == 0))

        predicted, miss = study.surrogate_account(offset, rec, fy, u, fy, 400)
        assert miss == pytest.approx(np.full(5, abs(d)), abs=1e-15)
        assert predicted == pytest.approx(np.full(5, abs(d)), abs=1e-15)  # the reference is fy itself


@pytest.mark.slow  # ~30 s: three rig processes and the plant at the limit's tolerance
def test_the_refine_rig_studys_rejudge_reads_refines_own_judgement_back_from_the_recorded_trials(quick_runs, tmp_path):
    """refine_rig_study.rejudge on a class refine through the virtual rig: nothing is played again, its
    tracking per trial is the one refine recorded (so it returns refine's own result trial), and each
    trial's input on the plant at the limit's tolerance is what validate measures of the returned one,
    within validate's 5 %."""
    from harmonicff.adapters import virtual_adapter
    from harmonicff.pipeline.refine import run_refine
    from harmonicff.pipeline.validate import run_validate

    study = _example("refine_rig_study")
    st, rec, _ = quick_runs["friction"]
    ((name, path),) = study.class_reference_files(rec, 3, [2], tmp_path).items()
    r = run_refine(st, ref_file=path, trials=2, rig=virtual_adapter(snr_db=30.0, seed=5), rig_periods=4)
    history = json.loads(r.artifact.file("report.json").read_text())["history"]
    row = {"reference": name, "unit": "deg", "store": st.root.name, "rig_periods": 4, "limit": 0.1, "seed": 5,
           "noise_rss": study.noise_rss(history), "refine": r.artifact.key}  # fmt: skip
    judged = study.rejudge(row, st.root.parent, 3)
    np.testing.assert_allclose(judged["tracking"], [h["max_abs_error_resolved"] for h in history], rtol=1e-12)
    assert judged["returned_now"] == r.metrics.result_trial
    after = run_validate(st, ref_file=path, from_key=r.artifact.key).metrics.max_abs_error
    assert judged["now"] == pytest.approx(after, rel=0.05)
    assert judged["best"] == min(judged["on_plant"]) and judged["on_plant"][judged["returned_now"]] == judged["now"]
