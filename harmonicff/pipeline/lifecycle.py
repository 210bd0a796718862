"""The one lifecycle every stage runs: key -> lock -> cache hit, or build in a temporary folder -> commit.

A stage states what its artifact depends on (a `StageSpec`: its config and parents, which make the key)
and gives a `build(tmp) -> metrics` that writes the payload into `tmp`. `run_stage` does the rest: it
holds the store shared (so `gc --unreferenced` never removes a parent in use), takes the key's lock,
returns the artifact if it exists, else builds it under the disk guard, writes the manifest and renames
the folder into place. A build that fails leaves nothing behind, unless the stage is `resumable`
(simulate, fit-surrogate), whose finished chunks or training checkpoint are kept for the next run of the
same key; `pinned_threads` makes that next run compute with the torch thread count the first one used.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..errors import IntegrityError
from ..results import StageMetrics, metrics_of
from ..rigfiles import read_json_object
from ..store import STAGE_FORMATS, Artifact, Store, artifact_key


@dataclass(frozen=True)
class StageSpec:
    """What an artifact of a stage depends on, and what its manifest says besides its metrics.

    Parameters
    ----------
    stage : the stage's name (a key of `store.REGISTRY`)
    config : everything besides the parents that determines the artifact (JSON-like)
    parents : stage -> key of each parent artifact
    plant, scale : the recipe's name and scale, for `ls`
    recipe : the resolved recipe the artifact was made with (JSON), or None to copy nothing
    resumable : keep the temporary folder when the build fails (its finished chunks are resumed)
    extra : further manifest fields (import: the folder the recordings came from)
    preflight : called when the artifact must be built, before its temporary folder exists: a check
        that refuses a build that cannot succeed (memory) without refusing a cache hit
    """

    stage: str
    config: dict
    parents: dict[str, str]
    plant: str
    scale: str
    recipe: dict | None
    resumable: bool = False
    extra: dict = field(default_factory=dict)
    preflight: Callable[[], None] | None = field(default=None, compare=False)

    @property
    def key(self) -> str:
        return artifact_key(self.stage, STAGE_FORMATS[self.stage], self.config, self.parents)


@dataclass
class StageResult:
    """An artifact a stage made or found, how long it took [s], and its metrics."""

    artifact: Artifact
    cached: bool
    seconds: float
    metrics: StageMetrics

    @property
    def summary(self) -> dict:
        """The metrics as a JSON-like dict (what the manifest holds)."""
        return self.metrics.model_dump(mode="json")


def stored_metrics(art: Artifact) -> StageMetrics:
    """The metrics of an artifact's manifest, as its stage's model (the store's verification has checked
    them as that model, strictly, before it hands the artifact over: `store.shape_problems`)."""
    return metrics_of(art.stage, art.manifest.get("metrics", {}))


def run_stage(
    store: Store, spec: StageSpec, build: Callable[[Path], StageMetrics], started: float | None = None
) -> StageResult:
    """The artifact of `spec`: found in the store, or built by `build(tmp)` and committed.

    `started` is the perf_counter time the stage began (its reading of parents counts), default now.
    """
    t0 = time.perf_counter() if started is None else started
    key = spec.key
    with store.in_use(), store.lock(spec.stage, key):
        hit = store.get(spec.stage, key)
        if hit is not None:
            metrics = stored_metrics(hit)
            store.mark_found(hit)  # the next stage without --from reads this one, not one made before now
            return StageResult(hit, True, time.perf_counter() - t0, metrics)
        if spec.preflight is not None:
            spec.preflight()
        tmp = store.temp_folder(spec.stage, key)
        if not spec.resumable:
            store.discard(tmp)
        try:
            with store.guard_disk(tmp, keep=spec.resumable):
                tmp.mkdir(parents=True, exist_ok=True)
                metrics = build(tmp)
            manifest = {
                "plant": spec.plant,
                "scale": spec.scale,
                "config": spec.config,
                "parents": spec.parents,
                "recipe": spec.recipe,
                "metrics": metrics.model_dump(mode="json"),
                **spec.extra,
            }
            art = store.commit(spec.stage, key, tmp, manifest)
        except BaseException:
            if not spec.resumable:
                store.discard(tmp)
            raise
    return StageResult(art, False, time.perf_counter() - t0, metrics)


THREADS_JSON = "threads.json"
MAX_THREADS = 4096  # a torch thread count no machine exceeds: a larger one in threads.json is not a count


@contextlib.contextmanager
def pinned_threads(folder: Path, *, keep: bool = True) -> Iterator[int]:
    """torch's thread count while a resumable build computes in `folder`: the one the first process that
    built there used, kept in `folder/threads.json`. Another count sums in another order, so a training
    resumed from its checkpoint (or a campaign's next round) on a busier or idler machine would end in
    other last bits than the uninterrupted run, and a campaign would then propose other signals; the CLI
    gives torch the cores free when it starts, so the count does change between runs. The process's own
    count is restored after. With `keep` off the file is removed once the build finished (a temporary
    folder about to be committed); a build that raised or was killed keeps it for the run that resumes.

    Raises
    ------
    IntegrityError : threads.json holds anything but a whole number from 1 to MAX_THREADS
    UserError : threads.json is not a JSON object
    """
    path = folder / THREADS_JSON
    if path.is_file():
        n = read_json_object(path, "the torch thread count a build started with").get("torch_threads")
        if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= MAX_THREADS:
            raise IntegrityError(
                f"{path}: torch_threads must be a whole number from 1 to {MAX_THREADS}, got {n!r:.40}; remove "
                f"the file to compute with this process's count (what is computed from then on may differ in "
                f"the last bits from an uninterrupted run)"
            )
    else:
        n = torch.get_num_threads()
        folder.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{THREADS_JSON}.tmp")
        tmp.write_text(json.dumps({"torch_threads": n}))
        tmp.replace(path)  # a kill leaves no half-written file
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield n
    finally:
        torch.set_num_threads(before)
    if not keep:
        path.unlink()
