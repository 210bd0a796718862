"""Content-addressed artifact store: one folder per artifact, keyed by what produced it.

    <root>/<stage>/<key[:16]>/manifest.json + payload (data.zarr, model.pt, figures/...)

key = sha256 of canonical JSON of {stage, format version, the stage's resolved config, parent keys}.
An artifact is built in a temporary sibling folder and renamed into place only when complete, under a
per-key lock, so readers never see half an artifact and two processes building the same key end with
one artifact (the second waits, then finds it). The temporary folder name is deterministic, so an
interrupted build can be resumed by the next run of the same key.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import fcntl
import hashlib
import json
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from .errors import IntegrityError, UserError

STAGES = ("simulate", "import", "spectra", "surrogate", "generator", "validate", "refine")
MANIFEST = "manifest.json"


def canonical_json(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def artifact_key(stage: str, fmt: int, config: dict, parents: dict[str, str]) -> str:
    """sha256 of the canonical JSON of what determines the artifact's content."""
    payload = {"stage": stage, "format": fmt, "config": config, "parents": parents}
    return hashlib.sha256(canonical_json(payload).encode()).hexdigest()


def file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def digest_tree(folder: Path) -> dict[str, str]:
    """sha256 of every file under folder (manifest excluded), by POSIX relative path, sorted."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.name != MANIFEST:
            out[p.relative_to(folder).as_posix()] = file_digest(p)
    return out


@dataclass(frozen=True)
class Artifact:
    stage: str
    key: str
    path: Path
    manifest: dict

    @property
    def plant(self) -> str:
        return self.manifest.get("plant", "")

    @property
    def short(self) -> str:
        return self.key[:16]

    def file(self, name: str) -> Path:
        return self.path / name


class Store:
    """A local folder of artifacts (default ./.harmonicff, or $HARMONICFF_STORE)."""

    def __init__(self, root: str | os.PathLike | None = None):
        self.root = Path(root or os.environ.get("HARMONICFF_STORE") or ".harmonicff")

    # ------------------------------------------------------------------------------------- reading
    def folder(self, stage: str, key: str) -> Path:
        return self.root / stage / key[:16]

    def get(self, stage: str, key: str) -> Artifact | None:
        path = self.folder(stage, key)
        man = path / MANIFEST
        if not man.is_file():
            return None
        manifest = json.loads(man.read_text())
        if manifest.get("key") != key:
            raise IntegrityError(
                f"{path} holds key {manifest.get('key')}, not {key}: the store is corrupt; "
                f"remove that folder (or run `harmonicff gc`)"
            )
        return Artifact(stage, key, path, manifest)

    def artifacts(self, stage: str | None = None) -> list[Artifact]:
        """Complete artifacts, newest first."""
        out = []
        for st in [stage] if stage else STAGES:
            d = self.root / st
            if not d.is_dir():
                continue
            for sub in d.iterdir():
                man = sub / MANIFEST
                if sub.name.startswith(".") or not man.is_file():
                    continue
                try:
                    m = json.loads(man.read_text())
                except (OSError, json.JSONDecodeError):
                    continue
                out.append(Artifact(st, m["key"], sub, m))
        out.sort(key=lambda a: a.manifest.get("created", ""), reverse=True)
        return out

    def resolve(self, ref: str, stage: str | tuple[str, ...] | None = None) -> Artifact:
        """Artifact from a full key or a unique prefix (>= 4 hex digits), optionally of one stage (or of
        one of several stages)."""
        ref = ref.strip().lower()
        if len(ref) < 4:
            raise UserError(f"key {ref!r} is too short: give at least 4 hex digits (see `harmonicff ls`)")
        hits = [a for a in self.artifacts() if a.key.startswith(ref)]
        if not hits:
            raise UserError(f"no artifact with key {ref!r} in store {self.root}; `harmonicff ls` lists them")
        if len(hits) > 1:
            raise UserError(f"key prefix {ref!r} is ambiguous ({len(hits)} artifacts): give more digits")
        art = hits[0]
        stages = (stage,) if isinstance(stage, str) else stage
        if stages and art.stage not in stages:
            raise UserError(
                f"artifact {art.short} is a {art.stage!r} artifact, but this stage reads a "
                + " or ".join(repr(s) for s in stages)
                + " artifact"
            )
        return art

    def latest(self, stage: str | tuple[str, ...], plant: str | None = None) -> Artifact:
        """Newest artifact of a stage, or of any of several stages (for the plant, if given)."""
        stages = (stage,) if isinstance(stage, str) else stage
        found = [a for st in stages for a in self.artifacts(st)]
        found.sort(key=lambda a: a.manifest.get("created", ""), reverse=True)
        for a in found:
            if plant is None or a.plant == plant:
                return a
        what = " or ".join(stages) + " artifact" + (f" for plant {plant!r}" if plant else "")
        raise UserError(f"no {what} in store {self.root}: run the stage that makes it first, or pass --from KEY")

    def verify(self, art: Artifact) -> list[str]:
        """Problems found when recomputing every digest of the manifest (empty list = intact)."""
        problems = []
        want = art.manifest.get("files", {})
        have = digest_tree(art.path)
        for name, digest in want.items():
            if name not in have:
                problems.append(f"{name}: missing")
            elif have[name] != digest:
                problems.append(f"{name}: sha256 mismatch")
        for name in have.keys() - want.keys():
            problems.append(f"{name}: not in the manifest")
        return problems

    def require_intact(self, art: Artifact) -> None:
        problems = self.verify(art)
        if problems:
            raise IntegrityError(
                f"artifact {art.stage}/{art.short} failed verification ({'; '.join(problems[:5])}); "
                f"it is corrupt: remove {art.path} and rerun the stage that made it"
            )

    # ------------------------------------------------------------------------------------- writing
    def _check_writable(self) -> None:
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            probe = self.root / f".probe-{os.getpid()}"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as exc:
            raise UserError(
                f"store {self.root} is not writable ({exc.strerror}): pass --store DIR or set "
                f"HARMONICFF_STORE to a folder you can write"
            ) from None

    @contextlib.contextmanager
    def lock(self, stage: str, key: str) -> Iterator[None]:
        """Exclusive per-key lock (blocks while another process builds the same artifact)."""
        self._check_writable()
        d = self.root / stage
        d.mkdir(parents=True, exist_ok=True)
        with open(d / f".lock-{key[:16]}", "a+") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def temp_folder(self, stage: str, key: str) -> Path:
        """Deterministic temporary folder of a key's build (a resumed build finds its chunks here)."""
        return self.root / stage / f".tmp-{key[:16]}"

    def commit(self, stage: str, key: str, tmp: Path, manifest: dict) -> Artifact:
        """Digest the files in tmp, write the manifest and rename tmp into place atomically."""
        manifest = dict(manifest)
        manifest.update(
            stage=stage,
            key=key,
            created=_dt.datetime.now(_dt.UTC).isoformat(timespec="microseconds"),
            files=digest_tree(tmp),
        )
        from . import __version__

        manifest.setdefault("harmonicff_version", __version__)
        try:
            man = tmp / MANIFEST
            with open(man, "w") as fh:
                json.dump(manifest, fh, indent=2, sort_keys=True)
                fh.flush()
                os.fsync(fh.fileno())
            final = self.folder(stage, key)
            os.rename(tmp, final)
        except OSError as exc:
            if exc.errno == errno.ENOSPC:
                raise UserError(
                    f"the disk holding store {self.root} is full; nothing was committed. Free space "
                    f"and rerun (finished chunks are kept in {tmp})"
                ) from None
            raise
        return Artifact(stage, key, final, manifest)

    def discard(self, tmp: Path) -> None:
        shutil.rmtree(tmp, ignore_errors=True)

    @contextlib.contextmanager
    def guard_disk(self, tmp: Path, keep: bool) -> Iterator[None]:
        """Turn a full disk (ENOSPC, EDQUOT) while building into a UserError; keep or drop the partial build."""
        try:
            yield
        except OSError as exc:
            if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise
            if keep:
                hint = f"finished chunks are kept in {tmp}: free space and rerun the same command to resume"
            else:
                self.discard(tmp)
                hint = "the partial artifact was removed: free space and rerun"
            raise UserError(f"the disk holding store {self.root} is full; nothing was committed; {hint}") from None

    # ------------------------------------------------------------------------------------ housekeeping
    def _lock_free(self, stage: str, key16: str) -> bool:
        path = self.root / stage / f".lock-{key16}"
        if not path.exists():
            return True
        with open(path, "a+") as fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return False
            fcntl.flock(fh, fcntl.LOCK_UN)
            return True

    def gc(self, unreferenced: bool = False, keep_days: float = 7.0, dry_run: bool = False) -> list[tuple[Path, int]]:
        """Remove abandoned temporary folders (no process holds their lock) and, with `unreferenced`,
        artifacts older than `keep_days` that no remaining artifact names as a parent (repeated until
        nothing more goes). Returns what was (or would be) removed with its size in bytes."""
        freed: list[tuple[Path, int]] = []

        def size(p: Path) -> int:
            return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())

        for st in STAGES:
            d = self.root / st
            if not d.is_dir():
                continue
            for sub in d.iterdir():
                if sub.name.startswith(".tmp-") and self._lock_free(st, sub.name[5:]):
                    freed.append((sub, size(sub)))
                elif (
                    sub.name.startswith(".lock-")
                    and not (d / sub.name[6:]).exists()
                    and self._lock_free(st, sub.name[6:])
                ):
                    freed.append((sub, 0))
        if unreferenced:
            cutoff = _dt.datetime.now(_dt.UTC) - _dt.timedelta(days=keep_days)
            alive = self.artifacts()
            while True:
                referenced = {k for a in alive for k in a.manifest.get("parents", {}).values()}
                gone = [
                    a
                    for a in alive
                    if a.key not in referenced
                    and _dt.datetime.fromisoformat(a.manifest.get("created", "1970-01-01T00:00:00+00:00")) < cutoff
                ]
                if not gone:
                    break
                for a in gone:
                    freed.append((a.path, size(a.path)))
                alive = [a for a in alive if a not in gone]
        if not dry_run:
            for p, _ in freed:
                if p.is_dir():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)
        return freed
