"""fit-surrogate: an MLP F: U_hat -> Y_hat trained on the usable samples of a spectra artifact.

Held-out validation and test splits; MSE reported in the plant's report units squared (deg^2, mm^2)
averaged over the packed features, as the paper quotes it. The artifact also holds the training
envelope: per-bin amplitude maxima and the DC range of the training inputs.
"""

from __future__ import annotations

import numpy as np
import torch

from ..errors import UserError
from ..learning import split_indices, train_surrogate
from ..modelio import load_surrogate, save_model
from ..progress import ProgressSink
from ..results import SurrogateMetrics
from ..schemas import Recipe
from ..spectral import bin_amplitudes
from ..store import Store
from .common import learning_stage, open_zarr

STAGE = "surrogate"


def _fit_into(
    tmp, parent, recipe: Recipe, progress: ProgressSink, device: str, init_state: dict | None = None
) -> SurrogateMetrics:
    cfg = recipe.surrogate
    g = open_zarr(parent)
    ok = g["usable"][:]
    U = g["U"][:][ok]
    Y = g["Y"][:][ok]
    excluded = int((~ok).sum())
    if excluded:
        progress.log(f"fit-surrogate: {excluded} flagged sample(s) (not converged or diverged) excluded")
    if U.shape[0] < 10:
        raise UserError(f"only {U.shape[0]} usable samples in spectra {parent.short}: simulate more signals")
    scale = float(g.attrs["display_scale"])
    unit = g.attrs["display_unit"]
    tr, va, te = split_indices(U.shape[0], cfg.val_fraction, cfg.test_fraction, cfg.seed)
    model, res = train_surrogate(U, Y, tr, va, cfg, progress, device, init_state=init_state)
    with torch.no_grad():  # in blocks: a 5 x 256 net on 1.28 M rows at once would hold GBs of activations
        Ut = torch.as_tensor(U)
        pred = np.concatenate([model(Ut[i : i + 65536]).numpy() for i in range(0, len(Ut), 65536)])
        lin = model.bla(Ut).numpy()

    def mse(p, rows):
        return float(np.mean(((p[rows] - Y[rows]) * scale) ** 2)) if len(rows) else None

    amps = bin_amplitudes(U[tr])
    envelope = {"amp_max": amps.max(axis=0).tolist(), "dc_range": [float(U[tr, 0].min()), float(U[tr, 0].max())]}
    nf = U.shape[1]
    save_model(
        tmp / "model.pt",
        "surrogate",
        {"n_features": nf, "hidden": cfg.hidden, "activation": cfg.activation},
        model,
        envelope=envelope,
        display_unit=unit,
        display_scale=scale,
        grid=dict(g.attrs["grid"]),
        history=res.history,
    )
    return SurrogateMetrics(
        unit=unit,
        train_mse=mse(pred, tr),
        val_mse=mse(pred, va),
        test_mse=mse(pred, te),
        linear_only_test_mse=mse(lin, te),
        signals_used=int(U.shape[0]),
        excluded=excluded,
        train=len(tr),
        val=len(va),
        test=len(te),
        **res.figures(),
    )


def _prior(store: Store, prior_key: str | None = None) -> tuple[dict, dict]:
    """A prior surrogate to fine-tune from: its key joins the config, its weights start the training."""
    if prior_key is None:
        return {}, {}
    prior = store.resolve(prior_key, STAGE)
    return {"prior": prior.key}, {"init_state": load_surrogate(prior.file("model.pt"))[0].state_dict()}


run_fit_surrogate = learning_stage(
    STAGE,
    "spectra",
    lambda recipe: {"network": recipe.surrogate.model_dump(mode="json")},
    _fit_into,
    """Train the surrogate on a spectra artifact (the newest for `plant`, or `from_key`).

    Parameters
    ----------
    store : the artifact store
    from_key, plant : the parent spectra artifact (a key prefix), or the newest for the plant
    recipe : a recipe whose `surrogate`, `generator` and `validation` sections replace the parent's
        (its plant and grid must be the data's); None: the parent's recipe
    progress : where training reports its epochs (default: silent)
    device : torch device to train on
    prior_key : fine-tune from this surrogate artifact (a prior pre-trained on a rough model's simulated
        data; its network must be the recipe's) instead of a fresh start; its key joins this one's

    Returns
    -------
    StageResult : the surrogate artifact, with `SurrogateMetrics` (MSEs in the plant's report unit²)
    """,
    options=_prior,
)
