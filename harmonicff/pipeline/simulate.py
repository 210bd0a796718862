"""simulate: excite the plant with the recipe's multisine design and record its periodic steady state.

Writes data.zarr with u(t), y(t), t, the design table, and per-trajectory convergence and fault flags.
Blocks of `solver.block_chunks` zarr chunks are integrated (each by one refilled pool of
`solver.chunk_size` trajectories) and written one by one into the artifact's temporary folder, with a
record of which chunks are done, so an interrupted run resumes where it stopped. Each trajectory's
numbers depend only on its block, so serial, resumed and dask runs give identical bytes.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from functools import partial

import numpy as np
import torch
import zarr

from .. import excitation as excitation_mod
from ..devices import require_device
from ..integrate import DTYPES
from ..periodic_input import MultisineInput
from ..plants import build_plant, require_simulator
from ..progress import ProgressSink, SilentProgress
from ..resources import require_resources, simulate_memory
from ..results import SimulateMetrics
from ..schemas import Recipe
from ..settling import SettleRule, settle
from ..spectral import synthesise
from ..store import Store
from ..zarrio import label_coordinates, zarr_array
from .common import holds_store, simulate_config
from .lifecycle import StageResult, StageSpec, run_stage

STAGE = "simulate"
DONE_FILE = "chunks_done.json"


def _create_arrays(path: str, recipe: Recipe, design, n_rec: int, plant) -> zarr.Group:
    s = design.size
    ch = min(recipe.solver.chunk_size, s)
    g = zarr.open_group(path, mode="w")
    nb = len(design.bins)

    arr = partial(zarr_array, g)

    arr("t_s", (n_rec,), "float64", ("time",), unit="s", note="time since the start of the recorded window")
    arr("u", (s, n_rec), "float64", ("sample", "time"), (ch, n_rec), unit=plant.input_unit)
    arr("y", (s, n_rec), "float64", ("sample", "time"), (ch, n_rec), unit=plant.output_unit)
    arr("bins", (nb,), "int64", ("bin",), note="harmonic index of each design column (0 = DC)")
    arr("active", (s, nb), "bool", ("sample", "bin"), (ch, nb))
    arr(
        "amplitude",
        (s, nb),
        "float64",
        ("sample", "bin"),
        (ch, nb),
        unit=plant.input_unit,
        note="sine amplitude; the DC column holds the DC value",
    )
    arr("phase", (s, nb), "float64", ("sample", "bin"), (ch, nb), unit="rad", note="A sin(k w0 t + phase)")
    arr("combination", (s,), "int64", ("sample",), (ch,))
    arr("converged", (s,), "bool", ("sample",), (ch,))
    arr("diverged", (s,), "bool", ("sample",), (ch,))
    arr("settle_periods", (s,), "int64", ("sample",), (ch,), note="periods run before the recorded window")
    if recipe.solver.presettle_factor > 1:
        arr(
            "presettle_periods",
            (s,),
            "int64",
            ("sample",),
            (ch,),
            note=f"periods run at {recipe.solver.presettle_factor} x dt_s before settle_periods at dt_s",
        )
        arr(
            "presettle_rejected",
            (s,),
            "bool",
            ("sample",),
            (ch,),
            note="coarse run diverged or ended on a plant fault; run again from rest at dt_s",
        )
    arr(
        "settle_change",
        (s,),
        "float64",
        ("sample",),
        (ch,),
        unit=plant.output_unit,
        note="max period-to-period change of y at the settling check",
    )
    for name in plant.fault_names:
        arr(f"fault_{name}", (s,), "int32", ("sample",), (ch,), unit="steps")
    return g


def simulate_needs(recipe: Recipe) -> int:
    """Memory simulating the recipe's excitation design needs [bytes], an upper bound (`simulate_memory`)."""
    sol = recipe.solver
    return simulate_memory(
        recipe.excitation.samples,
        recipe.grid.n_features,
        len(recipe.grid.bins),
        sol.record_periods * sol.record_samples_per_period,
        sol.chunk_size,
        16,  # states per trajectory: above the built-in plants'; the pool's share is small beside the design
    )


@holds_store
def run_simulate(
    recipe: Recipe,
    store: Store,
    *,
    scale: str = "",
    progress: ProgressSink | None = None,
    chunk_runner: Callable | None = None,
) -> StageResult:
    """Simulate the recipe's excitation design; a cache hit if the same artifact exists.

    `chunk_runner`, if given, is called as chunk_runner(pending_block_indices, task, on_done) and may run
    blocks elsewhere (dask): task(i) writes block i into the temporary artifact and is picklable;
    on_done(i) must be called on the driver as each block finishes. An interrupted build is resumed
    from its finished blocks by the next run of the same recipe.

    Returns
    -------
    StageResult : the simulate artifact, with `SimulateMetrics`
    """
    progress = progress or SilentProgress()
    require_simulator(recipe.plant, "simulate")
    require_device(recipe.solver.device)
    t0 = time.perf_counter()
    require_resources(simulate_needs(recipe), None, store.root, f"simulate of {recipe.excitation.samples:,} signals")
    spec = StageSpec(
        STAGE, simulate_config(recipe), {}, recipe.name, scale, recipe.model_dump(mode="json"), resumable=True
    )
    return run_stage(store, spec, lambda tmp: _simulate_into(tmp, recipe, progress, chunk_runner), t0)


def _simulate_into(tmp, recipe: Recipe, progress: ProgressSink, chunk_runner) -> SimulateMetrics:
    """Simulate every block not yet done in `tmp` (resuming an interrupted build), then finish the arrays."""
    plant = build_plant(recipe.plant)
    des = excitation_mod.design(recipe.grid, recipe.excitation)
    sol = recipe.solver
    n_rec = sol.record_periods * sol.record_samples_per_period
    zpath = str(tmp / "data.zarr")
    done_path = tmp / DONE_FILE
    done: set[int] = set()
    if done_path.is_file() and (tmp / "data.zarr").is_dir():
        done = set(json.loads(done_path.read_text())["done"])
        progress.log(f"resuming {STAGE} {tmp.name[5:]}: {len(done)} chunk(s) already done")
    else:
        g = _create_arrays(zpath, recipe, des, n_rec, plant)
        g["t_s"][:] = np.arange(n_rec) * recipe.grid.period_s / sol.record_samples_per_period
        g["bins"][:] = des.bins
        label_coordinates(g, recipe.grid.f0_hz)
    features = des.features(recipe.grid.harmonics)
    chunk = sol.chunk_size
    blocks = block_layout(des.size, chunk, sol.block_chunks)
    pending = [bi for bi, chunks in enumerate(blocks) if not set(chunks) <= done]
    progress.start(des.size, f"simulate {recipe.name}")
    progress.advance(sum(block_rows(blocks[bi], chunk, des.size) for bi in range(len(blocks)) if bi not in pending))
    task = partial(write_block, zpath, recipe, des, features, blocks)

    def on_done(bi: int) -> None:
        done.update(blocks[bi])
        _write_done(done_path, done)

    def on_remote_done(bi: int) -> None:
        on_done(bi)
        progress.advance(block_rows(blocks[bi], chunk, des.size))

    try:
        if chunk_runner is None:
            for bi in pending:
                task(bi, on_period=progress.advance)
                on_done(bi)
        else:
            chunk_runner(pending, task, on_remote_done)
    finally:
        progress.stop()
    done_path.unlink(missing_ok=True)
    g = zarr.open_group(zpath, mode="r+")
    metrics = _metrics(g, plant, recipe.grid.period_s)
    _finish_attrs(g, recipe, plant, des, metrics)
    return metrics


def _finish_attrs(g, recipe, plant, des, metrics) -> None:
    g.attrs.update(
        stage=STAGE,
        plant=recipe.plant.model_dump(mode="json"),
        grid=recipe.grid.model_dump(mode="json"),
        solver=recipe.solver.model_dump(mode="json"),
        input_unit=plant.input_unit,
        output_unit=plant.output_unit,
        display_unit=plant.display_unit,
        display_scale=plant.display_scale,
        combinations=[list(c) for c in des.combinations],
        metrics=metrics.model_dump(mode="json"),
    )


def block_layout(n_rows: int, chunk: int, block_chunks: int) -> list[list[int]]:
    """Chunk indices of each block (consecutive chunks, the last block possibly shorter)."""
    n_chunks = -(-n_rows // chunk)
    return [list(range(b, min(b + block_chunks, n_chunks))) for b in range(0, n_chunks, block_chunks)]


def block_rows(chunks: list[int], chunk: int, n_rows: int) -> int:
    """Rows (signals) in a block of zarr chunks."""
    return min((chunks[-1] + 1) * chunk, n_rows) - chunks[0] * chunk


def write_block(zpath: str, recipe: Recipe, des, features: np.ndarray, blocks, bi: int, on_period=None) -> None:
    """Integrate block bi of the design (a refilled pool over its rows) and write its whole zarr chunks."""
    sol = recipe.solver
    plant = build_plant(recipe.plant)
    lo = blocks[bi][0] * sol.chunk_size
    hi = min((blocks[bi][-1] + 1) * sol.chunk_size, des.size)
    dtype = DTYPES[sol.dtype]
    inp = MultisineInput(features[lo:hi], recipe.grid.harmonics, recipe.steps_per_period, dtype, sol.device)
    with torch.inference_mode():
        res = settle(plant, inp, SettleRule.from_solver(sol, recipe.steps_per_period), on_period=on_period)
    g = zarr.open_group(zpath, mode="r+")
    u = synthesise(features[lo:hi], recipe.grid.harmonics, sol.record_samples_per_period, sol.record_periods)
    g["u"][lo:hi] = u
    g["y"][lo:hi] = res.y
    g["active"][lo:hi] = des.active[lo:hi]
    g["amplitude"][lo:hi] = des.amplitude[lo:hi]
    g["phase"][lo:hi] = des.phase[lo:hi]
    g["combination"][lo:hi] = des.combination[lo:hi]
    g["converged"][lo:hi] = res.converged
    g["diverged"][lo:hi] = res.diverged
    g["settle_periods"][lo:hi] = res.settle_periods
    g["settle_change"][lo:hi] = np.nan_to_num(res.change, nan=np.inf)
    if sol.presettle_factor > 1:
        g["presettle_periods"][lo:hi] = res.presettle_periods
        g["presettle_rejected"][lo:hi] = res.presettle_rejected
    for name, counts in res.faults.items():
        g[f"fault_{name}"][lo:hi] = counts


def _write_done(path, done: set[int]) -> None:
    tmp = path.with_suffix(".part")
    tmp.write_text(json.dumps({"done": sorted(done)}))
    os.replace(tmp, path)


def _metrics(g: zarr.Group, plant, period_s: float) -> SimulateMetrics:
    conv = g["converged"][:]
    div = g["diverged"][:]
    settle = g["settle_periods"][:]
    m = {
        "signals": int(conv.size),
        "converged": int(conv.sum()),
        "not_converged": int((~conv & ~div).sum()),
        "diverged": int(div.sum()),
        "settle_periods_median": float(np.median(settle)),
        "settle_periods_max": int(settle.max()) if settle.size else 0,
    }
    m["settle_s_median"] = m["settle_periods_median"] * period_s
    if "presettle_periods" in g:
        pre = g["presettle_periods"][:]
        m["presettle_periods_median"] = float(np.median(pre))
        m["presettle_periods_max"] = int(pre.max()) if pre.size else 0
        m["presettle_rejected"] = int(g["presettle_rejected"][:].sum())
    for name in plant.fault_names:
        m[f"trajectories_with_{name}"] = int((g[f"fault_{name}"][:] > 0).sum())
    m["flagged"] = int((~conv | div).sum())
    return SimulateMetrics(**m)
