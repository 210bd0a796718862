"""fit-generator: an MLP G: Y_r -> U trained through the frozen surrogate F on the weighted loss J_FF,
ending in the constraint layer (at most N components, the reference's own always kept, amplitudes
inside the surrogate's training envelope, optional actuator limit)."""

from __future__ import annotations

import torch

from ..learning import (
    check_reference_coverage,
    fit_generator,
    generator_model_config,
    reference_coverage,
    validation_references,
)
from ..modelio import load_surrogate, save_model
from ..progress import ProgressSink
from ..references import reference_class_features
from ..resources import require_training_fits
from ..results import GeneratorMetrics
from ..schemas import Recipe
from .common import learning_stage
from .task import limit_rule_config

STAGE = "generator"


def _fit_into(tmp, parent, recipe: Recipe, progress: ProgressSink, device: str) -> GeneratorMetrics:
    cfg = recipe.generator
    surrogate, payload = load_surrogate(parent.file("model.pt"))
    env = payload["envelope"]
    scale = float(payload["display_scale"])
    unit = payload["display_unit"]
    refs = reference_class_features(recipe.grid, cfg.references)
    coverage = reference_coverage(env, refs)
    warnings = check_reference_coverage(coverage, env, scale, unit)
    for w in warnings:
        progress.log(f"warning: {w}")
    gen, surrogate, res, refs, val_refs = fit_generator(
        surrogate, recipe.grid, cfg, env, scale, progress, device, refs=refs
    )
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
            reference_coverage=coverage,
            warnings=warnings,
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


def _require_fits(parent, recipe: Recipe) -> None:
    """UserError unless training G on the recipe's references, through F, fits in memory."""
    cfg = recipe.generator
    rows = cfg.references.samples + validation_references(cfg.references.samples, cfg.network)
    require_training_fits(cfg.network, recipe.grid.n_features, rows, "the generator", through=recipe.surrogate)


run_fit_generator = learning_stage(
    STAGE,
    "surrogate",
    lambda recipe: (
        {"generator": recipe.generator.model_dump(mode="json"), "grid": recipe.grid.model_dump(mode="json")}
        | limit_rule_config(recipe)
    ),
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
    preflight=_require_fits,
)
