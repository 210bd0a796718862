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
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from harmonicff.adapters import virtual_adapter
from harmonicff.pipeline.refine import run_refine
from harmonicff.pipeline.validate import run_validate
from harmonicff.store import Store


def refine_row(
    store: Store,
    gen_key: str,
    ref: str,
    trials: int,
    seed: int,
    sets: int = 1,
    match: str = "grid",
    rig_periods: int = 4,
) -> dict:
    t0 = time.perf_counter()
    before = run_validate(store, ref_name=ref, from_key=gen_key).metrics
    rig = virtual_adapter(snr_db=30.0, seed=seed)
    how = {"trials": trials, "sets": sets, "match": match, "rig_periods": rig_periods}
    refined = run_refine(store, ref_name=ref, from_key=gen_key, rig=rig, **how)
    after = run_validate(store, ref_name=ref, from_key=refined.artifact.key).metrics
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
        "set_results": [r.model_dump() for r in refined.metrics.sets or []],
        "rig_seconds": refined.metrics.rig_seconds,
        "before_max_abs_error": before.max_abs_error,
        "before_max_error_at_input_bins": before.max_error_at_input_bins,
        "after_max_abs_error": after.max_abs_error,
        "after_max_error_at_input_bins": after.max_error_at_input_bins,
        "compute_s": time.perf_counter() - t0,
    }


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
    ap.add_argument("--store", type=Path, required=True)
    ap.add_argument("--refs", nargs="+", required=True)
    ap.add_argument("--trials", type=int, default=12, help="trials after the first")
    ap.add_argument("--seed", type=int, default=0, help="the virtual rig's noise seed")
    ap.add_argument("--sets", type=int, default=1, help="component sets refined (F's lowest J_FF first)")
    ap.add_argument("--match", default="grid", help="grid or input-bins (refine --match)")
    ap.add_argument("--rig-periods", type=int, default=4, help="periods the rig logs per trial (refine --rig-periods)")
    ap.add_argument("--out", type=Path, default=None, help="a JSON list of rows to add to")
    a = ap.parse_args()
    store = Store(a.store)
    gen = store.latest("generator")
    rows = json.loads(a.out.read_text()) if a.out and a.out.exists() else []
    for ref in a.refs:
        row = refine_row(store, gen.key, ref, a.trials, a.seed, a.sets, a.match, a.rig_periods)
        print(json.dumps(row), flush=True)
        rows = [r for r in rows if case(r) != case(row)] + [row]
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
