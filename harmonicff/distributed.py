"""Simulation beyond one process: chunks as dask.distributed tasks writing their own zarr regions.

Each task integrates one chunk and writes its chunk-aligned rows of the one zarr artifact in the
store's temporary folder (which every worker must see: a shared filesystem on a cluster); the driver
records progress, then writes metadata, digests and renames. The result is byte-identical to a serial
run because each chunk is computed and encoded the same way wherever it runs.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable

from .errors import UserError


def _run_task(task: Callable[[int], None], i: int) -> int:
    import torch

    torch.set_num_threads(1)
    task(i)
    return i


DEFAULT_CONNECT_TIMEOUT_S = 10.0
MAX_CONNECT_TIMEOUT_S = 86_400.0  # a day: a longer wait for a scheduler to answer is a typo


def dask_chunk_runner(workers: int | None = None, scheduler: str | None = None, connect_timeout_s: float | None = None):
    """A chunk runner for run_simulate: a LocalCluster of `workers` processes, or an existing scheduler
    (given up on, with a UserError, after `connect_timeout_s` seconds without an answer; default
    `DEFAULT_CONNECT_TIMEOUT_S`, and only with a scheduler: there is nothing else to wait for)."""
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:  # pragma: no cover - depends on the environment
        raise UserError("--workers/--scheduler need dask.distributed: pip install 'harmonicff[dist]'") from None
    if workers is not None and scheduler:
        raise UserError("--workers starts a local cluster and --scheduler uses a running one: give one of them")
    if connect_timeout_s is not None and not scheduler:
        raise UserError(
            "--scheduler-timeout is how long to wait for --scheduler: give --scheduler too, or leave it out"
        )
    timeout = DEFAULT_CONNECT_TIMEOUT_S if connect_timeout_s is None else float(connect_timeout_s)
    if not (math.isfinite(timeout) and 0 < timeout <= MAX_CONNECT_TIMEOUT_S):
        raise UserError(
            f"--scheduler-timeout must be a number of seconds > 0 and at most {MAX_CONNECT_TIMEOUT_S:g} (a day), "
            f"got {connect_timeout_s}"
        )
    cores = os.cpu_count() or 1
    if workers is not None and not 1 <= workers <= cores:
        # each worker is a process with its own torch: more than the cores only slows the run and fills memory
        raise UserError(
            f"--workers must be from 1 to this machine's {cores} cores, got {workers}; for more machines "
            "start a dask scheduler and workers there and pass --scheduler ADDRESS"
        )

    remote = None
    if scheduler:  # connect now, before the stage writes anything: a wrong address is refused up front
        try:
            remote = Client(scheduler, timeout=f"{timeout}s")
        except OSError as exc:
            raise UserError(
                f"cannot reach dask scheduler {scheduler} within {timeout:g} s: {exc}; check the "
                "address (dask-scheduler prints it) or wait longer with --scheduler-timeout"
            ) from None
        except (ValueError, TypeError) as exc:  # dask's parse of the address: "missing port number", …
            raise UserError(
                f"--scheduler {scheduler!r} is not a scheduler address ({exc}): give tcp://HOST:PORT, as "
                "dask-scheduler prints it"
            ) from None

    def runner(pending: list[int], task: Callable[[int], None], on_done: Callable[[int], None]) -> None:
        cluster = None
        if remote is not None:
            client = remote
        else:
            cluster = LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None, host="127.0.0.1"
            )
            client = Client(cluster)
        try:
            futures = [client.submit(_run_task, task, i, pure=False) for i in pending]
            for fut in as_completed(futures):
                on_done(fut.result())
        finally:
            client.close()
            if cluster is not None:
                cluster.close()

    return runner
