"""What a run needs before it starts: memory and disk estimated from the recipe, checked against the machine.

A run that cannot fit is refused with what it needs and what is there, before anything is written, so a
`--samples 1e12` never dies half-way with MemoryError and a temporary folder. Disk is estimated only
where the bytes are known in advance (excite's CSV text).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

from .errors import UserError

if TYPE_CHECKING:
    from .schemas import Network


def available_memory_bytes() -> int:
    """Physical memory not in use now [bytes] (MemAvailable on Linux), or total memory elsewhere."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 1 << 62


def design_memory(signals: int, features: int, bins: int) -> int:
    """Memory an excitation design of `signals` signals takes [bytes]: active, amplitude and phase per bin,
    and the packed features, twice while they are built."""
    return signals * (bins * 17 + features * 8 * 2 + 64)


def simulate_memory(signals: int, features: int, bins: int, recorded: int, pool: int, states: int) -> int:
    """Memory a simulate run needs [bytes], an upper bound: the design (active, amplitude, phase per bin;
    packed features, twice while they are built) for every signal, plus one pool's state, stage and output
    tensors. Its disk is not estimated: zarr compresses, so an uncompressed bound would refuse runs that
    fit, and a disk that fills is caught as it happens (Store.guard_disk keeps the finished blocks)."""
    return design_memory(signals, features, bins) + pool * (states * 8 * 12 + recorded * 8 * 3 + features * 8)


def excite_needs(signals: int, features: int, bins: int, samples_per_period: int) -> tuple[int, int]:
    """(memory, disk) an excite export needs [bytes], upper bounds: the design and one period of u per
    signal in memory; the CSV text of (t, u) per sample, at most 50 characters a row, and design.csv."""
    memory = design_memory(signals, features, bins) + signals * samples_per_period * 8
    return memory, signals * (samples_per_period * 50 + bins * 80)


def mlp_weights(widths: list[int]) -> int:
    """Weights and biases of an MLP with these layer widths (input, hidden..., output) [-]."""
    return sum((a + 1) * b for a, b in zip(widths, widths[1:], strict=False))


def training_memory(
    widths: list[int], batch: int, rows: int, members: int = 1, through: list[int] = (), through_members: int = 1
) -> int:
    """Memory training an MLP with these layer widths (input, hidden..., output) needs [bytes], an upper
    bound: per member its weights, their gradients and Adam's two moments (float64); a minibatch's
    activations forward and backward through it and through a frozen network `through` behind it (G trains
    through F, an ensemble of `through_members`); and the training rows, inputs and targets, four copies
    while they are split and scaled."""
    params, frozen = mlp_weights(widths), through_members * mlp_weights(through)
    activations = min(batch, max(rows, 1)) * (sum(widths) + through_members * sum(through)) * 8 * 3
    return members * params * 8 * 4 + frozen * 8 + activations + rows * (widths[0] + widths[-1]) * 8 * 4


def require_training_fits(
    net: Network, features: int, rows: int, what: str, members: int | None = None, through: Network | None = None
) -> None:
    """UserError (before a weight is allocated) if training `net` (a `schemas.Network`: features in and
    out, `members` networks, default its own) on `rows` rows, through the frozen network `through` if
    given (G through F), cannot fit in the free memory: the OS kills a process that outgrows it without a
    word, and numpy's MemoryError names no setting."""
    members = net.members if members is None else members
    widths = [features, *net.hidden, features]
    behind = [] if through is None else [features, *through.hidden, features]
    memory = training_memory(
        widths, net.batch_size, rows, members, behind, 1 if through is None else through.members
    )  # fmt: skip
    require_resources(
        memory,
        None,
        Path("."),
        f"training {what} ({members} x {mlp_weights(widths):,} weights on {rows:,} rows, minibatch {net.batch_size:,})",
        fix="lower the network's hidden widths, its batch_size or the rows it trains on",
    )


LOGGED_SAMPLE_BYTES = 16  # u and y, float64, per logged sample


def campaign_round_memory(signals: int, features: int, bins: int, samples_per_period: int, periods: int) -> int:
    """Memory one campaign round needs [bytes], an upper bound: its export (`excite_needs`' memory) and
    the u and y it reads back, `periods` logged periods per signal."""
    export, _ = excite_needs(signals, features, bins, samples_per_period)
    return export + signals * samples_per_period * periods * LOGGED_SAMPLE_BYTES


def rig_log_needs(signals: int, samples_per_signal: float, block: int) -> tuple[int, int]:
    """(memory, disk) the virtual rig's log needs [bytes], an order of magnitude: u, y, the noise and the
    model's run for a block of `block` signals held at once, and u and y of every signal on disk."""
    per_signal = samples_per_signal * LOGGED_SAMPLE_BYTES
    return int(block * per_signal * 3), int(signals * per_signal)


def require_resources(
    memory: int, disk: int | None, where: Path, what: str, fix: str = "lower the number of signals (--samples)"
) -> None:
    """UserError naming both figures if `memory` exceeds the free memory or `disk` (if given) the free
    disk at `where`; `fix` says what the user lowers."""
    free_mem = available_memory_bytes()
    if memory > free_mem:
        raise UserError(
            f"{what} needs about {memory / 1e9:.3g} GB of memory and {free_mem / 1e9:.3g} GB is free: {fix} "
            f"or run on a larger machine; nothing was written"
        )
    if disk is None:
        return
    probe = Path(where)
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free_disk = shutil.disk_usage(probe).free
    if disk > free_disk:
        raise UserError(
            f"{what} writes up to {disk / 1e9:.3g} GB and the disk holding {where} has {free_disk / 1e9:.3g} GB "
            f"free: free space, write elsewhere, or {fix}; nothing was written"
        )


def _cpu_times() -> tuple[int, int] | None:
    """(idle, total) jiffies of all cores from /proc/stat; None where there is none (not Linux)."""
    try:
        with open("/proc/stat") as fh:
            fields = [int(x) for x in fh.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    return fields[3] + (fields[4] if len(fields) > 4 else 0), sum(fields[:8])


def free_cores(sample_s: float = 0.15) -> int:
    """Cores no other process is using now: the machine's cores times its idle share over `sample_s`
    seconds, at least 1. Where it cannot be measured, every core (os.cpu_count)."""
    import time

    n = os.cpu_count() or 1
    a = _cpu_times()
    if a is None or n == 1:
        return n
    time.sleep(sample_s)
    b = _cpu_times()
    if b is None or b[1] <= a[1]:
        return n
    idle_share = (b[0] - a[0]) / (b[1] - a[1])
    return max(1, min(n, round(idle_share * n)))
