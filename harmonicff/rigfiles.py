"""Files a test rig plays and records: the excitation export and the recording folder.

Excitation export (written by `harmonicff excite --export DIR`)::

    DIR/excitation.json    sample rate, period, settling time, periods to play and record, units, recipe
    DIR/design.csv         the design table: signal, combination, active/amplitude/phase per grid bin
    DIR/signals/signal_000000.csv   one period of u per signal: t_s,u   (format "csv")
    DIR/inputs.zarr        u (signals, samples) one period per row, t_s             (format "zarr")

Recording folder (read by `harmonicff import DIR`; it may be the same folder)::

    DIR/recording.json     {"sample_rate_hz": 1000.0, "input_unit": "V", "output_unit": "deg",
                            "u_range": [lo, hi], "y_range": [lo, hi]}   (ranges optional: the converter's)
    DIR/recordings/signal_000000.csv   columns t_s (optional), u, y; empty cell or nan = missing
    DIR/recordings.zarr    u, y (signals, samples) with NaN for missing, optional t_s (samples,)

t_s counts from the start of the excitation's first period (a missing t_s column means the recording
starts there, one row per sample). The number in a file name is the design row it recorded.
"""

from __future__ import annotations

import json
import math
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zarr

from .errors import UserError
from .store import file_digest
from .units import factor

EXCITATION_FORMAT = "harmonicff-excitation/1"
RECORDING_JSON = "recording.json"
EXCITATION_JSON = "excitation.json"
NAME = re.compile(r"signal_(\d+)\.csv")  # the whole file name (fullmatch)

MAX_RECORDING_BYTES = 256 * 2**20  # one signal's CSV; a larger "recording" is not one
MAX_JSON_BYTES = 64 * 2**20


def regular_file(path: Path, folder: Path, max_bytes: int = MAX_RECORDING_BYTES) -> Path:
    """`path` if it is a regular file inside `folder` (a link only to a file inside it) of at most
    `max_bytes`; UserError otherwise. A recording folder is data: no link is followed out of it, and no
    device, pipe, directory or file too large to be one recording is read."""
    try:
        real = path.resolve(strict=True)
        inside = real.is_relative_to(folder.resolve(strict=True))
    except (OSError, RuntimeError):  # a dangling link or a link loop
        raise UserError(f"{path}: a broken or looping link, not a file: remove it from the folder") from None
    if not inside:
        raise UserError(f"{path}: a link to {real}, outside {folder}: harmonicff reads only files inside the folder")
    if not real.is_file():
        raise UserError(f"{path}: not a regular file (a directory, device or pipe): remove it from the folder")
    if real.stat().st_size > max_bytes:
        raise UserError(f"{path}: larger than {max_bytes >> 20} MiB: not a file harmonicff reads")
    return path


def write_text_in(folder: Path, name: str, text: str) -> Path:
    """Write `text` (UTF-8) as the file `name` in `folder`, a folder a rig or its user writes in too: into a
    new file there first, then renamed over `name`, so a link standing at `name` is replaced, never written
    through (a planted played_by.json -> ~/.bashrc leaves ~/.bashrc as it was), and a kill leaves the old
    file or the new one, never half of one."""
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / name
    tmp = folder / f".{name}.{os.getpid()}.tmp"
    if tmp.is_symlink() or tmp.exists():  # one a killed run of this pid left
        tmp.unlink()
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o644)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return target


def read_json_object(path: Path, what: str) -> dict:
    """A JSON object from a user's file; UserError for anything else (list, non-UTF-8, truncated, huge)."""
    regular_file(path, path.parent, MAX_JSON_BYTES)
    try:
        meta = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise UserError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except ValueError as exc:
        raise UserError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise UserError(f"{path}: must be a JSON object {{...}} ({what}), got a {type(meta).__name__}")
    return meta


# -------------------------------------------------------------------------------------- excitation
def write_excitation(
    folder: Path,
    *,
    meta: dict,
    design_table: dict[str, np.ndarray],
    u_period: np.ndarray,
    rate_hz: float,
    fmt: str,
) -> list[Path]:
    """Write the excitation files; returns the paths written. `u_period` is (signals, samples)."""
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    n = u_period.shape[1]
    t = np.arange(n) / rate_hz
    cols = list(design_table)
    table = np.column_stack([design_table[c] for c in cols])
    p = folder / "design.csv"
    fmts = [
        "%d" if np.issubdtype(design_table[c].dtype, np.integer) or design_table[c].dtype == bool else "%.17g"
        for c in cols
    ]
    np.savetxt(p, table, delimiter=",", header=",".join(cols), comments="", fmt=fmts)
    written.append(p)
    if fmt == "csv":
        sig = folder / "signals"
        sig.mkdir(exist_ok=True)
        for i, row in enumerate(u_period):
            p = sig / f"signal_{i:06d}.csv"
            np.savetxt(p, np.column_stack([t, row]), delimiter=",", header="t_s,u", comments="", fmt="%.17g")
            written.append(p)
    elif fmt == "zarr":
        g = zarr.open_group(str(folder / "inputs.zarr"), mode="w")
        a = g.create_array("u", shape=u_period.shape, dtype="float64", chunks=(min(4096, len(u_period)), n))
        a[:] = u_period
        a.attrs.update(unit=meta["input_unit"], note="one period per row; play it periodically")
        g.create_array("t_s", shape=(n,), dtype="float64")[:] = t
        written.append(folder / "inputs.zarr")
    else:
        raise UserError(f"unknown export format {fmt!r}: use csv or zarr")
    written.append(write_text_in(folder, EXCITATION_JSON, json.dumps(meta, indent=2)))
    return written


def read_excitation(folder: Path) -> dict | None:
    """excitation.json of a rig folder as a checked dict, or None if the folder has none."""
    p = folder / EXCITATION_JSON
    if not p.exists() and not p.is_symlink():
        return None
    meta = read_json_object(p, "excitation file")
    if meta.get("format") != EXCITATION_FORMAT:
        raise UserError(f"{p} is not a harmonicff excitation file (format {meta.get('format')!r:.40})")
    if not isinstance(meta.get("recipe"), dict):
        raise UserError(f"{p}: recipe must be a JSON object (the recipe excite wrote)")
    settle = meta.get("settle_s")
    if isinstance(settle, bool) or not isinstance(settle, int | float) or not (math.isfinite(settle) and settle >= 0):
        raise UserError(f"{p}: settle_s must be a finite number >= 0 [s], got {settle!r:.40}")
    return meta


def read_design(folder: Path) -> dict[str, np.ndarray] | None:
    """design.csv of a rig folder as columns of numbers, or None if the folder has none."""
    p = folder / "design.csv"
    if not p.exists() and not p.is_symlink():
        return None
    cols = read_numeric_csv(regular_file(p, folder), allow_missing=False)
    if "signal" not in cols or "combination" not in cols:
        raise UserError(f"{p}: needs columns signal and combination (the table excite writes); found {list(cols)}")
    return cols


def design_digest(folder: Path) -> str | None:
    """sha256 of the folder's design.csv (None without one): import writes its table into the artifact and
    checks the recorded input against it, so it is part of the key. (excitation.json is not hashed whole:
    it records when it was written; import keys the settling time it reads from it.)"""
    p = folder / "design.csv"
    if not (p.exists() or p.is_symlink()):
        return None
    return file_digest(regular_file(p, folder))


# -------------------------------------------------------------------------------------- recordings
@dataclass
class Recordings:
    """Raw recordings in the plant's units: per signal its lattice-free times (or None), u and y."""

    rate_hz: float
    ids: list[int]
    t_s: list[np.ndarray | None]
    u: list[np.ndarray]
    y: list[np.ndarray]
    u_range: tuple[float, float] | None
    y_range: tuple[float, float] | None
    units: dict
    source: str
    digests: dict[str, str] = field(default_factory=dict)
    ignored: list[str] = field(default_factory=list)  # files in recordings/ not named signal_NNNNNN.csv
    settled_by_rig: bool = False  # the rig judged settling itself: t_s counts from there
    unsettled: list[int] = field(default_factory=list)  # signal ids the rig says did not settle in time


def read_numeric_csv(path: Path, *, allow_missing: bool) -> dict[str, np.ndarray]:
    """Columns of a numeric CSV with a header row, by name.

    An empty cell or "nan" is a missing sample (NaN) when `allow_missing`; text, "inf", a short row or
    an empty table is invalid data and refused naming the row and column, never read as a gap.
    """
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise UserError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    lines = text.splitlines()
    if not lines or not lines[0].strip():
        raise UserError(f"{path}: empty: a header row (e.g. t_s,u,y) and one row per sample are needed")
    names = [c.strip() for c in lines[0].split(",")]
    if len(set(names)) != len(names) or not all(names):
        raise UserError(f"{path}: header {lines[0][:80]!r} has empty or repeated column names")
    rows = [ln for ln in lines[1:] if ln.strip()]
    if not rows:
        raise UserError(f"{path}: has a header but no samples")
    data = np.empty((len(rows), len(names)))
    for r, ln in enumerate(rows):
        cells = ln.split(",")
        if len(cells) != len(names):
            raise UserError(f"{path}: row {r + 2} has {len(cells)} cells, the header {len(names)}")
        for c, cell in enumerate(cells):
            cell = cell.strip()
            if cell == "" or cell.lower() == "nan":
                if not allow_missing:
                    raise UserError(f"{path}: row {r + 2}, column {names[c]}: a value is required")
                data[r, c] = np.nan
                continue
            try:
                v = float(cell)
            except ValueError:
                raise UserError(
                    f"{path}: row {r + 2}, column {names[c]}: {cell[:30]!r} is not a number (invalid data, "
                    f"not a gap: leave the cell empty for a missing sample)"
                ) from None
            if not math.isfinite(v):
                raise UserError(f"{path}: row {r + 2}, column {names[c]}: {cell!r} is not a finite number")
            data[r, c] = v
    return {n: data[:, i] for i, n in enumerate(names)}


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    """A recording CSV: the fast path for plain numbers, the checking reader for anything else."""
    try:
        with open(path, "rb") as fh:
            head = fh.readline().decode("utf-8")
            with warnings.catch_warnings():  # an empty table is refused below, by the checking reader
                warnings.simplefilter("ignore", UserWarning)
                arr = np.loadtxt(fh, delimiter=",", ndmin=2)
        names = [c.strip() for c in head.split(",")]
        if arr.shape[0] and arr.shape[1] == len(names) and len(set(names)) == len(names) and np.isfinite(arr).all():
            return {n: arr[:, i] for i, n in enumerate(names)}
    except (ValueError, UnicodeDecodeError):
        pass
    return read_numeric_csv(path, allow_missing=True)


def _range(meta: dict, name: str, k: float, where: Path):
    r = meta.get(name)
    if r is None:
        return None
    ok = isinstance(r, list) and len(r) == 2 and all(not isinstance(x, bool) and isinstance(x, int | float) for x in r)
    if not ok or not all(map(math.isfinite, r)) or not r[0] < r[1]:
        raise UserError(f"{where}: {name} must be [low, high], two finite numbers with low < high, got {r!r:.60}")
    return (r[0] * k, r[1] * k)


def read_recordings(folder: Path, *, input_unit: str, output_unit: str) -> Recordings:
    """Read recording.json and the recordings (CSV folder or zarr), converted to the plant's units."""
    meta_path = folder / RECORDING_JSON
    if not meta_path.exists() and not meta_path.is_symlink():
        raise UserError(
            f"{folder} has no {RECORDING_JSON}: write one with the sample rate and units, e.g. "
            '{"sample_rate_hz": 1000, "input_unit": "V", "output_unit": "rad"}'
        )
    meta = read_json_object(meta_path, "recording description")
    unknown = set(meta) - {
        "sample_rate_hz",
        "input_unit",
        "output_unit",
        "u_range",
        "y_range",
        "note",
        "settled_by_rig",
        "unsettled",
    }
    if unknown:
        raise UserError(f"{meta_path}: unknown key(s) {sorted(unknown)}")
    rate = meta.get("sample_rate_hz")
    if isinstance(rate, bool) or not isinstance(rate, int | float) or not rate > 0 or not math.isfinite(rate):
        raise UserError(f"{meta_path}: sample_rate_hz must be a positive number, got {rate!r:.40}")
    ku = factor(meta.get("input_unit", input_unit), input_unit, f"{meta_path}: input_unit")
    ky = factor(meta.get("output_unit", output_unit), output_unit, f"{meta_path}: output_unit")
    u_range, y_range = _range(meta, "u_range", ku, meta_path), _range(meta, "y_range", ky, meta_path)
    settled_by_rig = meta.get("settled_by_rig", False)
    if not isinstance(settled_by_rig, bool):
        raise UserError(f"{meta_path}: settled_by_rig must be true or false, got {settled_by_rig!r:.40}")

    digests = {RECORDING_JSON: file_digest(meta_path)}
    ids, ts, us, ys = [], [], [], []
    csv_dir, zpath = folder / "recordings", folder / "recordings.zarr"
    ignored: list[str] = []
    if csv_dir.is_dir() and not csv_dir.is_symlink():
        entries = sorted(csv_dir.iterdir())
        files = [p for p in entries if NAME.fullmatch(p.name)]
        ignored = [p.name for p in entries if not NAME.fullmatch(p.name)]
        if not files:
            raise UserError(f"{csv_dir} holds no signal_NNNNNN.csv files")
        seen: dict[int, str] = {}
        for p in files:
            i = int(NAME.fullmatch(p.name).group(1))
            if i in seen:
                raise UserError(f"{csv_dir}: {seen[i]} and {p.name} both record signal {i}: keep one")
            seen[i] = p.name
            arr = _read_csv(regular_file(p, folder))
            if "u" not in arr or "y" not in arr or set(arr) - {"t_s", "u", "y"}:
                raise UserError(f"{p}: needs columns u and y (and optionally t_s), nothing else; found {list(arr)}")
            ids.append(i)
            ts.append(arr["t_s"].copy() if "t_s" in arr else None)
            if ts[-1] is not None and not np.isfinite(ts[-1]).all():
                raise UserError(f"{p}: t_s has an empty cell: every row needs its time stamp (or drop the column)")
            us.append(arr["u"] * ku)
            ys.append(arr["y"] * ky)
            digests[f"recordings/{p.name}"] = file_digest(p)
        source = f"{len(files)} CSV files in {csv_dir}"
    elif zpath.is_dir() and not zpath.is_symlink():
        u, y, t = _read_zarr(zpath)
        u, y = u * ku, y * ky
        ids = list(range(u.shape[0]))
        ts, us, ys = [t] * len(ids), list(u), list(y)
        for p in sorted(zpath.rglob("*")):
            if p.is_file():
                digests[f"recordings.zarr/{p.relative_to(zpath).as_posix()}"] = file_digest(p)
        source = f"{len(ids)} rows of {zpath}"
    else:
        raise UserError(f"{folder} has neither recordings/ (CSV per signal) nor recordings.zarr")
    unsettled = _unsettled(meta.get("unsettled", []), ids, meta_path)
    return Recordings(
        rate_hz=float(rate),
        ids=ids,
        t_s=ts,
        u=us,
        y=ys,
        u_range=u_range,
        y_range=y_range,
        units={"u": meta.get("input_unit", input_unit), "y": meta.get("output_unit", output_unit)},
        source=source,
        digests=digests,
        ignored=ignored,
        settled_by_rig=settled_by_rig,
        unsettled=unsettled,
    )


def _unsettled(value, ids: list[int], where: Path) -> list[int]:
    """recording.json's `unsettled`: the ids of recorded signals, each once, that the rig played to its
    allowance without judging them settled."""
    ok = isinstance(value, list) and all(isinstance(i, int) and not isinstance(i, bool) for i in value)
    if not ok:
        raise UserError(f"{where}: unsettled must be a list of signal ids (whole numbers), got {value!r:.60}")
    if len(set(value)) != len(value):
        raise UserError(f"{where}: unsettled names a signal twice: list each id once")
    missing = sorted(set(value) - set(ids))
    if missing:
        raise UserError(f"{where}: unsettled names signal(s) {missing[:5]} that have no recording")
    return sorted(value)


def _read_zarr(zpath: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """u, y (signals, samples) and t_s (samples,) or None from recordings.zarr; NaN = missing, inf refused."""
    for p in zpath.rglob("*"):
        if p.is_symlink() or not p.is_dir():
            regular_file(p, zpath, 1 << 62)  # chunks may be large: the arrays' shapes are checked below
    try:
        g = zarr.open_group(str(zpath), mode="r")
        arrays = {k: g[k] for k in ("u", "y", "t_s") if k in g}
    except Exception as exc:  # zarr raises many types for a malformed store
        raise UserError(f"{zpath}: not a readable zarr group ({type(exc).__name__}: {exc})") from None
    if "u" not in arrays or "y" not in arrays:
        raise UserError(f"{zpath}: needs arrays u and y (signals, samples)")
    for k, a in arrays.items():
        if not isinstance(a, zarr.Array) or a.dtype.kind not in "fiu":
            raise UserError(f"{zpath}/{k}: must be a numeric array, got {getattr(a, 'dtype', type(a).__name__)}")
    u, y = arrays["u"], arrays["y"]
    if u.ndim != 2 or u.shape != y.shape or 0 in u.shape:
        raise UserError(
            f"{zpath}: u and y must be non-empty arrays of one shape (signals, samples), got {u.shape}, {y.shape}"
        )
    t = arrays.get("t_s")
    if t is not None and (t.ndim != 1 or t.shape[0] != u.shape[1]):
        raise UserError(f"{zpath}/t_s: must have one time per sample ({u.shape[1]},), got {t.shape}")
    try:
        uv, yv = np.asarray(u[:], dtype=np.float64), np.asarray(y[:], dtype=np.float64)
        tv = np.asarray(t[:], dtype=np.float64) if t is not None else None
    except Exception as exc:
        raise UserError(f"{zpath}: cannot read the arrays ({type(exc).__name__}: {exc})") from None
    for k, v in (("u", uv), ("y", yv)):
        if np.isinf(v).any():
            raise UserError(f"{zpath}/{k}: holds inf, which is invalid data (NaN marks a missing sample)")
    if tv is not None and not np.isfinite(tv).all():
        raise UserError(f"{zpath}/t_s: holds NaN or inf: every sample needs its time stamp")
    return uv, yv, tv


def write_recordings(
    folder: Path,
    *,
    ids,
    t_s,
    u,
    y,
    rate_hz: float,
    input_unit: str,
    output_unit: str,
    u_range=None,
    y_range=None,
    fmt: str = "csv",
) -> None:
    """Write recordings in the import format (what a rig's logger, or the virtual rig, produces)."""
    folder.mkdir(parents=True, exist_ok=True)
    if fmt == "csv":
        d = folder / "recordings"
        d.mkdir(exist_ok=True)
        for i, t, uu, yy in zip(ids, t_s, u, y, strict=True):
            cols, head = ([t, uu, yy], "t_s,u,y") if t is not None else ([uu, yy], "u,y")
            np.savetxt(
                d / f"signal_{i:06d}.csv", np.column_stack(cols), delimiter=",", header=head, comments="", fmt="%.17g"
            )
    else:
        u, y = np.asarray(u), np.asarray(y)
        g = zarr.open_group(str(folder / "recordings.zarr"), mode="w")
        g.create_array("u", shape=u.shape, dtype="float64", chunks=(min(4096, len(u)), u.shape[1]))[:] = u
        g.create_array("y", shape=y.shape, dtype="float64", chunks=(min(4096, len(y)), y.shape[1]))[:] = y
        if t_s is not None and t_s[0] is not None:
            g.create_array("t_s", shape=(u.shape[1],), dtype="float64")[:] = np.asarray(t_s[0])
    write_recording_meta(folder, rate_hz, input_unit, output_unit, u_range, y_range)


def write_recording_meta(
    folder: Path,
    rate_hz: float,
    input_unit: str,
    output_unit: str,
    u_range=None,
    y_range=None,
    settled_by_rig: bool = False,
    unsettled: list[int] | None = None,
):
    """recording.json: the sample rate, the units, the converter ranges when known, whether the rig
    judged each signal's settling itself (then t_s counts from that moment, not from the signal's start),
    and the signals it played to its allowance without judging them settled (`unsettled`, their ids)."""
    meta = {"sample_rate_hz": rate_hz, "input_unit": input_unit, "output_unit": output_unit}
    if settled_by_rig:
        meta["settled_by_rig"] = True
    if unsettled:
        meta["unsettled"] = sorted(int(i) for i in unsettled)
    if u_range is not None:
        meta["u_range"] = list(u_range)
    if y_range is not None:
        meta["y_range"] = list(y_range)
    write_text_in(folder, RECORDING_JSON, json.dumps(meta, indent=2))
