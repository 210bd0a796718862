"""fit-generator: an MLP G: Y_r -> U trained through the frozen surrogate F on the weighted loss J_FF,
ending in the constraint layer (at most N components, the reference's own always kept, amplitudes
inside the surrogate's training envelope, optional actuator limit)."""

from __future__ import annotations

import numpy as np
import torch

from ..modelio import build_generator, load_surrogate, save_model
from ..nets import rotation_invariant_scale
from ..objective import feature_weights, j_ff
from ..progress import ProgressSink
from ..references import reference_class_features
from ..results import GeneratorMetrics
from ..schemas import FrequencyGrid, Recipe
from ..schemas import Generator as GeneratorCfg  # the schema; the network is nets.GeneratorNet
from ..training import train
from .common import learning_stage

STAGE = "generator"


def generator_model_config(grid: FrequencyGrid, cfg: GeneratorCfg, envelope: dict) -> dict:
    """The model config of a generator for a grid, its schema and the surrogate's training envelope."""
    return {
        "n_features": grid.n_features,
        "hidden": cfg.network.hidden,
        "activation": cfg.network.activation,
        "harmonics": grid.harmonics,
        "max_components": cfg.max_components,
        "allowed_bins": grid.bins,
        "amp_max": envelope["amp_max"],
        "dc_range": envelope["dc_range"],
        "peak_limit": cfg.peak_input_limit,
    }


def fit_generator(
    surrogate,
    grid: FrequencyGrid,
    cfg: GeneratorCfg,
    envelope: dict,
    display_scale: float,
    progress: ProgressSink,
    device: str = "cpu",
):
    """Train G through the frozen F; returns (G, train result, train refs, val refs)."""
    net = cfg.network
    refs = reference_class_features(grid, cfg.references)
    n_val = max(10, int(round(len(refs) * net.val_fraction)))
    val_refs = reference_class_features(grid, cfg.references, n_val, seed=cfg.references.seed + 1000)
    allr = torch.as_tensor(np.concatenate([refs, val_refs]))
    torch.manual_seed(net.seed)  # the initial weights too: same key, same model
    gen = build_generator(generator_model_config(grid, cfg, envelope))
    gen.bla.load_state_dict(surrogate.bla.state_dict())
    m, s_ = rotation_invariant_scale(allr[: len(refs)])
    gen.r_std.mean.copy_(m)
    gen.r_std.std.copy_(s_)
    gen.u_std.mean.zero_()
    gen.u_std.std.copy_(surrogate.x_std.std)
    surrogate = surrogate.to(device=device, dtype=torch.float32)
    for p in surrogate.parameters():
        p.requires_grad_(False)
    gen = gen.to(device=device, dtype=torch.float32)
    w = feature_weights(grid.harmonics, cfg.bin_weights).to(device=device, dtype=torch.float32)
    r = allr.to(device=device, dtype=torch.float32)
    s = float(display_scale)

    phase = {"select": False}

    def loss(rows):
        yr = r[rows]
        return j_ff(yr * s, surrogate(gen(yr, select=phase["select"])) * s, w)

    tr_rows = torch.arange(len(refs), device=device)
    va_rows = torch.arange(len(refs), len(allr), device=device)
    free = int(round(net.epochs * cfg.free_epochs_fraction))
    progress.start(net.epochs, "fit-generator", unit="epoch")
    hist: list[dict] = []
    if free:
        r1 = train(
            gen,
            loss,
            tr_rows,
            va_rows,
            net.model_copy(update={"epochs": free}),
            on_epoch=lambda rec: progress.advance(1, phase="free", train=rec["train"], val=rec["val"]),
        )
        hist = [dict(h, phase="free") for h in r1.history]
    phase["select"] = True
    res = train(
        gen,
        loss,
        tr_rows,
        va_rows,
        net.model_copy(update={"epochs": net.epochs - free}),
        on_epoch=lambda rec: progress.advance(1, phase="constrained", train=rec["train"], val=rec["val"]),
    )
    progress.stop()
    res.history = hist + [dict(h, phase="constrained", epoch=h["epoch"] + free) for h in res.history]
    res.epochs_run += free
    return gen.double().cpu(), surrogate.double().cpu(), res, refs, val_refs


def _fit_into(tmp, parent, recipe: Recipe, progress: ProgressSink, device: str) -> GeneratorMetrics:
    cfg = recipe.generator
    surrogate, payload = load_surrogate(parent.file("model.pt"))
    env = payload["envelope"]
    scale = float(payload["display_scale"])
    unit = payload["display_unit"]
    gen, surrogate, res, refs, val_refs = fit_generator(surrogate, recipe.grid, cfg, env, scale, progress, device)
    with torch.no_grad():

        def mse(x):
            x = torch.as_tensor(x)
            return float(torch.mean(((surrogate(gen(x)) - x) * scale) ** 2))

        metrics = GeneratorMetrics(
            unit=unit,
            train_mse=mse(refs),
            val_mse=mse(val_refs),
            references=len(refs),
            val_references=len(val_refs),
            **res.figures(),
        )
    save_model(
        tmp / "model.pt",
        "generator",
        generator_model_config(recipe.grid, cfg, env),
        gen,
        display_unit=unit,
        display_scale=scale,
        history=res.history,
    )
    return metrics


run_fit_generator = learning_stage(
    STAGE,
    "surrogate",
    lambda recipe: {"generator": recipe.generator.model_dump(mode="json"), "grid": recipe.grid.model_dump(mode="json")},
    _fit_into,
    """Train the generator through a surrogate artifact (the newest for `plant`, or `from_key`).

    Parameters
    ----------
    store : the artifact store
    from_key, plant : the parent surrogate artifact (a key prefix), or the newest for the plant
    recipe : a recipe whose `generator` and `validation` sections replace the parent's (its plant and
        grid must be the data's); None: the parent's recipe
    progress : where training reports its epochs (default: silent)
    device : torch device to train on

    Returns
    -------
    StageResult : the generator artifact, with `GeneratorMetrics` (J_FF through F in the report unit²)
    """,
)
