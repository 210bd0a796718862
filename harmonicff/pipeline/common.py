"""What every stage shares: the result object, progress reporting, and reading a parent artifact."""

from __future__ import annotations

from dataclasses import dataclass, field

import zarr

from ..errors import UserError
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


def recipe_of(art: Artifact) -> Recipe:
    """The resolved recipe recorded in an artifact's manifest."""
    raw = art.manifest.get("recipe")
    if raw is None:
        raise UserError(f"artifact {art.short} records no recipe; rebuild it with this version")
    return validate_recipe(raw, f"recipe of artifact {art.short}")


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


def data_lineage(store: Store, art: Artifact) -> dict:
    """Where an artifact's training data came from: the simulate or import artifact at the root of its
    ancestry, with its data-quality figures (for an import: estimated SNR, rejected, filled, drifting)."""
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
    if seen.stage not in ("simulate", "import"):
        return {}
    m = seen.manifest.get("metrics", {})
    out = {"source": seen.stage, "key": seen.key}
    out.update({k: m[k] for k in DATA_KEYS if k in m})
    if seen.stage == "import":
        out["recordings"] = m.get("source", "")
    return out
