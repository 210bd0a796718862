"""What every stage shares: the result object, progress reporting, and reading a parent artifact."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import zarr

from ..errors import IntegrityError, UserError
from ..recipes import validate_recipe
from ..schemas import Recipe
from ..store import Artifact, Store


class Progress:
    """Progress sink a stage reports into (the CLI draws it with rich; the library default is silent)."""

    def start(self, total: int, label: str, unit: str = "traj") -> None: ...

    def advance(self, n: int = 1, **info) -> None: ...

    def stop(self) -> None: ...

    def log(self, message: str) -> None: ...


class NullProgress(Progress):
    pass


@dataclass
class StageResult:
    artifact: Artifact
    cached: bool
    seconds: float
    summary: dict = field(default_factory=dict)


def parent_artifact(store: Store, stage: str | tuple[str, ...], from_key: str | None, plant: str | None) -> Artifact:
    """The parent named by --from, else the newest of its stage(s) (for the plant); verified intact."""
    art = store.resolve(from_key, stage) if from_key else store.latest(stage, plant)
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
    """The solver settings in simulate's key. Presettling off leaves its fields out, so recipes that do
    not use it keep the keys they had before it existed."""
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
            f"the simulate or import artifact under {art.stage}/{art.short} is gone, so the recipe it records "
            f"cannot be checked against its data: rerun the stages from simulate (or import)"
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


def open_zarr(art: Artifact) -> zarr.Group:
    return zarr.open_group(str(art.file("data.zarr")), mode="r")


DATA_KEYS = (
    "signals",
    "usable",
    "flagged",
    "periods",
    "resampled",
    "filled_samples",
    "rejected_missing",
    "rejected_clipped",
    "rejected_short",
    "drifting",
    "snr_db_y_median",
    "snr_db_y_p05",
    "snr_db_u_median",
)


def lineage_root(store: Store, art: Artifact) -> Artifact | None:
    """The simulate or import artifact at the root of an artifact's ancestry (None if it is gone)."""
    seen = art
    while True:
        parents = seen.manifest.get("parents", {})
        for stage in ("refine", "generator", "surrogate", "spectra", "simulate", "import"):
            if stage in parents:
                nxt = store.get(stage, parents[stage])
                break
        else:
            nxt = None
        if nxt is None:
            break
        seen = nxt
    return seen if seen.stage in ("simulate", "import") else None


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
    if seen.stage == "import":
        out["recordings"] = m.get("source", "")
    return out
