"""validate: play G's input on the physics plant from rest, measure tracking after steady state.

Reports max |e| and RMS e in display units against the reference's grid part (and the full reference
beside it), |E_k| per grid bin, the surrogate's prediction beside the plant, the time-domain MSE over
validation references of the training class, and, for the friction plant and a pure sine, the same
numbers for the analytic regulator-equation input c(v) truncated to the grid.
"""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import zarr

from ..errors import UserError
from ..modelio import load_generator, load_surrogate
from ..objective import feature_weights
from ..plants import build_plant, require_simulator
from ..playback import Played, play
from ..polish import polish
from ..references import Reference, reference_class_features, task_reference
from ..schemas import Recipe
from ..spectral import analyse, bin_amplitudes, synthesis_matrix
from ..store import STAGE_FORMATS, Artifact, Store, artifact_key, file_digest
from .common import (
    NullProgress,
    Progress,
    StageResult,
    check_lineage,
    data_lineage,
    data_units,
    holds_store,
    parent_artifact,
    recipe_of,
)

STAGE = "validate"
FORMAT = STAGE_FORMATS[STAGE]


def tracking_metrics(recipe: Recipe, ref: Reference, played: Played, row: int, spp: int, scale: float) -> dict:
    v = recipe.validation
    m = v.measure_periods * spp
    t = played.t[-m:]
    y = played.y[row, -m:]
    yr_grid = ref.on_grid(recipe.grid, t)
    yr_full = ref.waveform(t)
    e = y - yr_grid
    h = recipe.grid.harmonics
    fy = analyse(y[None, :], h, v.measure_periods)[0]
    e_bins = bin_amplitudes(fy - ref.features)
    return {
        "max_abs_error": float(np.max(np.abs(e)) * scale),
        "rms_error": float(np.sqrt(np.mean(e**2)) * scale),
        "max_abs_error_full_reference": float(np.max(np.abs(y - yr_full)) * scale),
        "error_per_bin": [float(x * scale) for x in e_bins],
        "y_features": fy.tolist(),
        "input_components": int(np.sum(bin_amplitudes(played.u_features[row]) > 1e-12)),
        "input_amplitude_per_bin": bin_amplitudes(played.u_features[row]).tolist(),
        "peak_input": float(np.max(np.abs(played.u[row]))),
        "faults": {k: int(c[row]) for k, c in played.faults.items()},
    }


def analytic_truncated(recipe: Recipe, ref: Reference) -> np.ndarray | None:
    """Grid features of c(v) for a pure sine reference on the friction plant (None otherwise)."""
    if recipe.plant.kind != "friction":
        return None
    amps = bin_amplitudes(ref.features)
    k = int(np.argmax(amps))
    if k == 0 or np.sum(amps > 1e-9 * amps.max()) != 1:
        return None
    a = float(amps[k])
    phase = math.atan2(ref.features[2 * k - 1], -ref.features[2 * k])
    plant = build_plant(recipe.plant)
    n = 8192
    t = np.arange(n) / (n * recipe.grid.f0_hz)
    c = plant.analytic_feedforward(t, a, 2 * math.pi * k * recipe.grid.f0_hz, phase)
    return analyse(c[None, :], recipe.grid.harmonics, 1)[0]


def envelope_check(recipe: Recipe, ref: Reference) -> list[str]:
    """Warnings where the reference lies outside the generator's training class."""
    rc = recipe.generator.references
    amps = bin_amplitudes(ref.features)
    warn = []
    a1 = amps[rc.fundamental]
    lo, hi = rc.amplitude
    if not lo <= a1 <= hi:
        warn.append(f"fundamental amplitude {a1:.4g} is outside the trained range [{lo:.4g}, {hi:.4g}] (SI)")
    allowed = {0 if rc.dc_amplitude != (0.0, 0.0) else -1, rc.fundamental, *rc.extra_harmonics}
    others = [k for k in range(len(amps)) if amps[k] > 1e-9 * amps.max() and k not in allowed]
    if others:
        warn.append(f"reference has content at harmonic(s) {others}, which the training class never had")
    extra = [k for k in range(len(amps)) if amps[k] > 1e-9 * amps.max() and k != rc.fundamental]
    if len(extra) > rc.max_extra:
        warn.append(f"reference has {len(extra)} extra harmonics; the class has at most {rc.max_extra}")
    for k in extra:
        bound = rc.extra_decay * a1 * rc.fundamental / k if k > 0 else None
        if bound is not None and amps[k] > bound * 1.01:  # a square wave sits on the 1/n bound itself
            warn.append(f"harmonic {k} amplitude {amps[k]:.5g} exceeds the class bound {bound:.5g} (SI)")
    n_ref = int(np.sum(amps > 1e-9 * amps.max()))
    if n_ref > recipe.generator.max_components:
        warn.append(
            f"reference has {n_ref} components but generator.max_components = "
            f"{recipe.generator.max_components}: all {n_ref} of the reference's are kept, no extra ones"
        )
    return warn


@holds_store
def run_validate(
    store: Store,
    *,
    recipe: Recipe | None = None,
    ref_name: str | None = None,
    ref_file: Path | None = None,
    from_key: str | None = None,
    plant: str | None = None,
    progress: Progress | None = None,
    figures: bool = True,
) -> StageResult:
    progress = progress or NullProgress()
    t0 = time.perf_counter()
    if (ref_name is None) == (ref_file is None):
        raise UserError("give exactly one of --ref NAME or --ref-file FILE")
    refined, from_key = split_refine(store, from_key, plant)
    parent = parent_artifact(store, "generator", from_key, plant)
    recipe = recipe_of(parent, recipe)
    root = check_lineage(store, parent, recipe)
    require_simulator(recipe.plant, "validate")
    ref = task_reference(recipe.plant.kind, recipe.grid, data_units(root)[1], ref_name, ref_file)
    sur_art = store.resolve(parent.manifest["parents"]["surrogate"], "surrogate")
    store.require_intact(sur_art)
    config = {
        "reference": ref.name,
        "reference_features": [round(x, 15) for x in ref.features.tolist()],
        "validation": recipe.validation.model_dump(mode="json"),
    }
    if ref_file is not None:
        config["reference_file_sha256"] = file_digest(Path(ref_file))
    parents = {"generator": parent.key}
    if refined is not None:
        check_reference(refined, ref)
        parents["refine"] = refined.key
    key = artifact_key(STAGE, FORMAT, config, parents)
    with store.lock(STAGE, key):
        hit = store.get(STAGE, key)
        if hit is not None:
            return StageResult(hit, True, time.perf_counter() - t0, hit.manifest.get("metrics", {}))
        warnings = envelope_check(recipe, ref)
        for w in warnings:
            progress.log(f"[yellow]warning:[/] reference {ref.name}: {w}")
        gen, gp = load_generator(parent.file("model.pt"))
        sur, sp = load_surrogate(sur_art.file("model.pt"))
        scale = float(sp["display_scale"])
        unit = sp["display_unit"]
        v = recipe.validation
        spp = recipe.solver.record_samples_per_period
        periods = v.settle_periods + v.measure_periods
        weights = feature_weights(recipe.grid.harmonics, recipe.generator.bin_weights)
        with torch.no_grad():
            u_dd = gen(torch.as_tensor(ref.features[None, :])).numpy()[0]
        rows = {"data_driven": u_dd}
        polish_info = {}
        if v.polish:
            up, jp, sp_ = polish(sur, gen, ref.features[None, :], weights, scale, v.polish_iterations)
            rows["data_driven_polished"] = up[0]
            polish_info = {"bins": list(sp_[0]), f"jff_{unit}2": float(jp[0])}
        if refined is not None:
            rows["refined"] = np.asarray(json.loads(refined.file("report.json").read_text())["u_features"])
        u_an = analytic_truncated(recipe, ref)
        if u_an is not None:
            rows["analytic_truncated"] = u_an
        names = list(rows)
        played = play(recipe, np.stack([rows[n] for n in names]), periods, spp)
        results = {}
        for i, n in enumerate(names):
            r = tracking_metrics(recipe, ref, played, i, spp, scale)
            with torch.no_grad():
                r["surrogate_y_features"] = sur(torch.as_tensor(rows[n][None, :])).numpy()[0].tolist()
            results[n] = r
        # validation references of the training class, played on the plant
        class_mse = None
        if v.validation_references:
            vr = reference_class_features(
                recipe.grid,
                recipe.generator.references,
                v.validation_references,
                seed=recipe.generator.references.seed + 2000,
            )
            with torch.no_grad():
                uv = gen(torch.as_tensor(vr)).numpy()
            if v.polish:
                uv = polish(sur, gen, vr, weights, scale, v.polish_iterations)[0]
            pv = play(recipe, uv, periods, spp)
            m = v.measure_periods * spp
            th = 2 * np.pi * recipe.grid.f0_hz * pv.t[-m:]
            yr = vr @ synthesis_matrix(recipe.grid.harmonics, th).T
            ev = (pv.y[:, -m:] - yr) * scale
            fe = (analyse(pv.y[:, -m:], recipe.grid.harmonics, v.measure_periods) - vr) * scale
            class_mse = {
                f"time_mse_{unit}2": float(np.mean(ev**2)),
                f"freq_mse_{unit}2": float(np.mean(fe**2)),
                "references": int(len(vr)),
            }
        primary = "refined" if refined is not None else ("data_driven_polished" if v.polish else "data_driven")
        dd = results[primary]
        metrics = {
            "reference": ref.name,
            "input": primary,
            "network_max_abs_error": results["data_driven"]["max_abs_error"],
            "network_max_error_at_input_bins": _max_at_input_bins(results["data_driven"]),
            "polish": polish_info,
            "unit": unit,
            "max_abs_error": dd["max_abs_error"],
            "rms_error": dd["rms_error"],
            "max_abs_error_full_reference": dd["max_abs_error_full_reference"],
            "max_error_at_input_bins": _max_at_input_bins(dd),
            "input_components": dd["input_components"],
            "warnings": warnings,
            "outside_training_class": bool(warnings),
        }
        if "analytic_truncated" in results:
            metrics["analytic_max_abs_error"] = results["analytic_truncated"]["max_abs_error"]
            metrics["analytic_rms_error"] = results["analytic_truncated"]["rms_error"]
        if class_mse:
            metrics["validation_references"] = class_mse
        metrics["data"] = data_lineage(root)
        tmp = store.temp_folder(STAGE, key)
        store.discard(tmp)
        with store.guard_disk(tmp, keep=False):
            (tmp / "figures").mkdir(parents=True)
            report = {
                "reference": {"name": ref.name, "description": ref.description, "features": ref.features.tolist()},
                "unit": unit,
                "grid": recipe.grid.model_dump(mode="json"),
                "results": results,
                "metrics": metrics,
                "generator": parent.key,
                "surrogate": sur_art.key,
            }
            (tmp / "report.json").write_text(json.dumps(report, indent=2))
            _write_signals(tmp, recipe, played, names, ref, names.index(primary))
            if figures:
                from ..report import write_figures, write_markdown

                write_figures(tmp / "figures", recipe, ref, played, names, rows, results, sur, scale, unit, v, spp)
                write_markdown(tmp / "report.md", report)
            manifest = {
                "plant": parent.plant,
                "scale": parent.manifest.get("scale", ""),
                "config": config,
                "parents": parents,
                "recipe": recipe.model_dump(mode="json"),
                "metrics": metrics,
            }
            art = store.commit(STAGE, key, tmp, manifest)
    return StageResult(art, False, time.perf_counter() - t0, metrics)


def split_refine(store: Store, from_key: str | None, plant: str | None) -> tuple[Artifact | None, str | None]:
    """(the refine artifact, its generator's key) when --from names a refine artifact, else (None, from_key)."""
    if not from_key or store.resolve(from_key).stage != "refine":
        return None, from_key
    refined = parent_artifact(store, "refine", from_key, plant)
    return refined, refined.manifest["parents"]["generator"]


def check_reference(art: Artifact, ref: Reference) -> None:
    """Refuse a reference other than the one a validate or refine artifact was made for."""
    if art.manifest["config"].get("reference_features") != [round(x, 15) for x in ref.features.tolist()]:
        raise UserError(
            f"{art.stage} artifact {art.short} was made for reference {art.manifest['config'].get('reference')!r}, "
            f"not {ref.name!r}: give that reference, or --from a generator to design an input for {ref.name!r}"
        )


def _max_at_input_bins(r: dict) -> float:
    return max(e for e, a in zip(r["error_per_bin"], r["input_amplitude_per_bin"], strict=True) if a > 1e-12)


def _write_signals(tmp: Path, recipe: Recipe, played: Played, names: list[str], ref: Reference, row: int) -> None:
    """u.csv: one period of the headline input (the one the metrics describe); signals.zarr: every input played."""
    spp = recipe.solver.record_samples_per_period
    t1 = played.t[:spp]
    with open(tmp / "u.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "u"])
        for t, u in zip(t1, played.u[row, :spp], strict=True):
            w.writerow([f"{t:.9g}", f"{u:.12g}"])
    g = zarr.open_group(str(tmp / "signals.zarr"), mode="w")
    g.create_array("t_s", data=played.t, dimension_names=("time",))
    g.create_array("u", data=played.u, dimension_names=("input", "time"))
    g.create_array("y", data=played.y, dimension_names=("input", "time"))
    g.create_array("y_ref", data=ref.on_grid(recipe.grid, played.t), dimension_names=("time",))
    g.create_array("u_features", data=played.u_features, dimension_names=("input", "feature"))
    g.attrs.update(
        headline=names[row],
        inputs=names,
        units={"t_s": "s", "u": played.input_unit, "y": played.output_unit},
    )
