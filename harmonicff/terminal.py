"""What the CLI draws on the terminal: the progress bar, the tables and the one-line stage summaries.

Tables and summaries read the typed metrics of `harmonicff.results`; nothing here computes a figure.
"""

from __future__ import annotations

import textwrap
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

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
from rich.text import Text

from .progress import ProgressSink
from .results import ValidateMetrics, calibration_line, metrics_of
from .store import Artifact

# No string printed is parsed as rich markup: messages carry names, paths and errors from users' files (a
# reference named "[/]x" was a MarkupError traceback). harmonicff's own styling goes through `labelled`.
err = Console(stderr=True, soft_wrap=True, markup=False)
out = Console(soft_wrap=True, markup=False)


def labelled(label: str, style: str, rest: str = "") -> Text:
    """`label` in `style` followed by `rest` as plain text (neither is read as markup)."""
    return Text.assemble((label, style), rest)


class RichProgress(ProgressSink):
    """Progress on stderr: items done, rate, ETA. On a terminal a live bar; elsewhere (a CI log, a pipe)
    plain lines, at the start, at least every `every_s` seconds from a heartbeat thread (so a long chunk
    cannot leave a log silent long enough to trip a no-output timeout) and at the end. `interrupted`
    says whether a Ctrl-C has come that Python may have dropped (see cli_app._on_sigint): the next report
    raises it again."""

    def __init__(
        self,
        quiet: bool = False,
        interrupted: Callable[[], bool] = lambda: False,
        console: Console | None = None,
        every_s: float = 20.0,
    ):
        self.quiet = quiet
        self.interrupted = interrupted
        self.console = console or err
        self.every_s = every_s
        self._p: Progress | None = None
        self._plain: _PlainProgress | None = None
        self._task = None
        self._t0 = 0.0
        self._unit = ""

    def start(self, total: int, label: str, unit: str = "traj") -> None:
        if self.quiet:
            return
        self.stop()  # a task still open ends where the next begins
        self._unit = unit
        self._t0 = time.perf_counter()
        if not self.console.is_terminal:
            self._plain = _PlainProgress(self.console, label, total, unit, self.every_s)
            return
        self._p = Progress(
            TextColumn("{task.description}", style="bold", markup=False),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[rate]}", markup=False),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            TextColumn("{task.fields[info]}", markup=False),
            console=self.console,
            transient=False,
        )
        self._p.start()
        self._task = self._p.add_task(label, total=total, rate="", info="")

    def advance(self, n: int = 1, **info) -> None:
        if self.interrupted():
            raise KeyboardInterrupt
        text = " ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in info.items())
        if self._plain is not None:
            self._plain.advance(n, text)
        if self._p is None:
            return
        self._p.advance(self._task, n)
        done = self._p.tasks[0].completed
        dt = max(time.perf_counter() - self._t0, 1e-9)
        self._p.update(self._task, rate=f"{done / dt:,.0f} {self._unit}/s", info=text)

    def stop(self) -> None:
        if self._p is not None:
            self._p.stop()
            self._p = None
        if self._plain is not None:
            self._plain.stop()
            self._plain = None

    def log(self, message: str) -> None:
        self.console.print(message, markup=False, style="yellow" if message.startswith("warning:") else None)


class _PlainProgress:
    """The progress lines of a non-terminal: `label: done/total unit (pct), rate, elapsed, ETA, info`."""

    def __init__(self, console: Console, label: str, total: int, unit: str, every_s: float):
        self.console, self.label, self.total, self.unit = console, label, total, unit
        self.done, self.info = 0, ""
        self.t0 = time.perf_counter()
        self._lock = threading.Lock()
        self._stopped = threading.Event()
        self._line("started")
        self._beat = threading.Thread(target=self._heartbeat, args=(every_s,), daemon=True)
        self._beat.start()

    def _heartbeat(self, every_s: float) -> None:
        while not self._stopped.wait(every_s):
            self._line()

    def advance(self, n: int, info: str) -> None:
        with self._lock:
            self.done += n
            self.info = info

    def stop(self) -> None:
        self._stopped.set()
        self._beat.join()
        self._line("done")

    def _line(self, state: str = "") -> None:
        with self._lock:
            done, info = self.done, self.info
        dt = time.perf_counter() - self.t0
        parts = [f"{self.label}: {done}/{self.total} {self.unit}"]
        if self.total:
            parts[0] += f" ({100 * done / self.total:.0f} %)"
        parts.append(f"{dt:.0f} s")
        if done and dt > 0:
            parts.append(f"{done / dt:,.0f} {self.unit}/s")
            if done < self.total:
                parts.append(f"ETA {(self.total - done) * dt / done:.0f} s")
        parts += [p for p in (info, state) if p]
        self.console.print(", ".join(parts), highlight=False, markup=False)


def made_from(art: Artifact) -> str:
    """ ", from <parent stage> <key16> (<plant>, <scale>)": what an artifact was made from, which a stage run
    without --from chose itself (the newest), so the line says which one it was; "" for no parent."""
    m = art.manifest
    source = ", ".join(f"{stage} {key[:16]}" for stage, key in sorted(m.get("parents", {}).items()))
    return f", from {source} ({m.get('plant', '')}, {m.get('scale', '') or 'no scale'})" if source else ""


def stage_line(command: str, res) -> None:
    """`<command> <key> (built|cache hit) <headline> in <s> s, from <parents>` on stderr, the key on stdout."""
    status = "cache hit" if res.cached else "built"
    err.print(
        labelled(
            command, "bold", f" {res.artifact.short} ({status}) {res.metrics.headline()} in {res.seconds:.1f} s"
        ).append(made_from(res.artifact)),
        highlight=False,
    )
    for line in recorded_warnings([res]):
        err.print(line, highlight=False, style="yellow")
    out.print(res.artifact.key, highlight=False)


def campaign_lines(res) -> None:
    """What a campaign made (prior, data, spectra), why it stopped, then its surrogate as a stage line."""
    for name, r in (("prior", res.prior), ("campaign", res.campaign), ("spectra", res.spectra)):
        if r is not None:
            err.print(labelled(name, "bold", f" {r.artifact.short} {r.metrics.headline()}"), highlight=False)
    if res.calibration is not None:
        text = " " + calibration_line(res.calibration, res.campaign.metrics.unit)
        err.print(labelled("calibration", "bold", text), highlight=False)
    err.print(f"campaign: {res.stopped}", highlight=False)
    stage_line("acquire (campaign surrogate)", res.surrogate)


@dataclass
class Rows:
    """A table as text: a rich table on a terminal; elsewhere (a CI log, a pipe) one record per row, its
    first cell as a title and each other cell on a line `  header: value`, wrapped at the console's
    width (80 columns in a log), so nothing is cut to fit."""

    header: tuple[str, ...]
    rows: list[tuple[str, ...]] = field(default_factory=list)

    def show(self, console: Console) -> None:
        if console.is_terminal:
            table = Table(*self.header)
            for r in self.rows:
                table.add_row(*r)
            console.print(table)
            return
        width = max(40, console.width)
        for r in self.rows:
            console.print(r[0], highlight=False, markup=False)
            for h, v in zip(self.header[1:], r[1:], strict=True):
                if v:
                    lines = textwrap.wrap(f"  {h}: {v}", width, subsequent_indent="    ", break_long_words=False)
                    console.print("\n".join(lines), highlight=False, markup=False)


def tracking_table(rows: list[tuple[ValidateMetrics, str]]) -> Rows:
    """validate's figures, one row per (metrics, artifact key)."""
    t = Rows(
        (
            "reference",
            "max |e|",
            "RMS e",
            "max |e| at input bins",
            "analytic c(v) max |e|",
            "components",
            "class time MSE",
            "artifact",
        )
    )
    for m, key in rows:
        u = m.unit
        vr = m.validation_references
        t.rows.append(
            (
                m.reference + (" (!)" if m.outside_training_class else ""),
                f"{m.max_abs_error:.4g} {u}",
                f"{m.rms_error:.4g} {u}",
                f"{m.max_error_at_input_bins:.4g} {u}",
                "" if m.analytic_max_abs_error is None else f"{m.analytic_max_abs_error:.4g} {u}",
                str(m.input_components),
                "" if vr is None else f"{vr.time_mse:.4g} {vr.unit}²",
                key[:16],
            )
        )
    return t


SMOKE_SCALES = {"quick"}  # the built-in recipes' scale that only shows the pipeline runs


def scale_note(scales: set[str]) -> str | None:
    """What to print under figures made at a smoke-test scale: they are not the method's accuracy."""
    smoke = sorted(scales & SMOKE_SCALES)
    if not smoke:
        return None
    return (
        f"note: the {smoke[0]} scale is a smoke test: a few hundred signals and a few epochs, so these "
        "errors show that the pipeline runs end to end, not how well harmonicff tracks; --scale laptop (or "
        "a campaign) gives the figures of the README"
    )


MEASURED_DATA = ("import", "campaign")  # lineage roots of recordings (a rig), not of simulation


def model_note(data_sources: set[str]) -> str | None:
    """What to print under validated figures of a generator trained on a rig's recordings: validate plays
    the recipe's plant model in simulation, which the rig may not follow."""
    if not data_sources & set(MEASURED_DATA):
        return None
    return (
        "note: these errors are of the recipe's plant model, simulated; the training data came from a rig, "
        "which may differ from the model: `harmonicff refine --rig` measures the tracking on the rig itself"
    )


def recorded_warnings(results) -> list[str]:
    """The warnings a stage recorded when it was built, for the results that are cache hits: the build
    printed them as it ran, a hit ran nothing, and a validate table's "(!)" (outside the training class)
    would otherwise stand unexplained."""
    lines = []
    for r in results:
        if r.cached:
            about = getattr(r.metrics, "reference", None)
            for w in getattr(r.metrics, "warnings", []):
                lines.append(
                    f"warning: {about + ': ' if about else ''}{w} (recorded by {r.artifact.stage} {r.artifact.short})"
                )
    return lines


def artifacts_table(arts: list[Artifact]) -> Rows:
    """`ls`: stage, key, plant, scale, creation time and each artifact's headline."""
    t = Rows(("stage", "key", "plant", "scale", "created", "summary"))
    for a in arts:
        t.rows.append(
            (a.stage, a.short, a.plant, a.manifest.get("scale", ""), a.manifest.get("created", "")[:19], summary_of(a))
        )
    return t


def summary_of(a: Artifact) -> str:
    """An artifact's headline from its typed metrics (a listed artifact's metrics passed verification as
    its stage's model: `store.shape_problems`)."""
    return metrics_of(a.stage, a.manifest.get("metrics", {})).headline()
