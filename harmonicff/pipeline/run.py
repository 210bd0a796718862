"""run: every stage in order for one recipe; each is a cache hit where nothing changed."""

from __future__ import annotations

from collections.abc import Callable

from ..errors import UserError
from ..progress import ProgressSink
from ..references import NAMED, named_reference
from ..schemas import Recipe
from ..store import Store
from .generator import run_fit_generator
from .lifecycle import StageResult
from .simulate import run_simulate
from .spectra import run_spectra
from .surrogate import run_fit_surrogate
from .validate import run_validate


def run_all(
    recipe: Recipe,
    store: Store,
    *,
    scale: str = "",
    refs: list[str] | None = None,
    progress: ProgressSink | None = None,
    device: str = "cpu",
    on_stage: Callable[[str, StageResult], None] | None = None,
) -> list[StageResult]:
    """Simulate -> spectra -> fit-surrogate -> fit-generator -> validate (each of `refs`, default every named
    reference of the plant kind; a name the kind lacks is refused before anything runs)."""

    def note(name, r):
        if on_stage:
            on_stage(name, r)
        return r

    names = refs or list(NAMED.get(recipe.plant.kind, {}))
    if refs and recipe.plant.kind not in NAMED:  # run takes no --ref-file, which the general message names
        raise UserError(
            f"plant kind {recipe.plant.kind!r} has no named references ({', '.join(map(repr, refs))} given): run "
            "without --ref, then `harmonicff validate --recipe RECIPE --ref-file FILE` for your references"
        )
    for n in names:  # a mistyped name is refused before the simulation and training, not hours after
        named_reference(recipe.plant.kind, n, recipe.grid)
    sim = note("simulate", run_simulate(recipe, store, scale=scale, progress=progress))
    spec = note("spectra", run_spectra(store, from_key=sim.artifact.key, progress=progress))
    sur = note(
        "fit-surrogate",
        run_fit_surrogate(store, from_key=spec.artifact.key, recipe=recipe, progress=progress, device=device),
    )
    gen = note(
        "fit-generator",
        run_fit_generator(store, from_key=sur.artifact.key, recipe=recipe, progress=progress, device=device),
    )
    return [
        note("validate", run_validate(store, recipe=recipe, ref_name=n, from_key=gen.artifact.key, progress=progress))
        for n in names
    ]
