"""What the stages share: reading a parent artifact, the recipe it was made with, and its lineage."""

from __future__ import annotations

import functools
import time
from collections.abc import Callable

import zarr

from ..devices import require_device
from ..errors import IntegrityError, UserError
from ..progress import ProgressSink, SilentProgress
from ..recipes import validate_recipe
from ..results import DataLineage
from ..schemas import Recipe
from ..store import DATA_STAGES, REGISTRY, Artifact, Store
from .lifecycle import StageResult, StageSpec, run_stage


def parent_artifact(store: Store, stage: str | tuple[str, ...], from_key: str | None, plant: str | None) -> Artifact:
    """The parent named by --from, else the newest of its stage(s) (for the plant); verified intact. Both
    --from and --plant must name the same plant: with `--plant eha --from <a friction key>` the user
    expects the EHA and would get the friction artifact."""
    art = store.resolve(from_key, stage) if from_key else store.latest(stage, plant)
    if from_key and plant and art.plant != plant:
        raise UserError(
            f"--from {from_key} is {art.stage} {art.short} of plant {art.plant!r}, but --plant says {plant!r}: "
            "drop one of them, or give a key of that plant (`harmonicff ls`)"
        )
    store.require_intact(art)
    return art


def holds_store(fn):
    """A stage entry point holds its store shared (Store.in_use) from reading its parents to committing."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        store = kwargs.get("store") or next((a for a in args if isinstance(a, Store)), None)
        if store is None:
            return fn(*args, **kwargs)
        with store.in_use():
            return fn(*args, **kwargs)

    return wrapper


# sections a learning stage takes from the user's recipe; every other section must agree with the parent's
OWN_SECTIONS = {
    "surrogate": ("name", "surrogate", "generator", "validation"),
    "generator": ("name", "generator", "validation"),
}
MUST_AGREE = ("plant", "grid")  # a recipe for another plant or grid than the data's is refused


def solver_config(solver) -> dict:
    """The solver settings in simulate's key. Presettling off leaves its fields out: a recipe that does
    not presettle is keyed by what its data depend on, and keeps its keys."""
    cfg = solver.model_dump(mode="json", exclude={"device"})
    if cfg["presettle_factor"] == 1:
        del cfg["presettle_factor"], cfg["presettle_tol"]
    return cfg


def simulate_config(recipe: Recipe) -> dict:
    """What determines the simulated data, simulate's key config (the device does not: results agree
    to rounding)."""
    return {
        "plant": recipe.plant.model_dump(mode="json"),
        "grid": recipe.grid.model_dump(mode="json"),
        "excitation": recipe.excitation.model_dump(mode="json"),
        "solver": solver_config(recipe.solver),
    }


def differences(a, b, prefix: str = "") -> list[str]:
    """Dotted paths where two JSON-like values differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b)) for d in differences(a.get(k), b.get(k), f"{prefix}{k}.")]
    return [] if a == b else [prefix.rstrip(".") or "(value)"]


def recipe_of(art: Artifact, user_recipe: Recipe | None = None) -> Recipe:
    """The resolved recipe recorded in an artifact's manifest, validated as data (no plant is built).

    Given `user_recipe` (loaded from a file the user named), its plant must equal the recorded one and
    is used in its place: that is how a python plant recorded in a store gets built, and the only way.
    """
    raw = art.manifest.get("recipe")
    if not isinstance(raw, dict):
        raise UserError(f"artifact {art.short} records no recipe; rebuild it with this version")
    recipe = validate_recipe(raw, f"recipe of artifact {art.stage}/{art.short}")
    if user_recipe is None:
        return recipe
    diff = differences(user_recipe.plant.model_dump(mode="json"), recipe.plant.model_dump(mode="json"), "plant.")
    if diff:
        raise UserError(
            f"the recipe given differs from the plant artifact {art.stage}/{art.short} was made for, at "
            f"{', '.join(diff[:6])}: give the recipe the data were made with"
        )
    return recipe.model_copy(update={"plant": user_recipe.plant})


def learning_recipe(stage: str, parent: Artifact, user_recipe: Recipe | None, log=None) -> Recipe:
    """The recipe a learning stage trains with: the parent's, with the stage's own sections from the
    user's recipe when one is given, so an artifact's key (own sections + parent key) covers it all.

    A user's recipe whose plant or grid differs from the data's is refused with the fields named; other
    sections that differ (excitation, solver, an upstream network) are not used, and `log` says so.
    """
    recipe = recipe_of(parent)
    if user_recipe is None:
        return recipe
    if user_recipe.plant.kind != recipe.plant.kind:
        raise UserError(
            f"the recipe given is for a {user_recipe.plant.kind!r} plant (plant.kind) but the data of "
            f"{parent.stage}/{parent.short} are of a {recipe.plant.kind!r} plant: give the recipe they were made with"
        )
    own = OWN_SECTIONS[stage]
    mine = user_recipe.model_dump(mode="json", exclude={"solver": {"device"}})
    theirs = recipe.model_dump(mode="json", exclude={"solver": {"device"}})
    diff = [d for d in differences(mine, theirs) if d.split(".")[0] not in own]
    refused = [d for d in diff if d.split(".")[0] in MUST_AGREE]
    if refused:
        raise UserError(
            f"the recipe given contradicts the data of {parent.stage}/{parent.short} at {', '.join(refused[:6])}: "
            f"the data were made for another plant or grid; give the recipe they were made with, or drop "
            f"--recipe to use the parent's"
        )
    if diff and log is not None:
        log(f"{stage}: the parent's values are kept (the data were made with them) at {', '.join(diff[:6])}")
    return recipe.model_copy(update={k: getattr(user_recipe, k) for k in own})


def check_lineage(store: Store, art: Artifact, recipe: Recipe) -> Artifact:
    """The data artifact at the root of `art`'s lineage, after refusing a recorded recipe whose data
    sections are not those the root's key covers, or a lineage whose root is gone (nothing to check against)."""
    root = lineage_root(store, art)
    if root is None:
        raise IntegrityError(
            f"the data artifact (simulate, import, campaign) under {art.stage}/{art.short} is gone, so the recipe "
            f"it records cannot be checked against its data: rerun the stages from simulate (or import)"
        )
    cfg = root.manifest["config"]
    if root.stage == "simulate":
        want, have = simulate_config(recipe), {k: cfg.get(k) for k in ("plant", "grid", "excitation", "solver")}
    else:
        want = {k: recipe.model_dump(mode="json")[k] for k in MUST_AGREE}
        have = {k: cfg["recipe"].get(k) for k in MUST_AGREE}
    diff = differences(want, have)
    if diff:
        raise IntegrityError(
            f"artifact {art.stage}/{art.short} records a recipe that differs from the data of {root.stage}/"
            f"{root.short} at {', '.join(diff[:6])}: the store was edited; remove {art.path}"
        )
    return root


def learning_parent(
    store: Store, stage: str, parent_stage: str, from_key: str | None, plant: str | None, user_recipe, log
) -> tuple[Artifact, Recipe]:
    """The parent a learning stage trains on (--from, else the newest for the plant), verified, and the
    recipe it trains with (`learning_recipe`), checked against the lineage's data."""
    parent = parent_artifact(store, parent_stage, from_key, plant)
    recipe = learning_recipe(stage, parent, user_recipe, log)
    check_lineage(store, parent, recipe)
    return parent, recipe


def learning_stage(
    stage: str,
    parent_stage: str,
    config_of: Callable,
    fit_into: Callable,
    doc: str,
    options: Callable | None = None,
    resumable: bool = False,
    preflight: Callable | None = None,
) -> Callable:
    """The entry point of a learning stage: `run_fit_<stage>(store, *, from_key, plant, recipe, progress,
    device, **more)` trains on the parent (--from, else the newest of `parent_stage` for the plant) with
    the recipe `learning_recipe` gives, keyed by `config_of(recipe)` and the parent, and built by
    `fit_into(tmp, parent, recipe, progress, device) -> metrics`. A stage with `options(store, **more)
    -> (config, fit keywords)` takes further keywords: their config joins the key, their keywords go to
    `fit_into`. A `resumable` stage keeps its temporary folder across a kill (a training checkpoint).
    `preflight(parent, recipe)` runs only when the artifact is built, before its temporary folder exists
    (the memory the training needs)."""

    @holds_store
    def run(
        store: Store,
        *,
        from_key: str | None = None,
        plant: str | None = None,
        recipe: Recipe | None = None,
        progress: ProgressSink | None = None,
        device: str = "cpu",
        **more,
    ) -> StageResult:
        require_device(device)
        if more and options is None:
            raise TypeError(f"run_fit_{stage} takes no keyword(s) {sorted(more)}")
        progress = progress or SilentProgress()
        t0 = time.perf_counter()
        extra, kw = options(store, **more) if options else ({}, {})
        parent, rec = learning_parent(store, stage, parent_stage, from_key, plant, recipe, progress.log)
        check = None if preflight is None else lambda: preflight(parent, rec)
        spec = learning_spec(stage, parent, rec, {**config_of(rec), **extra}, resumable, check)
        return run_stage(store, spec, lambda tmp: fit_into(tmp, parent, rec, progress, device, **kw), t0)

    run.__name__ = run.__qualname__ = f"run_fit_{stage}"
    run.__doc__ = doc
    return run


def learning_spec(
    stage: str,
    parent: Artifact,
    recipe: Recipe,
    config: dict,
    resumable: bool = False,
    preflight: Callable[[], None] | None = None,
) -> StageSpec:
    """The StageSpec of a learning stage: its own config on one parent, the recipe it trained with, and the
    check run before it builds (`StageSpec.preflight`)."""
    return StageSpec(
        stage,
        config,
        {parent.stage: parent.key},
        parent.plant,
        parent.manifest.get("scale", ""),
        recipe.model_dump(mode="json"),
        resumable=resumable,
        preflight=preflight,
    )


def open_zarr(art: Artifact) -> zarr.Group:
    """An artifact's data.zarr, opened read-only."""
    return zarr.open_group(str(art.file("data.zarr")), mode="r")


# the data-quality figures a lineage root's metrics may carry into validate's `data` (results.DataLineage)
DATA_KEYS = tuple(k for k in DataLineage.model_fields if k not in ("source", "key", "recordings"))


def lineage_root(store: Store, art: Artifact) -> Artifact | None:
    """The simulate or import artifact at the root of an artifact's ancestry (None if it is gone).
    Any parent leads there: every stage but the data stages reads one (store.REGISTRY)."""
    seen = art
    while seen.stage not in DATA_STAGES:
        parents = seen.manifest.get("parents", {})
        nxt = next((store.get(st, key) for st, key in sorted(parents.items()) if st in REGISTRY), None)
        if nxt is None:
            return None
        seen = nxt
    return seen


def data_units(root: Artifact) -> tuple[str, str]:
    """(input unit, output SI unit) of a lineage root's data, as its arrays record them."""
    attrs = open_zarr(root).attrs
    return str(attrs["input_unit"]), str(attrs["output_unit"])


def data_lineage(seen: Artifact) -> dict:
    """Where training data came from: a lineage root (check_lineage), with its data-quality figures (for
    an import: estimated SNR, rejected, filled, drifting)."""
    m = seen.manifest.get("metrics", {})
    out = {"source": seen.stage, "key": seen.key}
    out.update({k: m[k] for k in DATA_KEYS if k in m})
    if seen.stage in ("import", "campaign"):
        out["recordings"] = seen.manifest.get("source", m.get("source", ""))
    return out
