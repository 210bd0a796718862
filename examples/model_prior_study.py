"""What a prior on the rig's own model buys: the upper bound of a perfect calibration.

A calibrated prior (`acquire --calibrate-prior`) is the recipe's plant with its rough parameters fitted
to the rig; at the noise floor that is the rig's model itself. This script trains the prior on the
recipe's own plant, as such a calibration would leave it, and measures the generator trained through it
(the final surrogate kept as it is, `--fine-tune-epochs 0`), so what its size and training buy is seen
apart from the rig:

    python examples/model_prior_study.py --plant eha --samples 160000 --epochs 400 --work W
    python examples/model_prior_study.py --plant eha --samples 40000 --epochs 200 --targeted 1h --work W

`--targeted BUDGET` instead runs a campaign of that many simulated seconds on a noise-free virtual rig of
the same plant, fine-tuned from the prior at the recipe's rate: data placed at G's inputs of the rig's
own model, without noise. Each case prints a JSON line (named references, class MSE, the surrogate's test
MSE, seconds per stage); `examples/class_limit_study.py --store W/<case>` then measures the class.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from rig_time_study import PRIOR, REFS, tracking  # this folder's: the rig-time study's references and rough names

from harmonicff.adapters import virtual_adapter
from harmonicff.cli_options import duration_s
from harmonicff.pipeline.campaign import campaign_plan, run_campaign
from harmonicff.pipeline.generator import run_fit_generator
from harmonicff.pipeline.simulate import run_simulate
from harmonicff.pipeline.spectra import run_spectra
from harmonicff.pipeline.surrogate import run_fit_surrogate
from harmonicff.recipes import load_recipe
from harmonicff.store import Store


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--plant", default="eha", choices=sorted(REFS))
    ap.add_argument("--samples", type=int, default=40000, help="signals simulated on the plant for the prior")
    ap.add_argument("--epochs", type=int, default=200, help="epochs of the prior's training")
    ap.add_argument("--batch-size", type=int, default=512, help="minibatch of the prior's training")
    ap.add_argument("--targeted", default=None, help="a campaign of this many simulated seconds, e.g. 1h")
    ap.add_argument("--work", type=Path, default=Path(".harmonicff-study"))
    a = ap.parse_args()
    name = f"{a.plant}-prior{a.samples}x{a.epochs}" + (f"-targeted{a.targeted}" if a.targeted else "")
    store = Store(a.work / name)
    t0 = time.perf_counter()
    if a.targeted:  # the campaign's own prior chain: the plant's own parameters named as the rough ones
        rec, scale = load_recipe(a.plant, "rig")
        own = {n: float(getattr(rec.plant, n)) for n in PRIOR[a.plant](rec.plant)}
        plan = campaign_plan(
            duration_s(a.targeted), prior_params=own, prior_samples=a.samples, prior_epochs=a.epochs,
            prior_batch_size=a.batch_size, recipe=rec,
        )  # fmt: skip
        res = run_campaign(rec, store, virtual_adapter(snr_db=None, chains="auto"), plan, scale=scale)
        sur, signals = res.surrogate, res.campaign.metrics.signals
    else:  # the prior alone, trained as a campaign trains it (one network), kept as the final surrogate
        pre = {"epochs": a.epochs, "patience": a.epochs, "batch_size": a.batch_size, "members": 1}
        rec, scale = load_recipe(a.plant, "rig", {"surrogate": pre})
        rec = rec.model_copy(update={"excitation": rec.excitation.model_copy(update={"samples": a.samples})})
        sim = run_simulate(rec, store, scale=scale)
        sur = run_fit_surrogate(store, from_key=run_spectra(store, from_key=sim.artifact.key).artifact.key, recipe=rec)
        signals = 0
    t1 = time.perf_counter()
    gen = run_fit_generator(store, from_key=sur.artifact.key)
    t2 = time.perf_counter()
    row = {"case": name, "rig_signals": signals, "surrogate_test_mse": sur.metrics.test_mse}
    row["best_epoch"], row["epochs_run"] = sur.metrics.best_epoch, sur.metrics.epochs_run
    row |= tracking(store, rec, gen.artifact.key, a.plant)
    row["compute_s"] = {"surrogate": t1 - t0, "generator": t2 - t1, "validate": time.perf_counter() - t2}
    print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
