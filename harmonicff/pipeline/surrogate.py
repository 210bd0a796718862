"""fit-surrogate: an MLP F: U_hat -> Y_hat trained on the usable samples of a spectra artifact.

Held-out validation and test splits; MSE reported in the plant's report units squared (deg^2, mm^2)
averaged over the packed features, as the paper quotes it. The artifact also holds the training
envelope: per-bin amplitude maxima and the DC range of the training inputs.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from ..devices import require_device
from ..modelio import save_model
from ..nets import Surrogate, rotate
from ..spectral import bin_amplitudes
from ..store import STAGE_FORMATS, Store, artifact_key
from ..training import train
from .common import (
    NullProgress,
    Progress,
    StageResult,
    check_lineage,
    holds_store,
    learning_recipe,
    open_zarr,
    parent_artifact,
)

STAGE = "surrogate"
FORMAT = STAGE_FORMATS[STAGE]


def split_indices(n: int, val_fraction: float, test_fraction: float, seed: int):
    perm = np.random.default_rng(seed).permutation(n)
    n_val = max(1, int(round(n * val_fraction)))
    n_test = int(round(n * test_fraction))
    return perm[n_val + n_test :], perm[:n_val], perm[n_val : n_val + n_test]


@holds_store
def run_fit_surrogate(
    store: Store,
    *,
    from_key: str | None = None,
    plant: str | None = None,
    recipe=None,
    progress: Progress | None = None,
    device: str = "cpu",
) -> StageResult:
    require_device(device)
    progress = progress or NullProgress()
    t0 = time.perf_counter()
    parent = parent_artifact(store, "spectra", from_key, plant)
    recipe = learning_recipe(STAGE, parent, recipe, progress.log)
    check_lineage(store, parent, recipe)
    cfg = recipe.surrogate
    config = {"network": cfg.model_dump(mode="json")}
    key = artifact_key(STAGE, FORMAT, config, {"spectra": parent.key})
    with store.lock(STAGE, key):
        hit = store.get(STAGE, key)
        if hit is not None:
            return StageResult(hit, True, time.perf_counter() - t0, hit.manifest.get("metrics", {}))
        g = open_zarr(parent)
        ok = g["usable"][:]
        U = g["U"][:][ok]
        Y = g["Y"][:][ok]
        excluded = int((~ok).sum())
        if excluded:
            progress.log(f"fit-surrogate: {excluded} flagged sample(s) (not converged or diverged) excluded")
        if U.shape[0] < 10:
            from ..errors import UserError

            raise UserError(f"only {U.shape[0]} usable samples in spectra {parent.short}: simulate more signals")
        scale = float(g.attrs["display_scale"])
        tr, va, te = split_indices(U.shape[0], cfg.val_fraction, cfg.test_fraction, cfg.seed)
        nf = U.shape[1]
        torch.manual_seed(cfg.seed)  # the initial weights too: same key, same model
        model = Surrogate(nf, cfg.hidden, cfg.activation)
        Ut = torch.as_tensor(U)
        Yt = torch.as_tensor(Y)
        model.fit_scales(Ut[tr], Yt[tr], linear=cfg.linear_part)
        model = model.to(device=device, dtype=torch.float32)
        Uf = Ut.to(device=device, dtype=torch.float32)
        Yf = Yt.to(device=device, dtype=torch.float32)
        gen = torch.Generator(device=device).manual_seed(cfg.seed + 1)

        def loss(rows):
            u, y = Uf[rows], Yf[rows]
            if model.training and cfg.augment_time_shift:
                theta = torch.rand(len(rows), generator=gen, device=device) * (2 * torch.pi)
                u, y = rotate(u, theta), rotate(y, theta)
            return torch.mean((model.forward_standardised(u) - model.residual_target(u, y)) ** 2)

        progress.start(cfg.epochs, "fit-surrogate", unit="epoch")
        res = train(
            model,
            loss,
            torch.as_tensor(tr, device=device),
            torch.as_tensor(va, device=device),
            cfg,
            on_epoch=lambda r: progress.advance(1, train=r["train"], val=r["val"]),
        )
        progress.stop()
        model = model.double().cpu()
        with torch.no_grad():  # in blocks: a 5 x 256 net on 1.28 M rows at once would hold GBs of activations
            pred = np.concatenate([model(Ut[i : i + 65536]).numpy() for i in range(0, len(Ut), 65536)])
            lin = model.bla(Ut).numpy()

        def mse(rows):
            return float(np.mean(((pred[rows] - Y[rows]) * scale) ** 2)) if len(rows) else None

        amps = bin_amplitudes(U[tr])
        envelope = {"amp_max": amps.max(axis=0).tolist(), "dc_range": [float(U[tr, 0].min()), float(U[tr, 0].max())]}
        unit = g.attrs["display_unit"]
        metrics = {
            f"train_mse_{unit}2": mse(tr),
            f"val_mse_{unit}2": mse(va),
            f"test_mse_{unit}2": mse(te),
            "signals_used": int(U.shape[0]),
            "excluded": excluded,
            "train": len(tr),
            "val": len(va),
            "test": len(te),
            "epochs_run": res.epochs_run,
            "best_epoch": res.best_epoch,
            "train_seconds": res.seconds,
            f"linear_only_test_mse_{unit}2": float(np.mean(((lin[te] - Y[te]) * scale) ** 2)) if len(te) else None,
        }
        tmp = store.temp_folder(STAGE, key)
        store.discard(tmp)
        with store.guard_disk(tmp, keep=False):
            tmp.mkdir(parents=True)
            mconf = {"n_features": nf, "hidden": cfg.hidden, "activation": cfg.activation}
            save_model(
                tmp / "model.pt",
                "surrogate",
                mconf,
                model,
                envelope=envelope,
                display_unit=unit,
                display_scale=scale,
                grid=dict(g.attrs["grid"]),
                history=res.history,
            )
            manifest = {
                "plant": parent.plant,
                "scale": parent.manifest.get("scale", ""),
                "config": config,
                "parents": {"spectra": parent.key},
                "recipe": recipe.model_dump(mode="json"),
                "metrics": metrics,
            }
            art = store.commit(STAGE, key, tmp, manifest)
    return StageResult(art, False, time.perf_counter() - t0, metrics)
