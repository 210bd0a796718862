"""Creating the zarr arrays of an artifact: named dimensions, zero fill, attributes."""

from __future__ import annotations

import zarr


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
