"""The `harmonicff` command line: one thin command per stage, plus run, ls, show, verify, schema, bench.

Every command parses its options, builds validated config and calls a library function. A UserError
(bad input, missing or corrupt artifact) prints its message on stderr and exits with code 2.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import time
from pathlib import Path
from typing import Annotated

import typer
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

from .errors import UserError
from .pipeline.common import Progress as ProgressSink
from .recipes import load_recipe
from .store import Store

app = typer.Typer(
    name="harmonicff",
    help="Data-driven steady-state feedforward design for unknown nonlinear plants.\n\n"
    "Example: harmonicff run --plant friction --scale quick",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
err = Console(stderr=True, soft_wrap=True)
out = Console(soft_wrap=True)

PlantOpt = Annotated[str | None, typer.Option("--plant", "-p", help="case study: friction or eha")]
RecipeOpt = Annotated[Path | None, typer.Option("--recipe", help="recipe TOML file (instead of --plant)")]
ScaleOpt = Annotated[str | None, typer.Option("--scale", "-s", help="recipe scale: quick, laptop, paper")]
StoreOpt = Annotated[Path | None, typer.Option("--store", help="artifact store folder [default: ./.harmonicff]")]
FromOpt = Annotated[str | None, typer.Option("--from", help="parent artifact key (prefix); default: newest")]
PlantRecipeOpt = Annotated[
    Path | None,
    typer.Option(
        "--recipe",
        help='the recipe file of a python plant (kind = "python"): harmonicff imports a plant\'s code only from '
        "a recipe you name, never from the store; its plant must equal the one the artifact was made for",
    ),
]
DeviceOpt = Annotated[str | None, typer.Option("--device", help="torch device: cpu or cuda")]


_interrupted = False  # set by the first Ctrl-C of this process


def _on_sigint(signum, frame) -> None:
    """Ctrl-C: raise KeyboardInterrupt now, and remember it. Python drops an exception raised while a
    finaliser (__del__, a weakref callback) runs, so a Ctrl-C that lands there would be lost and the run
    would go on to exit 0; the next progress report raises it again."""
    global _interrupted
    _interrupted = True
    raise KeyboardInterrupt


class RichProgress(ProgressSink):
    """Progress bar on stderr: items done, rate, ETA."""

    def __init__(self, quiet: bool = False):
        self.quiet = quiet or not err.is_terminal and False
        self._p: Progress | None = None
        self._task = None
        self._t0 = 0.0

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
        if _interrupted:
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


def _guard(fn):
    """Run a command body: UserError -> message + exit 2; Ctrl-C -> message + exit 130."""
    signal.signal(signal.SIGINT, _on_sigint)
    try:
        return fn()
    except UserError as exc:
        err.print(f"[bold red]error:[/] {exc}", highlight=False)
        raise typer.Exit(exc.exit_code) from None
    except KeyboardInterrupt:
        err.print("[bold yellow]interrupted:[/] finished chunks are kept; rerun the same command to resume")
        raise typer.Exit(130) from None


def _store(store: Path | None) -> Store:
    return Store(store)


def _recipe(plant: str | None, recipe: Path | None, scale: str | None, overrides: dict):
    if recipe is None and plant is None:
        raise UserError("name a case study with --plant friction|eha, or a recipe file with --recipe FILE")
    return load_recipe(str(recipe) if recipe else plant, scale, overrides)


def _summary(stage: str, res, extra: str = "") -> None:
    status = "cache hit" if res.cached else "built"
    err.print(f"[bold]{stage}[/] {res.artifact.short} ({status}) {extra} in {res.seconds:.1f} s", highlight=False)
    out.print(res.artifact.key, highlight=False)


# ---------------------------------------------------------------------------------------- stages
@app.command(epilog="Example: harmonicff simulate --plant eha --scale quick --samples 500")
def simulate(
    plant: PlantOpt = None,
    recipe: RecipeOpt = None,
    scale: ScaleOpt = None,
    samples: Annotated[int | None, typer.Option(help="number of signals (overrides the recipe)")] = None,
    seed: Annotated[int | None, typer.Option(help="design seed (overrides the recipe)")] = None,
    device: DeviceOpt = None,
    store: StoreOpt = None,
    workers: Annotated[int | None, typer.Option(help="run chunks on a local dask cluster of N workers")] = None,
    scheduler: Annotated[str | None, typer.Option(help="address of a dask.distributed scheduler")] = None,
    scheduler_timeout: Annotated[
        float, typer.Option(help="seconds to wait for the --scheduler before giving up", min=0.1)
    ] = 10.0,
    quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
):
    """Excite the plant with multisines and record its periodic steady state."""

    def body():
        ov: dict = {}
        if samples is not None:
            ov.setdefault("excitation", {})["samples"] = samples
        if seed is not None:
            ov.setdefault("excitation", {})["seed"] = seed
        if device is not None:
            ov.setdefault("solver", {})["device"] = device
        rec, sc = _recipe(plant, recipe, scale, ov)
        from .pipeline.simulate import run_simulate

        runner = None
        if workers or scheduler:
            from .distributed import dask_chunk_runner

            runner = dask_chunk_runner(workers=workers, scheduler=scheduler, connect_timeout_s=scheduler_timeout)
        res = run_simulate(rec, _store(store), scale=sc, progress=RichProgress(quiet), chunk_runner=runner)
        m = res.summary
        _summary("simulate", res, f"({rec.name}, {sc}) {m.get('signals')} signals, {m.get('flagged')} flagged")

    _guard(body)


@app.command(epilog="Example: harmonicff spectra --from 3fa2c1")
def spectra(
    from_: FromOpt = None,
    plant: PlantOpt = None,
    store: StoreOpt = None,
    quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
):
    """DFT over whole periods at the grid bins: U_hat, Y_hat per sample."""

    def body():
        from .pipeline.spectra import run_spectra

        res = run_spectra(_store(store), from_key=from_, plant=plant, progress=RichProgress(quiet))
        m = res.summary
        _summary("spectra", res, f"{m.get('usable')} usable / {m.get('samples')} samples")

    _guard(body)


SpecOpt = Annotated[
    Path | None, typer.Option("--plant-spec", help="recipe TOML describing the plant (or rig), grid and excitation")
]


@app.command(epilog="Example: harmonicff excite --plant-spec my_rig.toml --export rig_run/ --rate 1000")
def excite(
    export: Annotated[Path, typer.Option("--export", help="folder to write the signal files into")],
    plant_spec: SpecOpt = None,
    plant: PlantOpt = None,
    scale: ScaleOpt = None,
    rate: Annotated[float | None, typer.Option(help="the rig's sample rate [Hz]; default: the recipe's")] = None,
    fmt: Annotated[str, typer.Option("--format", help="csv (one file per signal) or zarr (one table)")] = "csv",
    samples: Annotated[int | None, typer.Option(help="number of signals (overrides the recipe)")] = None,
    force: Annotated[bool, typer.Option(help="overwrite a non-empty export folder")] = False,
):
    """Write the excitation design as signal files a test rig can play, with the settling time."""

    def body():
        ov = {"excitation": {"samples": samples}} if samples is not None else {}
        rec, sc = _recipe(plant, plant_spec, scale, ov)
        from .pipeline.excite import run_excite

        res = run_excite(rec, export, scale=sc, rate_hz=rate, fmt=fmt, force=force)
        err.print(
            f"[bold]excite[/] {res.signals} signals at {res.rate_hz:g} Hz ({res.samples_per_period} samples per "
            f"period) -> {res.folder}: play each for {res.play_periods} periods, record after "
            f"{res.settle_s:g} s settling",
            highlight=False,
        )
        out.print(str(res.folder), highlight=False)

    _guard(body)


@app.command("import", epilog="Example: harmonicff import rig_run/ && harmonicff spectra")
def import_(
    folder: Annotated[Path, typer.Argument(help="folder with recording.json and recordings/ (or recordings.zarr)")],
    plant_spec: SpecOpt = None,
    plant: PlantOpt = None,
    scale: ScaleOpt = None,
    periods: Annotated[int | None, typer.Option(help="whole periods analysed (the last ones of each record)")] = None,
    max_gap: Annotated[
        int | None, typer.Option(help="longest run of missing samples filled [samples]; default 1 % of a period")
    ] = None,
    store: StoreOpt = None,
    quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
):
    """Read measured u(t), y(t) into an artifact that spectra accepts like a simulate artifact."""

    def body():
        from .pipeline.importing import run_import

        rec = _recipe(plant, plant_spec, scale, {}) if (plant or plant_spec) else None
        res = run_import(
            folder,
            _store(store),
            recipe=rec[0] if rec else None,
            scale=rec[1] if rec else "",
            periods=periods,
            max_gap=max_gap,
            progress=RichProgress(quiet),
        )
        m = res.summary
        _summary("import", res, f"{m.get('usable')} usable / {m.get('signals')} recordings")

    _guard(body)


def _task_args(store, recipe: Path | None, ref, ref_file, from_, plant, quiet) -> dict:
    """The arguments validate and refine share: the store, the recipe a user names to authorise a python
    plant recorded in the store (None if not given), the reference, the parent and the progress sink."""
    return {
        "store": _store(store),
        "recipe": load_recipe(str(recipe))[0] if recipe is not None else None,
        "ref_name": ref,
        "ref_file": ref_file,
        "from_key": from_,
        "plant": plant,
        "progress": RichProgress(quiet),
    }


def _maybe_recipe(plant, recipe, scale):
    """A recipe only when the user names one; otherwise the stage takes its parent's recipe."""
    if recipe is None and scale is None:
        return None
    if plant is None and recipe is None:
        raise UserError("--scale needs --plant (or --recipe) to know which recipe to load")
    return _recipe(plant, recipe, scale, {})[0]


@app.command("fit-surrogate", epilog="Example: harmonicff fit-surrogate --plant friction")
def fit_surrogate(
    from_: FromOpt = None,
    plant: PlantOpt = None,
    recipe: RecipeOpt = None,
    scale: ScaleOpt = None,
    device: DeviceOpt = None,
    store: StoreOpt = None,
    quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
):
    """Train the surrogate F: U_hat -> Y_hat on a spectra artifact."""

    def body():
        from .pipeline.surrogate import run_fit_surrogate

        res = run_fit_surrogate(
            _store(store),
            from_key=from_,
            plant=plant,
            recipe=_maybe_recipe(plant, recipe, scale),
            progress=RichProgress(quiet),
            device=device or "cpu",
        )
        m = res.summary
        mse = ", ".join(f"{k}={v:.3g}" for k, v in m.items() if "mse" in k and v is not None)
        _summary("fit-surrogate", res, f"{mse}; {m.get('signals_used')} signals")

    _guard(body)


@app.command("fit-generator", epilog="Example: harmonicff fit-generator --plant eha")
def fit_generator(
    from_: FromOpt = None,
    plant: PlantOpt = None,
    recipe: RecipeOpt = None,
    scale: ScaleOpt = None,
    device: DeviceOpt = None,
    store: StoreOpt = None,
    quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
):
    """Train the generator G: Y_r -> U through the frozen surrogate, with its constraint layer."""

    def body():
        from .pipeline.generator import run_fit_generator

        res = run_fit_generator(
            _store(store),
            from_key=from_,
            plant=plant,
            recipe=_maybe_recipe(plant, recipe, scale),
            progress=RichProgress(quiet),
            device=device or "cpu",
        )
        m = res.summary
        mse = ", ".join(f"{k}={v:.3g}" for k, v in m.items() if "mse" in k)
        _summary("fit-generator", res, f"{mse}; {m.get('references')} references")

    _guard(body)


def _metrics_table(rows: list[dict]) -> Table:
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
    for m in rows:
        u = m["unit"]
        vr = m.get("validation_references") or {}
        cls = next((f"{v:.4g} {u}²" for k, v in vr.items() if k.startswith("time_mse")), "")
        an = f"{m['analytic_max_abs_error']:.4g} {u}" if "analytic_max_abs_error" in m else ""
        t.add_row(
            m["reference"] + (" (!)" if m.get("outside_training_class") else ""),
            f"{m['max_abs_error']:.4g} {u}",
            f"{m['rms_error']:.4g} {u}",
            f"{m['max_error_at_input_bins']:.4g} {u}",
            an,
            str(m["input_components"]),
            cls,
            m.get("key", "")[:16],
        )
    return t


@app.command(epilog="Example: harmonicff validate --ref square45mm --json")
def validate(
    ref: Annotated[str | None, typer.Option("--ref", help="named reference, e.g. sin10deg, square45mm")] = None,
    ref_file: Annotated[Path | None, typer.Option("--ref-file", help="reference TOML file")] = None,
    from_: FromOpt = None,
    plant: PlantOpt = None,
    recipe: PlantRecipeOpt = None,
    store: StoreOpt = None,
    json_: Annotated[bool, typer.Option("--json", help="print the metrics as JSON on stdout")] = False,
    quiet: Annotated[bool, typer.Option(help="no progress output")] = False,
):
    """Play G's input on the physics plant and report tracking after steady state."""

    def body():
        from .pipeline.validate import run_validate

        res = run_validate(**_task_args(store, recipe, ref, ref_file, from_, plant, quiet))
        m = dict(res.summary, key=res.artifact.key)
        if json_:
            out.print_json(json.dumps(m))
        else:
            err.print(_metrics_table([m]))
            err.print(f"report: {res.artifact.path / 'report.md'}", highlight=False)
        status = "cache hit" if res.cached else "built"
        err.print(f"[bold]validate[/] {res.artifact.short} ({status}) in {res.seconds:.1f} s", highlight=False)
        if not json_:
            out.print(res.artifact.key, highlight=False)

    _guard(body)


@app.command(epilog="Example: harmonicff run --plant friction --scale quick --ref sin10deg")
def run(
    plant: PlantOpt = None,
    recipe: RecipeOpt = None,
    scale: ScaleOpt = None,
    ref: Annotated[list[str] | None, typer.Option("--ref", help="references to validate (default: all named)")] = None,
    samples: Annotated[int | None, typer.Option(help="number of signals (overrides the recipe)")] = None,
    device: DeviceOpt = None,
    store: StoreOpt = None,
    quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
):
    """Chain every stage (cache hits where nothing changed) and print the validation metrics."""

    def body():
        from .pipeline.run import run_all

        ov: dict = {}
        if samples is not None:
            ov["excitation"] = {"samples": samples}
        if device is not None:
            ov["solver"] = {"device": device}
        rec, sc = _recipe(plant, recipe, scale, ov)
        results = run_all(
            rec,
            _store(store),
            scale=sc,
            refs=ref,
            progress=RichProgress(quiet),
            device=device or "cpu",
            on_stage=lambda name, r: _summary(name, r),
        )
        out.print(_metrics_table([dict(r.summary, key=r.artifact.key) for r in results]))

    _guard(body)


@app.command(epilog="Example: harmonicff refine --plant eha --ref twoharm --trials 5 --plant-param P_s=8e6")
def refine(
    ref: Annotated[str | None, typer.Option("--ref", help="named reference")] = None,
    ref_file: Annotated[Path | None, typer.Option("--ref-file", help="reference TOML file")] = None,
    trials: Annotated[int, typer.Option(help="plant trials after the first")] = 5,
    damping: Annotated[float, typer.Option(help="Levenberg-Marquardt damping (relative)")] = 1e-3,
    plant_param: Annotated[
        list[str] | None, typer.Option(help="NAME=VALUE: the plant played differs from the recipe's (repeatable)")
    ] = None,
    from_: FromOpt = None,
    plant: PlantOpt = None,
    recipe: PlantRecipeOpt = None,
    store: StoreOpt = None,
    json_: Annotated[bool, typer.Option("--json", help="print the metrics as JSON on stdout")] = False,
    quiet: Annotated[bool, typer.Option(help="no progress output")] = False,
):
    """Iterative learning on the plant: correct the input with the surrogate's Jacobian, trial by trial."""

    def body():
        from .pipeline.refine import run_refine

        ov = {}
        for item in plant_param or []:
            name, sep, val = item.partition("=")
            try:
                ov[name.strip()] = float(val)
            except ValueError:
                raise UserError(f"--plant-param {item!r}: give NAME=NUMBER, e.g. P_s=8e6") from None
            if not sep or not math.isfinite(ov[name.strip()]):
                raise UserError(f"--plant-param {item!r}: give NAME=NUMBER with a finite number")
        res = run_refine(
            **_task_args(store, recipe, ref, ref_file, from_, plant, quiet),
            trials=trials,
            damping=damping,
            plant_overrides=ov,
        )
        m = res.summary
        if json_:
            out.print_json(json.dumps(dict(m, key=res.artifact.key)))
        else:
            u = m["unit"]
            err.print(
                f"refine {m['reference']}: max |e| {m['initial_max_abs_error']:.4g} -> {m['max_abs_error']:.4g} {u}, "
                f"at the input bins {m['initial_max_error_at_input_bins']:.4g} -> {m['max_error_at_input_bins']:.4g} "
                f"{u} in {m['trials']} trials",
                highlight=False,
            )
        status = "cache hit" if res.cached else "built"
        err.print(f"[bold]refine[/] {res.artifact.short} ({status}) in {res.seconds:.1f} s", highlight=False)
        if not json_:
            out.print(res.artifact.key, highlight=False)

    _guard(body)


@app.command(epilog="Example: harmonicff export --plant friction --ref sin10deg --rate 1000 --out ff/sin10deg.csv")
def export(
    out_file: Annotated[Path, typer.Option("--out", help="waveform CSV path (a .h C header is written beside it)")],
    rate: Annotated[float, typer.Option("--rate", help="sample rate of the waveform [Hz]")] = 1000.0,
    ref: Annotated[str | None, typer.Option("--ref", help="named reference")] = None,
    ref_file: Annotated[Path | None, typer.Option("--ref-file", help="reference TOML file")] = None,
    generator: Annotated[Path | None, typer.Option("--generator", help="also write G as TorchScript here")] = None,
    from_: FromOpt = None,
    plant: PlantOpt = None,
    store: StoreOpt = None,
):
    """Write the feedforward waveform (CSV, C lookup table) and optionally G as TorchScript."""

    def body():
        from .pipeline.export import run_export

        r = run_export(
            _store(store),
            out=out_file,
            rate_hz=rate,
            ref_name=ref,
            ref_file=ref_file,
            from_key=from_,
            plant=plant,
            generator_out=generator,
        )
        err.print(
            f"export: {r.samples} samples from {r.source} -> {r.waveform_csv}, {r.header}"
            + (f", generator -> {r.generator}" if r.generator else ""),
            highlight=False,
        )
        out.print(str(r.waveform_csv), highlight=False)

    _guard(body)


# ------------------------------------------------------------------------------------ inspection
@app.command("ls", epilog="Example: harmonicff ls --stage simulate")
def ls_(
    stage: Annotated[str | None, typer.Option(help="only this stage")] = None,
    store: StoreOpt = None,
):
    """List the artifacts in the store, newest first."""

    def body():
        from .store import STAGES

        if stage is not None and stage not in STAGES:
            raise UserError(f"--stage {stage!r} is not a stage; valid: {', '.join(STAGES)}")
        st = _store(store)
        t = Table("stage", "key", "plant", "scale", "created", "summary")
        for a in st.artifacts(stage):
            m = a.manifest.get("metrics", {})
            summ = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in list(m.items())[:4])
            t.add_row(a.stage, a.short, a.plant, a.manifest.get("scale", ""), a.manifest.get("created", "")[:19], summ)
        out.print(t)
        for path, why in st.broken(stage):
            err.print(f"[red]CORRUPT[/] {path}: {why} (`harmonicff verify --all`)", highlight=False, markup=True)

    _guard(body)


@app.command(epilog="Example: harmonicff show 3fa2c1")
def show(key: str, store: StoreOpt = None):
    """Print an artifact's manifest (JSON)."""
    _guard(lambda: out.print_json(json.dumps(_store(store).resolve(key).manifest)))


@app.command(epilog="Example: harmonicff verify --all")
def verify(
    key: Annotated[str | None, typer.Argument(help="artifact key (prefix)")] = None,
    all_: Annotated[bool, typer.Option("--all", help="verify every artifact")] = False,
    store: StoreOpt = None,
):
    """Recompute every file digest of the manifest; exit 2 if any artifact is corrupt."""

    def body():
        st = _store(store)
        whole = all_ or key is None
        arts = st.artifacts() if whole else [st.resolve(key)]
        broken = st.broken() if whole else []
        for path, why in broken:
            err.print(f"[red]CORRUPT[/] {path.parent.name}/{path.name}: {why}", highlight=False)
        bad = len(broken)
        for a in arts:
            problems = st.verify(a)
            if problems:
                bad += 1
                err.print(f"[red]CORRUPT[/] {a.stage}/{a.short}: " + "; ".join(problems), highlight=False)
            else:
                out.print(f"ok {a.stage}/{a.short} ({len(a.manifest.get('files', {}))} files)", highlight=False)
        if bad:
            raise UserError(f"{bad} of {len(arts) + len(broken)} artifact(s) failed verification")

    _guard(body)


@app.command(epilog="Example: harmonicff bench --plant friction --batch 10000 --batch 100000")
def bench(
    plant: Annotated[list[str] | None, typer.Option("--plant", "-p", help="friction and/or eha")] = None,
    scale: ScaleOpt = "paper",
    batch: Annotated[list[int] | None, typer.Option(help="batch sizes for the one-period kernel timing")] = None,
    settle_batch: Annotated[int, typer.Option(help="trajectories run to steady state for traj/s")] = 4096,
    ivp_samples: Annotated[int, typer.Option(help="trajectories integrated by solve_ivp")] = 10,
    numpy_batch: Annotated[int, typer.Option(help="batch for the plain numpy RK4 timing")] = 10000,
    dtype: Annotated[str | None, typer.Option(help="float32 or float64 (default: the recipe's)")] = None,
    device: DeviceOpt = None,
    out_file: Annotated[Path | None, typer.Option("--out", help="also write the markdown table here")] = None,
):
    """Simulation throughput side by side with numpy RK4 and solve_ivp; projected paper data-set times."""

    def body():
        from .bench import bench_plant, format_report

        rows, sums = [], []
        for p in plant or ["friction", "eha"]:
            ov: dict = {"solver": {}}
            if dtype:
                ov["solver"]["dtype"] = dtype
            if device:
                ov["solver"]["device"] = device
            rec, _ = load_recipe(p, scale, ov)
            err.print(f"[bold]bench[/] {p} ({scale})")
            r, s = bench_plant(
                rec,
                batch or [10_000, 100_000],
                settle_batch,
                ivp_samples,
                numpy_batch,
                log=lambda m: err.print(m, highlight=False),
            )
            rows += r
            sums.append(s)
        text = format_report(rows, sums)
        out.print(text, highlight=False)
        if out_file:
            out_file.write_text(text + "\n")

    _guard(body)


@app.command(epilog="Example: harmonicff gc --unreferenced --keep-days 30 --dry-run")
def gc(
    unreferenced: Annotated[
        bool, typer.Option(help="also remove artifacts no other artifact refers to (older than --keep-days)")
    ] = False,
    keep_days: Annotated[float, typer.Option(help="artifacts newer than this are always kept [days]")] = 7.0,
    dry_run: Annotated[bool, typer.Option(help="only print what would be removed")] = False,
    store: StoreOpt = None,
):
    """Remove abandoned temporary folders (and, with a flag, unreferenced old artifacts)."""

    def body():
        freed = _store(store).gc(unreferenced=unreferenced, keep_days=keep_days, dry_run=dry_run)
        verb = "would remove" if dry_run else "removed"
        for p, n in freed:
            out.print(f"{verb} {p} ({n / 1e6:.2f} MB)", highlight=False)
        total = sum(n for _, n in freed)
        err.print(f"gc: {verb} {len(freed)} item(s), {total / 1e6:.2f} MB", highlight=False)

    _guard(body)


@app.command(epilog="Example: harmonicff schema eha")
def schema(
    name: Annotated[str, typer.Argument(help="recipe, grid, friction, eha, excitation, solver, ...")] = "recipe",
):
    """Print the JSON schema of a configuration object."""
    from .schemas import SCHEMAS

    def body():
        if name not in SCHEMAS:
            raise UserError(f"unknown schema {name!r}; valid: {', '.join(SCHEMAS)}")
        out.print_json(json.dumps(SCHEMAS[name].model_json_schema()))

    _guard(body)


def main() -> None:
    try:
        app()
    except SystemExit as exc:
        sys.exit(exc.code)


if __name__ == "__main__":
    main()
