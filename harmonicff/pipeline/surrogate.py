"""fit-surrogate: an MLP F: U_hat -> Y_hat trained on the usable samples of a spectra artifact.

Held-out validation and test splits; MSE reported in the plant's report units squared (deg^2, mm^2)
averaged over the packed features, as the paper quotes it. The artifact also holds the training
envelope: per-bin amplitude maxima and the DC range of the training inputs.
"""

from __future__ import annotations

from ..errors import UserError
from ..learning import TrainingRun, fit_on_arrays
from ..modelio import load_surrogate, save_model
from ..progress import ProgressSink
from ..report import write_surrogate_figures
from ..resources import require_training_fits
from ..results import SurrogateMetrics
from ..schemas import Recipe
from ..store import Store
from .common import learning_stage, open_zarr
from .lifecycle import pinned_threads, stored_metrics

STAGE = "surrogate"
MIN_USABLE = 10  # usable signals a surrogate is fitted on: train, validation and test each need some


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
    if U.shape[0] < MIN_USABLE:
        raise UserError(
            f"only {U.shape[0]} usable samples in spectra {parent.short}, a surrogate needs {MIN_USABLE}: simulate "
            "or record more signals (simulate or acquire --samples, a longer acquire --budget)"
        )
    scale = float(g.attrs["display_scale"])
    unit = g.attrs["display_unit"]
    checkpoint = tmp / "checkpoint.pt"  # a killed run resumes from it; it is not part of the artifact
    with pinned_threads(tmp, keep=False):  # the resumed run's scales and steps sum as the killed run's did
        fit = fit_on_arrays(U, Y, cfg, scale, unit, TrainingRun(progress, device, init_state, checkpoint))
    for ck in tmp.glob("checkpoint*.pt"):  # every member's
        ck.unlink()
    te = fit.test_rows
    if len(te):  # a recipe may hold no test split back
        (tmp / "figures").mkdir(exist_ok=True)
        write_surrogate_figures(tmp / "figures", fit.history, Y[te] * scale, fit.test_prediction * scale, unit)
    save_model(
        tmp / "model.pt",
        "surrogate",
        {"n_features": U.shape[1], "hidden": cfg.hidden, "activation": cfg.activation}
        | ({"members": cfg.members} if cfg.members > 1 else {}),
        fit.model,
        envelope=fit.envelope,
        display_unit=unit,
        display_scale=scale,
        grid=dict(g.attrs["grid"]),
        history=fit.history,
    )
    return fit.metrics.model_copy(update={"excluded": excluded})


def _prior(store: Store, prior_key: str | None = None) -> tuple[dict, dict]:
    """A prior surrogate to fine-tune from: its key joins the config, its weights start the training."""
    if prior_key is None:
        return {}, {}
    prior = store.resolve(prior_key, STAGE)
    return {"prior": prior.key}, {"init_state": load_surrogate(prior.file("model.pt"))[0].state_dict()}


def require_surrogate_fits(recipe: Recipe, rows: int) -> None:
    """UserError unless training the recipe's surrogate on `rows` signals fits in memory."""
    require_training_fits(recipe.surrogate, recipe.grid.n_features, rows, "the surrogate")


def _require_fits(parent, recipe: Recipe) -> None:
    """The stage's preflight: the surrogate on the parent's usable signals (its manifest's count)."""
    require_surrogate_fits(recipe, stored_metrics(parent).usable)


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
    resumable=True,
    preflight=_require_fits,
)
