"""Creating the zarr arrays of an artifact: named dimensions, zero fill, attributes, coordinates."""

from __future__ import annotations

import numpy as np
import zarr

# coordinate arrays derived from the grid (written by `label_coordinates`, never copied from a source)
DERIVED_COORDINATES = ("bin_frequency_hz", "harmonic_frequency_hz", "feature_harmonic", "feature_frequency_hz")


def zarr_array(
    group: zarr.Group,
    name: str,
    shape: tuple[int, ...],
    dtype: str,
    dims: tuple[str, ...],
    chunks: tuple[int, ...] | None = None,
    *,
    rows_per_chunk: int | None = None,
    **attrs,
) -> zarr.Array:
    """A new array in `group`, filled with 0, its dimensions named and `attrs` (unit, note) attached.

    Chunks are `chunks`, else `rows_per_chunk` rows of the whole remaining shape, else one chunk.
    """
    if chunks is None:
        chunks = (rows_per_chunk, *shape[1:]) if rows_per_chunk else shape
    a = group.create_array(name, shape=shape, dtype=dtype, chunks=chunks, dimension_names=dims, fill_value=0)
    a.attrs.update(attrs)
    return a


def _dims(a: zarr.Array) -> tuple[str, ...]:
    return tuple(a.metadata.dimension_names or ())


def label_coordinates(group: zarr.Group, f0_hz: float) -> None:
    """Give the group's dimensions their physical coordinates, so `xarray.open_zarr` labels the data.

    - ``time``: the array ``t_s`` [s] (already written by every stage that has a time axis);
    - ``bin`` (the grid's design columns): ``bins`` (harmonic index k) and ``bin_frequency_hz`` = k f0 [Hz];
    - ``harmonic`` (k = 0..H): ``harmonic_frequency_hz`` = k f0 [Hz];
    - ``feature`` (the packed spectrum [DC, Re c1, Im c1, ...]): ``feature_harmonic`` (k of each column)
      and ``feature_frequency_hz`` = k f0 [Hz].

    Each array along such a dimension names its coordinates in the CF ``coordinates`` attribute, which
    xarray decodes. Run after the arrays exist; running it again changes nothing.

    Parameters
    ----------
    group : an artifact's zarr group, arrays with named dimensions
    f0_hz : the grid's fundamental frequency [Hz]
    """
    arrays = {name: group[name] for name in group.array_keys()}
    sizes = {d: n for a in arrays.values() for d, n in zip(_dims(a), a.shape, strict=True)}
    coords: dict[str, list[str]] = {}
    if "t_s" in arrays and _dims(arrays["t_s"]) == ("time",):
        arrays["t_s"].attrs.setdefault("unit", "s")
        coords["time"] = ["t_s"]
    if "bins" in arrays and _dims(arrays["bins"]) == ("bin",):
        k = np.asarray(arrays["bins"][:], dtype=np.float64)
        _coordinate(group, "bin_frequency_hz", k * f0_hz, "bin", unit="Hz", note="k f0 of each design column")
        coords["bin"] = ["bins", "bin_frequency_hz"]
    if "harmonic" in sizes:  # every harmonic 0..H (the grid's bins may leave DC out)
        k = np.arange(sizes["harmonic"], dtype=np.float64)
        _coordinate(group, "harmonic_frequency_hz", k * f0_hz, "harmonic", unit="Hz", note="k f0, k = 0..H")
        coords["harmonic"] = ["harmonic_frequency_hz"]
    if "feature" in sizes:
        k = (np.arange(sizes["feature"]) + 1) // 2  # [DC, Re c1, Im c1, Re c2, ...] -> 0, 1, 1, 2, ...
        _coordinate(group, "feature_harmonic", k.astype(np.int64), "feature", note="harmonic index k of the column")
        _coordinate(group, "feature_frequency_hz", k * f0_hz, "feature", unit="Hz", note="k f0 of the column")
        coords["feature"] = ["feature_harmonic", "feature_frequency_hz"]
    named = {c for cs in coords.values() for c in cs}
    for name, a in arrays.items():
        own = [c for d in _dims(a) for c in coords.get(d, [])]
        if own and name not in named:
            a.attrs["coordinates"] = " ".join(own)


def _coordinate(group: zarr.Group, name: str, data: np.ndarray, dim: str, **attrs) -> None:
    if name in group:
        return
    a = group.create_array(name, shape=data.shape, dtype=data.dtype, chunks=data.shape, dimension_names=(dim,))
    a[:] = data
    a.attrs.update(attrs)
