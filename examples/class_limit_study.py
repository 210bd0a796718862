"""Open loop against the grid's limit on references of the class that no stage trained on.

The accuracy goal of issue #16 is 1.2x the grid's limit on every reference of the class, open loop;
../shared/limits.md gives the limit for the named references only. For N references drawn from the
recipe's reference class with validate's own seed (its validation references: G and the campaign were
trained on another draw), this plays validate's input (G's answer polished through F, the component set
F ranks best) on the plant, and beside it the best input the plant itself allows on the grid:
Levenberg-Marquardt on the plant's steady-state spectrum (J_FF, finite differences, batched over the
references and their coefficients) from F's polished input, on each of the K component sets F ranks
best; the lowest max |e| any of them reaches is the reference's limit. The same LM on the named
references (`--named`) is checked against limits.md.

    python examples/class_limit_study.py --store W/eha/campaign-3600s-seed1-start0.5 --refs 20 \
        --named twoharm threeharm --out docs/results/eha/class_limit.json

`--store` is a store with a generator (its newest is taken); nothing is written to it.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import numpy as np
import torch

from harmonicff.modelio import load_generator, load_surrogate
from harmonicff.objective import feature_weights
from harmonicff.pipeline.rig_trial import trial_recipe
from harmonicff.pipeline.task import resolve_task
from harmonicff.polish import polish
from harmonicff.references import reference_class_features
from harmonicff.spectral import analyse, synthesise
from harmonicff.store import Store
from harmonicff.virtual_rig import steady_state


def steady_spectra(recipe, u: np.ndarray, x0=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inputs (B, F) run to steady state on the physics model (the virtual rig's pool, from rest or from the
    states x0): output features (B, F), one period of samples (B, M) and the final states [SI]."""
    st = steady_state(recipe, u, recipe.solver.record_samples_per_period, None if x0 is None else torch.as_tensor(x0))
    if not st.converged.all():
        raise RuntimeError(f"{int((~st.converged).sum())} inputs did not settle: the limit would be of a transient")
    return analyse(st.y_period, recipe.grid.harmonics, 1), st.y_period, st.final_state


def max_errors(recipe, refs: np.ndarray, y: np.ndarray) -> np.ndarray:
    """max |e| of each steady period (B, M) against its reference's part on the grid [SI]."""
    return np.max(np.abs(y - synthesise(refs, recipe.grid.harmonics, y.shape[1])), axis=1)


def plant_lm(recipe, refs, u0, masks, weights, iterations: int, step: float) -> tuple[np.ndarray, np.ndarray]:
    """The lowest max |e| [SI] Levenberg-Marquardt on the plant reaches from each u0 (R, F), moving only
    the features in masks (R, F): residuals sqrt(w) (Y(u) - ref) over the grid, forward differences, each
    probe started from its base's steady state. Also the last J_FF-weighted cost of each [SI^2]."""
    sw = np.sqrt(weights)
    cols = [np.flatnonzero(m) for m in masks]
    n = max(len(c) for c in cols)
    u = u0.copy()
    fy, y, x = steady_spectra(recipe, u)
    best = max_errors(recipe, refs, y)
    cost = np.sum((sw * (fy - refs)) ** 2, axis=1)
    lam = np.full(len(u), 1e-2)
    for _ in range(iterations):
        probes = np.repeat(u[:, None, :], n, axis=1)  # (R, n, F): one coefficient moved each
        for r, c in enumerate(cols):
            probes[r, np.arange(len(c)), c] += step
        fp, _, _ = steady_spectra(recipe, probes.reshape(-1, u.shape[1]), np.repeat(x, n, axis=0))
        fp = fp.reshape(len(u), n, -1)
        cand = u.copy()
        for r, c in enumerate(cols):
            J = (sw * (fp[r, : len(c)] - fy[r])).T / step  # (F, n_r)
            res = sw * (refs[r] - fy[r])
            JtJ = J.T @ J
            cand[r, c] += np.linalg.solve(JtJ + lam[r] * np.diag(np.diag(JtJ)) + 1e-18 * np.eye(len(c)), J.T @ res)
        fc, yc, xc = steady_spectra(recipe, cand, x)
        cc = np.sum((sw * (fc - refs)) ** 2, axis=1)
        ok = cc < cost
        u[ok], fy[ok], x[ok], cost[ok] = cand[ok], fc[ok], xc[ok], cc[ok]
        lam = np.where(ok, lam / 3, lam * 4)
        best = np.minimum(best, np.where(ok, max_errors(recipe, refs, yc), np.inf))
    return best, cost


def surrogate_account(sur, recipe, refs, u, fy, samples: int) -> tuple[np.ndarray, np.ndarray]:
    """What F says of the inputs u (R, F) whose plant output spectra are fy (R, F): the max |e| it predicts
    against refs (what polish minimised) and the max over the period of its output minus the plant's, both
    on the grid [SI]. An excess over the limit that the second explains is F's error; the plant's content
    off the grid is in the open loop's max |e| and in neither of these."""
    h = recipe.grid.harmonics
    with torch.no_grad():
        y_f = synthesise(sur(torch.as_tensor(u, dtype=torch.float64)).numpy(), h, samples)
    return max_errors(recipe, refs, y_f), np.max(np.abs(y_f - synthesise(fy, h, samples)), axis=1)


def class_references(recipe, n: int) -> np.ndarray:
    """The study's n references of the recipe's class, (n, 2H+1) SI features: drawn with validate's seed,
    so no stage trained on them."""
    rc = recipe.generator.references
    return reference_class_features(recipe.grid, rc, n, seed=rc.seed + 2000)


def study(store: Store, n_refs: int, named: list[str], sets: int, iterations: int) -> dict:
    gen_art = store.latest("generator")
    tasks = [resolve_task(store, {"ref_name": r, "from_key": gen_art.key}, stage="validate") for r in named]
    task, recipe = tasks[0], tasks[0].recipe
    gen, _ = load_generator(task.generator.file("model.pt"))
    sur, sp = load_surrogate(task.surrogate.file("model.pt"))
    scale, unit = float(sp["display_scale"]), sp["display_unit"]
    h = recipe.grid.harmonics
    weights = feature_weights(h, recipe.generator.bin_weights)
    class_refs = class_references(recipe, n_refs)
    refs = np.concatenate([class_refs, np.stack([t.reference.features for t in tasks])])
    names = [f"class {i}" for i in range(n_refs)] + named
    cand = polish(sur, gen, refs, weights, scale, recipe.validation.polish_iterations)
    u_open, _, set_open = cand.best()
    plant = trial_recipe(recipe)  # the tolerance refine's rig trials settle to: 1/100 of the recipe's
    t0 = time.perf_counter()
    fy_open, y_open, _ = steady_spectra(plant, u_open)
    open_loop = max_errors(recipe, refs, y_open)
    predicted, miss = surrogate_account(sur, recipe, refs, u_open, fy_open, y_open.shape[1])
    # the K sets F ranks best for each reference, all in one LM: (reference, set) pairs are its rows
    pairs = [(i, c) for i in range(len(refs)) for c in cand.ranked(i)[:sets]]
    u0 = np.stack([cand.u[c] for _, c in pairs])
    step = 1e-3 * float(np.max(np.abs(u0)))
    got, _ = plant_lm(plant, refs[[i for i, _ in pairs]], u0, np.abs(u0) > 0, weights.numpy(), iterations, step)
    limit = np.full(len(refs), np.inf)
    limit_set = [()] * len(refs)
    for (i, c), e in zip(pairs, got, strict=True):
        if e < limit[i]:
            limit[i], limit_set[i] = e, cand.sets[c]
    rows = [
        {
            "reference": name,
            "open_loop": float(open_loop[i] * scale),
            "limit": float(limit[i] * scale),
            "ratio": float(open_loop[i] / limit[i]),
            "surrogate_predicted": float(predicted[i] * scale),
            "surrogate_miss": float(miss[i] * scale),
            "open_loop_set": list(set_open[i]),
            "limit_set": list(limit_set[i]),
        }
        for i, name in enumerate(names)
    ]
    ratios = np.array([r["ratio"] for r in rows[:n_refs]])
    return {
        "store": store.root.name,
        "generator": gen_art.key,
        "unit": unit,
        "sets": sets,
        "iterations": iterations,
        "class_references": n_refs,
        "ratio_median": float(np.median(ratios)),
        "ratio_max": float(np.max(ratios)),
        "within_1_2": int(np.sum(ratios <= 1.2)),
        "compute_s": time.perf_counter() - t0,
        "rows": rows,
    }


def figure(results: list[dict], path: Path) -> None:
    """`draw(results)` saved as a PNG at `path`."""
    import matplotlib.pyplot as plt

    fig = draw(results)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def draw(results: list[dict]):
    """Open loop against the limit, one point a reference, a marker series a generator (every one of
    `results`); the named references labelled; the limit itself and 1.2x it as lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10.5, 5))  # the legend beside the axes: it names every result
    lo, hi = np.inf, 0.0
    for res, marker in zip(results, itertools.cycle("os^vDP<>*Xhp8"), strict=False):  # every result drawn
        lim = np.array([r["limit"] for r in res["rows"]])
        ol = np.array([r["open_loop"] for r in res["rows"]])
        lo, hi = min(lo, lim.min(), ol.min()), max(hi, lim.max(), ol.max())
        n = res["class_references"]
        label = f"{res.get('label') or Path(res['store']).name}: {res['within_1_2']} of {n} within 1.2x"
        ax.scatter(lim[:n], ol[:n], marker=marker, label=label, alpha=0.7)
        ax.scatter(lim[n:], ol[n:], marker=marker, color="k")
        for r in res["rows"][n:] if res is results[-1] else []:  # named once: every generator's sit together
            ax.annotate(
                r["reference"], (r["limit"], r["open_loop"]), fontsize=7, xytext=(3, 3), textcoords="offset points"
            )
    x = np.array([lo / 1.5, hi * 1.5])
    ax.plot(x, x, "k-", lw=0.8, label="the grid's limit")
    ax.plot(x, 1.2 * x, "k--", lw=0.8, label="1.2x the limit")
    ax.set(xscale="log", yscale="log", xlabel=f"limit: best input on the grid [{results[0]['unit']}]")
    ax.set(ylabel=f"open loop: validate's input [{results[0]['unit']}]", title="max |e| on references of the class")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0)
    fig.tight_layout()
    return fig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--store", type=Path, required=True)
    ap.add_argument("--refs", type=int, default=20, help="class references drawn with validate's seed")
    ap.add_argument("--named", nargs="+", required=True, help="named references, to check the LM against limits.md")
    ap.add_argument("--sets", type=int, default=3, help="component sets per reference (F's lowest J_FF first)")
    ap.add_argument("--iterations", type=int, default=12, help="Levenberg-Marquardt iterations on the plant")
    ap.add_argument("--out", type=Path, default=None, help="a JSON list of results to add to")
    ap.add_argument("--figure", type=Path, default=None, help="with --out: plot every result in it (PNG)")
    ap.add_argument("--label", default=None, help="the result's name in the figure (default: the store's)")
    a = ap.parse_args()
    if a.refs < 1:  # reference_class_features reads 0 as "the recipe's whole draw"
        ap.error("--refs must be at least 1")
    res = study(Store(a.store), a.refs, a.named, a.sets, a.iterations)
    if a.label:
        res["label"] = a.label
    for r in res["rows"]:
        what = f"open loop {r['open_loop']:.4g}, limit {r['limit']:.4g} {res['unit']}"
        what += f", F predicts {r['surrogate_predicted']:.3g}, off the plant's by {r['surrogate_miss']:.3g} on the grid"
        print(f"{r['reference']:>10}: {what} ({r['ratio']:.2f}x), sets {r['open_loop_set']} / {r['limit_set']}")
    print(
        f"class: {res['within_1_2']} of {res['class_references']} within 1.2x; ratio median {res['ratio_median']:.2f}, "
        f"max {res['ratio_max']:.2f} ({res['compute_s']:.0f} s)"
    )
    if a.out:
        rows = json.loads(a.out.read_text()) if a.out.exists() else []
        rows = [r for r in rows if r["generator"] != res["generator"]] + [res]
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(rows, indent=2))
        if a.figure:
            figure(rows, a.figure)


if __name__ == "__main__":
    main()
