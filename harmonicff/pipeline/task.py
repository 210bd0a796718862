"""A reference to track with a trained generator: what validate, refine and export start from."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TypedDict

from ..errors import UserError
from ..plants import require_simulator
from ..references import Reference, task_reference
from ..schemas import Recipe
from ..store import Artifact, Store, file_digest
from .common import check_lineage, data_units, parent_artifact, recipe_of


@dataclass(frozen=True)
class Task:
    """The generator and its surrogate, the recipe they were made with, the data at the lineage's root,
    the reference, and the refine artifact the input comes from (validate and export of a refined input)."""

    generator: Artifact
    surrogate: Artifact
    recipe: Recipe
    root: Artifact
    reference: Reference
    refined: Artifact | None = None
    spectra: Artifact | None = None  # the surrogate's training spectra (its BLA is drawn beside the design)
    reference_file: Path | None = None  # the file (TOML or CSV) the reference was read from (None: a named one)

    @property
    def reference_config(self) -> dict:
        """The reference as a validate key covers it (`reference_config`): name, features, file digest."""
        return reference_config(self.reference, self.reference_file)


class TaskNames(TypedDict, total=False):
    """The keywords that name a task (`design`, `run_validate`, `run_refine`, `run_export`): the reference,
    by name or as a file, TOML or CSV (exactly one), and the design that tracks it, `from_key` (a generator, or a
    refine artifact where the stage takes one) or else the newest generator, of `plant` when given."""

    ref_name: str | None
    ref_file: Path | None
    from_key: str | None
    plant: str | None


def task_names(names: dict, caller: str) -> TaskNames:
    """`names` checked as a caller's `**names: Unpack[TaskNames]`: no other keyword, exactly one reference."""
    unknown = sorted(set(names) - TaskNames.__optional_keys__)
    if unknown:
        raise TypeError(f"{caller}() got an unexpected keyword argument {unknown[0]!r}")
    if (names.get("ref_name") is None) == (names.get("ref_file") is None):
        raise UserError(f"{caller}: give exactly one of --ref NAME or --ref-file FILE (the reference to track)")
    return TaskNames(**names)


def resolve_task(
    store: Store,
    names: TaskNames,
    *,
    recipe: Recipe | None = None,
    stage: str | None = None,
    allow_refined: bool = True,
) -> Task:
    """The task `names` name (as `task_names` checked them: `--from`, a generator or, with
    `allow_refined`, a refine artifact, default the newest generator for the plant; `--ref`/`--ref-file`),
    every artifact verified and the lineage checked.

    `recipe`: the user's recipe file that authorises a python plant recorded in the store. `stage`: the
    stage that plays the task on the plant (refused for a rig, which has no simulator); None: export.
    """
    from_key, plant = names.get("from_key"), names.get("plant")
    ref_name, ref_file = names.get("ref_name"), names.get("ref_file")
    refined, gen_key = split_refine(store, from_key, plant) if allow_refined else (None, from_key)
    gen = parent_artifact(store, "generator", gen_key, plant)
    recipe = recipe_of(gen, recipe)
    root = check_lineage(store, gen, recipe)
    if stage is not None:
        require_simulator(recipe.plant, stage)
    ref = task_reference(recipe.plant.kind, recipe.grid, data_units(root)[1], ref_name, ref_file)
    sur = store.resolve(gen.manifest["parents"]["surrogate"], "surrogate")
    store.require_intact(sur)
    if refined is not None:
        check_reference(refined, ref)
    spec_key = sur.manifest["parents"].get("spectra")
    spectra = store.get("spectra", spec_key) if spec_key else None
    return Task(gen, sur, recipe, root, ref, refined, spectra, None if ref_file is None else Path(ref_file))


def reference_config(ref: Reference, ref_file: Path | None) -> dict:
    """The reference as a key covers it: its name, its features [SI] and the digest of its file."""
    cfg = {"reference": ref.name, "reference_features": [round(x, 15) for x in ref.features.tolist()]}
    if ref_file is not None:
        cfg["reference_file_sha256"] = file_digest(Path(ref_file))
    return cfg


def split_refine(store: Store, from_key: str | None, plant: str | None) -> tuple[Artifact | None, str | None]:
    """(the refine artifact, its generator's key) when --from names a refine artifact, else (None, from_key)."""
    if not from_key or store.resolve(from_key).stage != "refine":
        return None, from_key
    refined = parent_artifact(store, "refine", from_key, plant)
    return refined, refined.manifest["parents"]["generator"]


def check_reference(art: Artifact, ref: Reference) -> None:
    """Refuse a reference other than the one a validate or refine artifact was made for."""
    if art.manifest["config"].get("reference_features") != [round(x, 15) for x in ref.features.tolist()]:
        raise UserError(
            f"{art.stage} artifact {art.short} was made for reference {art.manifest['config'].get('reference')!r}, "
            f"not {ref.name!r}: give that reference, or --from a generator to design an input for {ref.name!r}"
        )


def input_limit_config(recipe: Recipe) -> dict:
    """`input_peak_limit` [input unit] where the generator has an actuator limit, which the polished and
    refined inputs keep to since it went into their keys (before, only G's own output did), and how
    (`limit_rule_config`); nothing without a limit, so those keys are as before."""
    limit = recipe.generator.peak_input_limit
    return {} if limit is None else {"input_peak_limit": limit} | limit_rule_config(recipe)


def limit_rule_config(recipe: Recipe) -> dict:
    """How the actuator limit is kept, in the keys of the artifacts it shapes (G, and the inputs validate
    and refine play) where a limit is set: at every instant, by the AC part with the DC kept (before, on
    256 samples a period only, and by scaling the whole signal); nothing without a limit."""
    if recipe.generator.peak_input_limit is None:
        return {}
    return {"input_peak_kept": "at every instant, the AC part scaled, the DC kept"}
