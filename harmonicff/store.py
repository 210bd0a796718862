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
import hashlib
import json
import math
import os
import shutil
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from filelock import FileLock, ReadWriteLock, Timeout
from pydantic import ValidationError

from ._version import __version__
from .errors import IntegrityError, UserError
from .results import METRICS, metrics_of


@dataclass(frozen=True)
class StageInfo:
    """One stage of the pipeline as the store knows it.

    `format` is part of every key of the stage: bumping it makes every old artifact of that stage (and
    everything built on it) a cache miss. Version 2+ manifests carry `manifest_sha256`. `reads` are the
    stages whose artifacts it may take as parents; `command` is the CLI command that makes it.
    """

    name: str
    format: int
    reads: tuple[str, ...]
    command: str


REGISTRY: dict[str, StageInfo] = {
    s.name: s
    for s in (
        StageInfo("simulate", 2, (), "simulate"),
        StageInfo("import", 3, (), "import"),
        StageInfo("campaign", 1, (), "acquire --budget"),
        StageInfo("spectra", 2, ("simulate", "import", "campaign"), "spectra"),
        StageInfo("surrogate", 4, ("spectra",), "fit-surrogate"),
        StageInfo("generator", 4, ("surrogate",), "fit-generator"),
        StageInfo("validate", 6, ("generator", "refine"), "validate"),
        StageInfo("refine", 8, ("generator",), "refine"),
    )
}
STAGE_FORMATS = {name: info.format for name, info in REGISTRY.items()}
STAGES = tuple(REGISTRY)
DATA_STAGES = tuple(name for name, info in REGISTRY.items() if not info.reads)  # lineage roots: measured data
MANIFEST = "manifest.json"
STORE_LOCK = ".store-lock"
MAX_MANIFEST_BYTES = 64 * 2**20


def folder_label(name: str) -> str:
    """A recipe's name as part of a folder name under the store: only letters, digits, '.', '_' and '-'
    (anything else, '/' and '..' included, becomes '_'), at most 64 characters, never starting with '.'.
    A recipe is a user's file: its name must not place a folder outside the store."""
    label = "".join(c if c.isascii() and (c.isalnum() or c in "._-") else "_" for c in name)[:64]
    return ("_" + label[1:] if label.startswith(".") else label) or "_"


def is_full_key(key) -> bool:
    """Whether `key` is a whole artifact key: 64 lowercase hex digits, as `artifact_key` makes them."""
    return isinstance(key, str) and len(key) == 64 and all(c in "0123456789abcdef" for c in key)


def canonical_json(obj) -> str:
    """JSON with sorted keys and no spaces: the bytes a key is the sha256 of."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def artifact_key(stage: str, fmt: int, config: dict, parents: dict[str, str]) -> str:
    """sha256 of the canonical JSON of what determines the artifact's content."""
    payload = {"stage": stage, "format": fmt, "config": config, "parents": parents}
    return hashlib.sha256(canonical_json(payload).encode()).hexdigest()


def manifest_digest(manifest: dict) -> str:
    """sha256 of the canonical JSON of a manifest without its own digest field."""
    body = {k: v for k, v in manifest.items() if k != "manifest_sha256"}
    return hashlib.sha256(canonical_json(body).encode()).hexdigest()


def manifest_problems(stage: str, folder_name: str, manifest) -> list[str]:
    """What is wrong with a manifest on its own (no file digests): its key must be the content address of
    the config and parents it records, its folder the key's prefix, and its digest must match."""
    if not isinstance(manifest, dict):
        return [f"{MANIFEST}: not a JSON object"]
    key = manifest.get("key")
    if not is_full_key(key):
        return [f"{MANIFEST}: no key"]
    problems = []
    if folder_name != key[:16]:
        problems.append(f"folder {folder_name} does not hold key {key[:16]}")
    config, parents = manifest.get("config"), manifest.get("parents")
    if manifest.get("stage") != stage or not isinstance(config, dict) or not isinstance(parents, dict):
        problems.append(f"{MANIFEST}: stage, config or parents missing")
    elif not all(isinstance(st, str) and is_full_key(k) for st, k in parents.items()):
        problems.append(f"{MANIFEST}: a parent is not a stage's full key (a folder name outside the store?)")
    elif artifact_key(stage, STAGE_FORMATS[stage], config, parents) != key:
        problems.append(
            "key mismatch: the recorded config or parents do not hash to the key (edited manifest, or made by "
            "another format version)"
        )
    problems += shape_problems(manifest)
    if manifest.get("manifest_sha256") != manifest_digest(manifest):
        problems.append(f"{MANIFEST}: digest mismatch (edited metrics, files or recipe) or no digest")
    return problems


# what a manifest's fields must be where harmonicff reads them (present or not, as the stage wrote it)
_TEXT_FIELDS = ("plant", "scale", "created", "harmonicff_version", "source")
_TABLE_FIELDS = ("metrics", "recipe", "rig")


def shape_problems(manifest: dict) -> list[str]:
    """A manifest's fields of the wrong kind (a number where the file table or a name belongs, text where
    a count belongs): a stage writes each as a table or text, and its metrics as its stage's model
    (`results.METRICS`), so another kind is an edit, and readers (`ls`, `verify`, the stages) must not be
    handed it."""
    files = manifest.get("files")
    problems = []
    if not isinstance(files, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in files.items()):
        problems.append(f"{MANIFEST}: files is not a table of file names and digests")
    problems += [f"{MANIFEST}: {f} is not text" for f in _TEXT_FIELDS if not isinstance(manifest.get(f, ""), str)]
    problems += [f"{MANIFEST}: {f} is not a table" for f in _TABLE_FIELDS if not isinstance(manifest.get(f, {}), dict)]
    stage, metrics = manifest.get("stage"), manifest.get("metrics", {})
    if isinstance(metrics, dict) and isinstance(stage, str) and stage in METRICS:  # else manifest_problems says
        try:  # strict: a count written as text or a float is an edit, not something to coerce
            metrics_of(stage, metrics, strict=True)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(["metrics", *(str(x) for x in first["loc"])])
            problems.append(
                f"{MANIFEST}: {where} is not what the {stage} stage writes ({first['msg']}"
                + (f"; {exc.error_count() - 1} more" if exc.error_count() > 1 else "")
                + ")"
            )
    return problems


def read_manifest(path: Path) -> dict:
    """A manifest file as a dict; IntegrityError if it is unreadable, truncated or not an object."""
    try:
        if path.stat().st_size > MAX_MANIFEST_BYTES:
            raise IntegrityError(f"{path}: larger than {MAX_MANIFEST_BYTES >> 20} MiB: not a manifest")
        m = json.loads(path.read_bytes())
    except (OSError, ValueError) as exc:
        raise IntegrityError(f"{path}: unreadable or truncated manifest ({exc}); remove {path.parent}") from None
    if not isinstance(m, dict):
        raise IntegrityError(f"{path}: not a JSON object; remove {path.parent}")
    return m


def file_digest(path: Path) -> str:
    """sha256 of a file's bytes (hex)."""
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def digest_tree(folder: Path) -> dict[str, str]:
    """sha256 of every file under folder (manifest excluded), by POSIX relative path, sorted."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.name != MANIFEST:
            out[p.relative_to(folder).as_posix()] = file_digest(p)
    return out


MAX_KEEP_DAYS = 36525.0  # gc --keep-days: a cutoff older than this predates every artifact (and the calendar's range)
FOUND_PREFIX = ".found-"  # <stage>/.found-<key16>: when a stage last found that artifact as its cache hit
MAX_FOUND_BYTES = 64


def _utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="microseconds")


@dataclass(frozen=True)
class Artifact:
    """A committed artifact: its stage, key, folder and manifest."""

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


_IN_USE: dict[str, int] = {}  # store root -> depth of in_use() in this process


class Store:
    """A local folder of artifacts (default ./.harmonicff, or $HARMONICFF_STORE)."""

    def __init__(self, root: str | os.PathLike | None = None):
        self.root = Path(root or os.environ.get("HARMONICFF_STORE") or ".harmonicff")

    # ------------------------------------------------------------------------------------- reading
    def folder(self, stage: str, key: str) -> Path:
        """Where an artifact of a key lives (it may not exist)."""
        return self.root / stage / key[:16]

    def get(self, stage: str, key: str) -> Artifact | None:
        """The artifact of a full key (64 hex digits), verified against its manifest, or None if there is none.
        A prefix is refused here (its folder would hold another key, read as corruption): `resolve` takes one."""
        if not is_full_key(key):
            raise UserError(
                f"{key!r} is not a full artifact key (64 hex digits); for a prefix from `harmonicff ls`, "
                f"resolve it first (Store.resolve, or --from on the command line)"
            )
        path = self.folder(stage, key)
        man = path / MANIFEST
        if not man.is_file():
            return None
        manifest = read_manifest(man)
        if manifest.get("key") != key:
            raise IntegrityError(
                f"{path} holds key {manifest.get('key')}, not {key}: the store is corrupt; "
                f"remove that folder (or run `harmonicff gc`)"
            )
        problems = manifest_problems(stage, path.name, manifest)
        if problems:
            raise IntegrityError(
                f"artifact {stage}/{key[:16]} failed verification ({'; '.join(problems)}); remove {path} and "
                f"rerun the stage that made it"
            )
        return Artifact(stage, key, path, manifest)

    def exists(self) -> bool:
        """Whether the store's folder exists; UserError when its path is something other than a folder."""
        if self.root.is_dir():
            return True
        if self.root.exists() or self.root.is_symlink():
            raise UserError(
                f"store {self.root} is not a folder: pass --store DIR or set HARMONICFF_STORE to the store's folder"
            )
        return False

    def _scan(self, stage: str | None) -> tuple[list[Artifact], list[tuple[Path, str]]]:
        good, broken = [], []
        if not self.exists():
            return good, broken
        for st in [stage] if stage else STAGES:
            d = self.root / st
            if not d.is_dir():
                continue
            for sub in sorted(d.iterdir()):
                if sub.name.startswith(".") or not sub.is_dir():
                    continue
                man = sub / MANIFEST
                if not man.is_file():
                    broken.append((sub, f"no {MANIFEST}"))
                    continue
                try:
                    m = read_manifest(man)
                except IntegrityError as exc:
                    broken.append((sub, str(exc)))
                    continue
                problems = manifest_problems(st, sub.name, m)
                if problems:
                    broken.append((sub, "; ".join(problems)))
                    continue
                good.append(Artifact(st, m["key"], sub, m))
        good.sort(key=lambda a: str(a.manifest.get("created", "")), reverse=True)
        return good, broken

    def artifacts(self, stage: str | None = None) -> list[Artifact]:
        """Complete artifacts whose manifests are intact, newest first (see `broken` for the others)."""
        return self._scan(stage)[0]

    def broken(self, stage: str | None = None) -> list[tuple[Path, str]]:
        """Artifact folders whose manifest is missing, unreadable, keyless or fails its key or digest."""
        return self._scan(stage)[1]

    def resolve(self, ref: str, stage: str | tuple[str, ...] | None = None) -> Artifact:
        """Artifact from a full key or a unique prefix (>= 4 hex digits), optionally of one stage (or of
        one of several stages)."""
        ref = ref.strip().lower()
        if len(ref) < 4:
            raise UserError(f"key {ref!r} is too short: give at least 4 hex digits (see `harmonicff ls`)")
        good, broken = self._scan(None)
        hits = [a for a in good if a.key.startswith(ref)]
        bad = [(p, why) for p, why in broken if p.name.startswith(ref[:16])]
        if not hits and bad:
            raise IntegrityError(
                f"artifact {bad[0][0].parent.name}/{bad[0][0].name} failed verification ({bad[0][1]}); remove "
                f"{bad[0][0]} and rerun the stage that made it"
            )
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
        """Newest artifact of a stage, or of any of several stages (for the plant, if given): the one made or
        found as a cache hit last (`made_or_found`), so a stage run without --from reads the artifact the
        user's last command of the stage before made or found, not one made in between."""
        stages = (stage,) if isinstance(stage, str) else stage
        found = [a for st in stages for a in self.artifacts(st)]
        found.sort(key=self.made_or_found, reverse=True)
        for a in found:
            if plant is None or a.plant == plant:
                return a
        what = " or ".join(stages) + " artifact" + (f" for plant {plant!r}" if plant else "")
        make = " or ".join(f"`harmonicff {REGISTRY[s].command}`" for s in stages if s in REGISTRY)
        broken = [b for st in stages for b in self.broken(st)]
        failed = (
            f" ({len(broken)} failed verification and {'was' if len(broken) == 1 else 'were'} not used, e.g. "
            f"{broken[0][0].parent.name}/{broken[0][0].name}: {broken[0][1]}; `harmonicff verify --all` lists them)"
            if broken
            else ""
        )
        raise UserError(
            f"no {what} in store {self.root}{failed}: run {make or 'the stage that makes it'} first (or "
            f"`harmonicff run`), or pass --from KEY"
        )

    def _found_marker(self, art: Artifact) -> Path:
        return self.root / art.stage / f"{FOUND_PREFIX}{art.short}"

    @staticmethod
    def _stale_marker(stage_dir: Path, marker: Path) -> bool:
        """A found-marker whose artifact is gone, or the temporary file of a marker's write that was cut
        short (left an hour: a write in progress takes microseconds and must not lose its file)."""
        name = marker.name[len(FOUND_PREFIX) :]
        if len(name) == 16:
            return not (stage_dir / name).is_dir()
        try:
            return marker.lstat().st_mtime < _dt.datetime.now(_dt.UTC).timestamp() - 3600
        except OSError:
            return False

    def mark_found(self, art: Artifact) -> None:
        """Record that a stage found `art` as its cache hit now (the time `made_or_found` reads)."""
        marker = self._found_marker(art)
        tmp = marker.with_name(f"{marker.name}.{os.getpid()}")
        tmp.write_text(_utc_now())
        os.replace(tmp, marker)  # a marker is replaced whole, never read half written

    def made_or_found(self, art: Artifact) -> str:
        """When `art` was made or last found as a cache hit, whichever is later (UTC, ISO 8601)."""
        made = str(art.manifest.get("created", ""))
        marker = self._found_marker(art)
        if not marker.exists() and not marker.is_symlink():
            return made
        try:
            if marker.is_symlink() or not marker.is_file() or marker.stat().st_size > MAX_FOUND_BYTES:
                raise ValueError("not a small file")
            found = _dt.datetime.fromisoformat(marker.read_bytes().decode("ascii"))
            if found.utcoffset() != _dt.timedelta(0):
                raise ValueError("not a UTC time")
        except (OSError, ValueError) as exc:
            raise IntegrityError(
                f"{marker}: not a time harmonicff wrote ({exc}); remove it (artifact {art.stage}/{art.short} is "
                f"intact and counts as made at {made or 'an unknown time'} again)"
            ) from None
        return max(made, found.isoformat(timespec="microseconds"))

    def verify(self, art: Artifact) -> list[str]:
        """Problems found when recomputing every digest of the manifest (empty list = intact)."""
        problems = manifest_problems(art.stage, art.path.name, art.manifest)
        want = art.manifest.get("files", {})
        if not isinstance(want, dict):  # manifest_problems has said so (shape_problems): nothing to compare
            return problems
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
        """IntegrityError unless every file digest of the artifact matches its manifest."""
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
        with self.in_use(), FileLock(d / f".lock-{key[:16]}"):  # in_use: the root exists by now
            yield

    @contextlib.contextmanager
    def in_use(self) -> Iterator[None]:
        """Shared store lock, held by every stage while it reads its parents and builds: `gc --unreferenced`
        takes it exclusively, so it never removes a parent a running stage is about to reference.
        Re-entrant within a process."""
        root = os.path.abspath(self.root)
        depth = _IN_USE.get(root, 0)
        if depth:
            _IN_USE[root] = depth + 1
            try:
                yield
            finally:
                _IN_USE[root] -= 1
            return
        if not self.root.is_dir():  # nothing to protect yet, and a refused stage leaves no store behind
            yield
            return
        self._check_writable()
        with self._store_lock(write=False):
            _IN_USE[root] = 1
            try:
                yield
            finally:
                _IN_USE[root] = 0

    @contextlib.contextmanager
    def _store_lock(self, write: bool) -> Iterator[None]:
        """The store's lock (filelock's SQLite ReadWriteLock): shared, waiting for a writer; or exclusive,
        Timeout at once if anyone holds it. A `.store-lock` that is not a lock database (a store copied
        from elsewhere, a damaged file) is a UserError, never an sqlite traceback."""
        path = self.root / STORE_LOCK
        lock = None
        try:
            lock = ReadWriteLock(path, is_singleton=False)
            if write:
                lock.acquire_write(blocking=False)
            else:
                lock.acquire_read()
        except (sqlite3.DatabaseError, ValueError) as exc:
            if lock is not None:
                lock.close()
            raise UserError(
                f"{path} is not harmonicff's store lock ({exc}): if no harmonicff runs on store {self.root}, "
                f"remove that file and rerun"
            ) from None
        except BaseException:
            lock.close()
            raise
        try:
            yield
        finally:
            lock.release()
            lock.close()

    def temp_folder(self, stage: str, key: str) -> Path:
        """Deterministic temporary folder of a key's build (a resumed build finds its chunks here)."""
        return self.root / stage / f".tmp-{key[:16]}"

    def commit(self, stage: str, key: str, tmp: Path, manifest: dict) -> Artifact:
        """Digest the files in tmp, write the manifest and rename tmp into place atomically."""
        manifest = json.loads(json.dumps(manifest))  # a copy: the caller may go on changing its metrics
        manifest.update(
            stage=stage,
            key=key,
            created=_utc_now(),
            files=digest_tree(tmp),
        )
        manifest.setdefault("harmonicff_version", __version__)
        manifest["manifest_sha256"] = manifest_digest(manifest)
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
        """Remove a temporary build folder (if any)."""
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
        try:
            with FileLock(path, blocking=False):
                return True
        except Timeout:
            return False

    def gc(self, unreferenced: bool = False, keep_days: float = 7.0, dry_run: bool = False) -> list[tuple[Path, int]]:
        """Remove abandoned temporary folders (no process holds their lock) and, with `unreferenced`,
        artifacts older than `keep_days` that no remaining artifact names as a parent (repeated until
        nothing more goes). Returns what was (or would be) removed with its size in bytes.

        `unreferenced` takes the store lock exclusively: while any stage runs (it holds the lock shared
        from before it reads its parents until it commits) it refuses rather than remove a parent in use.
        A symbolic link is removed as a link, never followed. UserError lists what could not be removed.
        """
        if not (math.isfinite(keep_days) and 0 <= keep_days <= MAX_KEEP_DAYS):
            raise UserError(
                f"--keep-days must be a finite number of days from 0 to {MAX_KEEP_DAYS:g} (a century), "
                f"got {keep_days:g}"
            )
        if not self.exists():
            return []
        if not unreferenced:
            return self._gc_temps(dry_run)
        self._check_writable()
        try:
            with self._store_lock(write=True):  # Timeout only here, on taking it: the body takes no lock
                alive, broken = self._scan(None)
                if broken:
                    raise UserError(
                        f"{len(broken)} artifact(s) in {self.root} have a missing or corrupt manifest (e.g. "
                        f"{broken[0][0]}: {broken[0][1]}), so which parents they need is unknown: gc "
                        f"--unreferenced did nothing; `harmonicff verify --all` lists them, remove or repair them"
                    )
                freed = self._gc_temps(dry_run)
                freed += self._gc_unreferenced(alive, keep_days, dry_run)
        except Timeout:
            raise UserError(
                f"a harmonicff stage is running on store {self.root}: gc --unreferenced could remove a parent it "
                f"is using, so it did nothing; rerun it when no stage is running"
            ) from None
        return freed

    def _gc_temps(self, dry_run: bool) -> list[tuple[Path, int]]:
        freed: list[tuple[Path, int]] = []
        for st in STAGES:
            d = self.root / st
            if not d.is_dir():
                continue
            for sub in d.iterdir():
                if sub.name.startswith(".tmp-") and self._lock_free(st, sub.name[5:]):
                    freed.append((sub, _size(sub)))
                elif (
                    sub.name.startswith(".lock-")
                    and not (d / sub.name[6:]).exists()
                    and self._lock_free(st, sub.name[6:])
                ):
                    freed.append((sub, 0))
                elif sub.name.startswith(FOUND_PREFIX) and self._stale_marker(d, sub):
                    freed.append((sub, 0))
        return freed if dry_run else _remove(freed)

    def _gc_unreferenced(self, alive: list[Artifact], keep_days: float, dry_run: bool) -> list[tuple[Path, int]]:
        cutoff = _dt.datetime.now(_dt.UTC) - _dt.timedelta(days=keep_days)
        gone_all: list[tuple[Path, int]] = []

        def created(a: Artifact) -> _dt.datetime:
            try:
                return _dt.datetime.fromisoformat(str(a.manifest.get("created")))
            except ValueError:  # no readable creation time: never old enough to remove
                return _dt.datetime.max.replace(tzinfo=_dt.UTC)

        while True:
            referenced = {k for a in alive for k in a.manifest.get("parents", {}).values()}
            gone = [a for a in alive if a.key not in referenced and created(a) < cutoff]
            if not gone:
                break
            gone_all += [(a.path, _size(a.path)) for a in gone]
            gone_all += [(m, 0) for a in gone if (m := self._found_marker(a)).is_file() or m.is_symlink()]
            alive = [a for a in alive if a not in gone]
        return gone_all if dry_run else _remove(gone_all)


def _size(p: Path) -> int:
    if p.is_symlink():
        return 0
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file() and not f.is_symlink())


def _remove(items: list[tuple[Path, int]]) -> list[tuple[Path, int]]:
    """Remove each path (a link as a link); UserError naming those that could not be removed."""
    failed = []
    for p, _ in items:
        try:
            if p.is_symlink() or not p.is_dir():
                p.unlink(missing_ok=True)
            else:
                shutil.rmtree(p)
        except OSError as exc:
            failed.append(f"{p} ({exc.strerror})")
    if failed:
        raise UserError(f"gc could not remove {len(failed)} item(s): {', '.join(failed[:5])}")
    return items
