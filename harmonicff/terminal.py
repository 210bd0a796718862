"""What the CLI draws on the terminal: the progress bar, the tables and the one-line stage summaries.

Tables and summaries read the typed metrics of `harmonicff.results`; nothing here computes a figure.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from .progress import ProgressSink
from .results import ValidateMetrics, metrics_of
from .store import Artifact

err = Console(stderr=True, soft_wrap=True)
out = Console(soft_wrap=True)


class RichProgress(ProgressSink):
    """Progress bar on stderr: items done, rate, ETA. `interrupted` says whether a Ctrl-C has come that
    Python may have dropped (see cli._on_sigint): the next report raises it again."""

    def __init__(self, quiet: bool = False, interrupted: Callable[[], bool] = lambda: False):
        self.quiet = quiet
        self.interrupted = interrupted
        self._p: Progress | None = None
        self._task = None
        self._t0 = 0.0
        self._unit = ""

    def start(self, total: int, label: str, unit: str = "traj") -> None:
        if self.quiet:
            return
        self._p = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[rate]}"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            TextColumn("{task.fields[info]}"),
            console=err,
            transient=False,
        )
        self._p.start()
        self._task = self._p.add_task(label, total=total, rate="", info="")
        self._unit = unit
        self._t0 = time.perf_counter()

    def advance(self, n: int = 1, **info) -> None:
        if self.interrupted():
            raise KeyboardInterrupt
        if self._p is None:
            return
        self._p.advance(self._task, n)
        done = self._p.tasks[0].completed
        dt = max(time.perf_counter() - self._t0, 1e-9)
        text = " ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in info.items())
        self._p.update(self._task, rate=f"{done / dt:,.0f} {self._unit}/s", info=text)

    def stop(self) -> None:
        if self._p is not None:
            self._p.stop()
            self._p = None

    def log(self, message: str) -> None:
        err.print(message)


def stage_line(command: str, res) -> None:
    """`<command> <key> (built|cache hit) <headline> in <s> s` on stderr, and the full key on stdout."""
    status = "cache hit" if res.cached else "built"
    err.print(
        f"[bold]{command}[/] {res.artifact.short} ({status}) {res.metrics.headline()} in {res.seconds:.1f} s",
        highlight=False,
    )
    out.print(res.artifact.key, highlight=False)


def campaign_lines(res) -> None:
    """What a campaign made (prior, data, spectra), why it stopped, then its surrogate as a stage line."""
    for name, r in (("prior", res.prior), ("campaign", res.campaign), ("spectra", res.spectra)):
        if r is not None:
            err.print(f"[bold]{name}[/] {r.artifact.short} {r.metrics.headline()}", highlight=False)
    err.print(f"campaign: {res.stopped}", highlight=False)
    stage_line("acquire (campaign surrogate)", res.surrogate)


def tracking_table(rows: list[tuple[ValidateMetrics, str]]) -> Table:
    """validate's figures, one row per (metrics, artifact key)."""
    t = Table(
        "reference",
        "max |e|",
        "RMS e",
        "max |e| at input bins",
        "analytic c(v) max |e|",
        "components",
        "class time MSE",
        "artifact",
    )
    for m, key in rows:
        u = m.unit
        vr = m.validation_references
        t.add_row(
            m.reference + (" (!)" if m.outside_training_class else ""),
            f"{m.max_abs_error:.4g} {u}",
            f"{m.rms_error:.4g} {u}",
            f"{m.max_error_at_input_bins:.4g} {u}",
            "" if m.analytic_max_abs_error is None else f"{m.analytic_max_abs_error:.4g} {u}",
            str(m.input_components),
            "" if vr is None else f"{vr.time_mse:.4g} {vr.unit}²",
            key[:16],
        )
    return t


def artifacts_table(arts: list[Artifact]) -> Table:
    """`ls`: stage, key, plant, scale, creation time and each artifact's headline."""
    t = Table("stage", "key", "plant", "scale", "created", "summary")
    for a in arts:
        try:
            summary = metrics_of(a.stage, a.manifest.get("metrics", {})).headline()
        except ValueError:  # metrics the stage's model does not read: show the first figures as they are
            m = a.manifest.get("metrics", {})
            summary = ", ".join(f"{k}={v}" for k, v in list(m.items())[:4])
        t.add_row(a.stage, a.short, a.plant, a.manifest.get("scale", ""), a.manifest.get("created", "")[:19], summary)
    return t
