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
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zarr

from .errors import UserError
from .store import file_digest

EXCITATION_FORMAT = "harmonicff-excitation/1"
RECORDING_JSON = "recording.json"
EXCITATION_JSON = "excitation.json"
NAME = re.compile(r"signal_(\d+)\.csv$")

# unit -> (SI unit, factor to SI); a recording in a unit of the same SI unit is converted at import
UNITS = {
    "rad": ("rad", 1.0),
    "deg": ("rad", math.pi / 180),
    "mrad": ("rad", 1e-3),
    "m": ("m", 1.0),
    "mm": ("m", 1e-3),
    "um": ("m", 1e-6),
    "V": ("V", 1.0),
    "mV": ("V", 1e-3),
    "A": ("A", 1.0),
    "mA": ("A", 1e-3),
}


def to_si_factor(unit: str, want: str, what: str) -> float:
    """Factor that turns values in `unit` into the plant's `want` unit; UserError if they do not match."""
    if unit == want:
        return 1.0
    a, b = UNITS.get(unit), UNITS.get(want)
    if a is None or b is None or a[0] != b[0]:
        raise UserError(
            f"{what} is recorded in {unit!r} but the plant spec uses {want!r}: record in {want!r} or a unit "
            f"harmonicff converts to it ({sorted(k for k, v in UNITS.items() if b and v[0] == b[0])})"
        )
    return a[1] / b[1]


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
    p = folder / EXCITATION_JSON
    p.write_text(json.dumps(meta, indent=2))
    written.append(p)
    return written


def read_excitation(folder: Path) -> dict | None:
    p = folder / EXCITATION_JSON
    if not p.is_file():
        return None
    meta = json.loads(p.read_text())
    if meta.get("format") != EXCITATION_FORMAT:
        raise UserError(f"{p} is not a harmonicff excitation file (format {meta.get('format')!r})")
    return meta


def read_design(folder: Path) -> dict[str, np.ndarray] | None:
    p = folder / "design.csv"
    if not p.is_file():
        return None
    arr = np.genfromtxt(p, delimiter=",", names=True)
    return {name: np.atleast_1d(arr[name]) for name in arr.dtype.names}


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


def _read_csv(path: Path) -> np.ndarray:
    """Columns of a numeric CSV with a header; empty cells and 'nan' become NaN."""
    try:
        arr = np.genfromtxt(path, delimiter=",", names=True, dtype=np.float64, missing_values="", filling_values=np.nan)
    except ValueError as exc:
        raise UserError(f"{path}: not a numeric CSV with a header row ({exc})") from None
    return np.atleast_1d(arr)


def read_recordings(folder: Path, *, input_unit: str, output_unit: str) -> Recordings:
    """Read recording.json and the recordings (CSV folder or zarr), converted to the plant's units."""
    meta_path = folder / RECORDING_JSON
    if not meta_path.is_file():
        raise UserError(
            f"{folder} has no {RECORDING_JSON}: write one with the sample rate and units, e.g. "
            '{"sample_rate_hz": 1000, "input_unit": "V", "output_unit": "rad"}'
        )
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise UserError(f"{meta_path}: not valid JSON ({exc})") from None
    unknown = set(meta) - {"sample_rate_hz", "input_unit", "output_unit", "u_range", "y_range", "note"}
    if unknown:
        raise UserError(f"{meta_path}: unknown key(s) {sorted(unknown)}")
    rate = meta.get("sample_rate_hz")
    if not isinstance(rate, int | float) or not rate > 0 or not math.isfinite(rate):
        raise UserError(f"{meta_path}: sample_rate_hz must be a positive number, got {rate!r}")
    ku = to_si_factor(meta.get("input_unit", input_unit), input_unit, "u")
    ky = to_si_factor(meta.get("output_unit", output_unit), output_unit, "y")

    def rng(name, k):
        r = meta.get(name)
        if r is None:
            return None
        if len(r) != 2 or not r[0] < r[1]:
            raise UserError(f"{meta_path}: {name} must be [low, high] with low < high, got {r!r}")
        return (r[0] * k, r[1] * k)

    digests = {RECORDING_JSON: file_digest(meta_path)}
    ids, ts, us, ys = [], [], [], []
    csv_dir, zpath = folder / "recordings", folder / "recordings.zarr"
    if csv_dir.is_dir():
        files = sorted(p for p in csv_dir.iterdir() if NAME.search(p.name))
        if not files:
            raise UserError(f"{csv_dir} holds no signal_NNNNNN.csv files")
        for p in files:
            arr = _read_csv(p)
            names = arr.dtype.names or ()
            if "u" not in names or "y" not in names:
                raise UserError(f"{p}: needs columns u and y (and optionally t_s); found {list(names)}")
            ids.append(int(NAME.search(p.name).group(1)))
            ts.append(arr["t_s"].copy() if "t_s" in names else None)
            us.append(arr["u"] * ku)
            ys.append(arr["y"] * ky)
            digests[f"recordings/{p.name}"] = file_digest(p)
        source = f"{len(files)} CSV files in {csv_dir}"
    elif zpath.is_dir():
        g = zarr.open_group(str(zpath), mode="r")
        if "u" not in g or "y" not in g or g["u"].shape != g["y"].shape or g["u"].ndim != 2:
            raise UserError(f"{zpath}: needs arrays u and y of the same shape (signals, samples)")
        u, y = g["u"][:] * ku, g["y"][:] * ky
        t = g["t_s"][:] if "t_s" in g else None
        ids = list(range(u.shape[0]))
        ts, us, ys = [t] * len(ids), list(u), list(y)
        for p in sorted(zpath.rglob("*")):
            if p.is_file():
                digests[f"recordings.zarr/{p.relative_to(zpath).as_posix()}"] = file_digest(p)
        source = f"{len(ids)} rows of {zpath}"
    else:
        raise UserError(f"{folder} has neither recordings/ (CSV per signal) nor recordings.zarr")
    return Recordings(
        rate_hz=float(rate),
        ids=ids,
        t_s=ts,
        u=us,
        y=ys,
        u_range=rng("u_range", ku),
        y_range=rng("y_range", ky),
        units={"u": meta.get("input_unit", input_unit), "y": meta.get("output_unit", output_unit)},
        source=source,
        digests=digests,
    )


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


def write_recording_meta(folder: Path, rate_hz: float, input_unit: str, output_unit: str, u_range=None, y_range=None):
    """recording.json: the sample rate, the units, and the converter ranges when known."""
    meta = {"sample_rate_hz": rate_hz, "input_unit": input_unit, "output_unit": output_unit}
    if u_range is not None:
        meta["u_range"] = list(u_range)
    if y_range is not None:
        meta["y_range"] = list(y_range)
    (folder / RECORDING_JSON).write_text(json.dumps(meta, indent=2))
