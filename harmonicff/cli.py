"""The `harmonicff` command line: one thin command per stage, plus run, ls, show, verify, schema, bench.

Every command parses its options, builds validated config and calls a library function; drawing is
`terminal`'s. A UserError (bad input, missing or corrupt artifact) prints its message on stderr and
exits with code 2; Ctrl-C exits with 130.
"""

from __future__ import annotations

import functools
import importlib
import json
import signal
import sys
from pathlib import Path
from typing import Annotated

import typer

from . import cli_tools
from .cli_options import (
    DeviceOpt,
    FromOpt,
    JsonOpt,
    PlantOpt,
    PlantRecipeOpt,
    QuietOpt,
    RecipeOpt,
    RefFileOpt,
    RefOpt,
    RigKind,
    SamplesOpt,
    ScaleOpt,
    SignalFormat,
    SpecOpt,
    StoreOpt,
    plant_params,
)
from .errors import UserError
from .recipes import load_recipe
from .store import Store
from .terminal import RichProgress as _RichProgress
from .terminal import err, out, stage_line, tracking_table

app = typer.Typer(
    name="harmonicff",
    help="Data-driven steady-state feedforward design for unknown nonlinear plants.\n\n"
    "Example: harmonicff run --plant friction --scale quick",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

_interrupted = False  # set by the first Ctrl-C of this process


def _on_sigint(signum, frame) -> None:
    """Ctrl-C: raise KeyboardInterrupt now, and remember it. Python drops an exception raised while a
    finaliser (__del__, a weakref callback) runs, so a Ctrl-C that lands there would be lost and the run
    would go on to exit 0; the next progress report raises it again."""
    global _interrupted
    _interrupted = True
    raise KeyboardInterrupt


RichProgress = functools.partial(_RichProgress, interrupted=lambda: _interrupted)


def command(name: str | None = None, epilog: str | None = None):
    """Register a command whose body runs under the one error handler: UserError -> its message and its
    exit code (2); Ctrl-C -> a message and 130."""

    def register(fn):
        @functools.wraps(fn)
        def guarded(*args, **kwargs):
            signal.signal(signal.SIGINT, _on_sigint)
            try:
                return fn(*args, **kwargs)
            except UserError as exc:
                err.print(f"[bold red]error:[/] {exc}", highlight=False)
                raise typer.Exit(exc.exit_code) from None
            except KeyboardInterrupt:
                err.print("[bold yellow]interrupted:[/] finished chunks are kept; rerun the same command to resume")
                raise typer.Exit(130) from None

        return app.command(name, epilog=epilog)(guarded)

    return register


def _recipe(plant: str | None, recipe: Path | None, scale: str | None, samples=None, device=None, seed=None):
    """The recipe named by --plant or --recipe, with the command line's overrides."""
    if recipe is None and plant is None:
        raise UserError("name a case study with --plant friction|eha, or a recipe file with --recipe FILE")
    ov: dict = {}
    for section, name, value in (("excitation", "samples", samples), ("excitation", "seed", seed)):
        if value is not None:
            ov.setdefault(section, {})[name] = value
    if device is not None:
        ov["solver"] = {"device": device}
    return load_recipe(str(recipe) if recipe else plant, scale, ov)


def _maybe_recipe(plant, recipe, scale):
    """A recipe only when the user names one; otherwise the stage takes its parent's recipe."""
    if recipe is None and scale is None:
        return None
    if plant is None and recipe is None:
        raise UserError("--scale needs --plant (or --recipe) to know which recipe to load")
    return _recipe(plant, recipe, scale)[0]


def _task_args(store, recipe: Path | None, ref, ref_file, from_, plant, quiet) -> dict:
    """The arguments validate and refine share: the store, the recipe a user names to authorise a python
    plant recorded in the store (None if not given), the reference, the parent and the progress sink."""
    return {
        "store": Store(store),
        "recipe": load_recipe(str(recipe))[0] if recipe is not None else None,
        "ref_name": ref,
        "ref_file": ref_file,
        "from_key": from_,
        "plant": plant,
        "progress": RichProgress(quiet),
    }


def _print_metrics(command_name: str, res, as_json: bool, text) -> None:
    """A task stage's result: JSON on stdout, or `text` and the key; the status line on stderr."""
    if as_json:
        out.print_json(json.dumps(dict(res.summary, key=res.artifact.key)))
    else:
        err.print(text, highlight=False)
    status = "cache hit" if res.cached else "built"
    err.print(f"[bold]{command_name}[/] {res.artifact.short} ({status}) in {res.seconds:.1f} s", highlight=False)
    if not as_json:
        out.print(res.artifact.key, highlight=False)


# ---------------------------------------------------------------------------------------- stages
@command(epilog="Example: harmonicff simulate --plant eha --scale quick --samples 500")
def simulate(
    plant: PlantOpt = None,
    recipe: RecipeOpt = None,
    scale: ScaleOpt = None,
    samples: SamplesOpt = None,
    seed: Annotated[int | None, typer.Option(help="design seed (overrides the recipe)")] = None,
    device: DeviceOpt = None,
    store: StoreOpt = None,
    workers: Annotated[int | None, typer.Option(help="run chunks on a local dask cluster of N workers")] = None,
    scheduler: Annotated[str | None, typer.Option(help="address of a dask.distributed scheduler")] = None,
    scheduler_timeout: Annotated[
        float, typer.Option(help="seconds to wait for the --scheduler before giving up", min=0.1)
    ] = 10.0,
    quiet: QuietOpt = False,
):
    """Excite the plant with multisines and record its periodic steady state."""
    from .pipeline.simulate import run_simulate

    rec, sc = _recipe(plant, recipe, scale, samples=samples, device=device, seed=seed)
    runner = None
    if workers or scheduler:
        from .distributed import dask_chunk_runner

        runner = dask_chunk_runner(workers=workers, scheduler=scheduler, connect_timeout_s=scheduler_timeout)
    res = run_simulate(rec, Store(store), scale=sc, progress=RichProgress(quiet), chunk_runner=runner)
    stage_line(f"simulate ({rec.name}, {sc})", res)


@command(epilog="Example: harmonicff spectra --from 3fa2c1")
def spectra(from_: FromOpt = None, plant: PlantOpt = None, store: StoreOpt = None, quiet: QuietOpt = False):
    """DFT over whole periods at the grid bins: U_hat, Y_hat per sample."""
    from .pipeline.spectra import run_spectra

    stage_line("spectra", run_spectra(Store(store), from_key=from_, plant=plant, progress=RichProgress(quiet)))


@command(epilog="Example: harmonicff excite --plant-spec my_rig.toml --export rig_run/ --rate 1000")
def excite(
    export: Annotated[Path, typer.Option("--export", help="folder to write the signal files into")],
    plant_spec: SpecOpt = None,
    plant: PlantOpt = None,
    scale: ScaleOpt = None,
    rate: Annotated[float | None, typer.Option(help="the rig's sample rate [Hz]; default: the recipe's")] = None,
    fmt: Annotated[
        SignalFormat, typer.Option("--format", help="csv (one file per signal) or zarr (one table)")
    ] = SignalFormat.csv,
    samples: SamplesOpt = None,
    force: Annotated[bool, typer.Option(help="overwrite a non-empty export folder")] = False,
):
    """Write the excitation design as signal files a test rig can play, with the settling time."""
    from .pipeline.excite import run_excite

    rec, sc = _recipe(plant, plant_spec, scale, samples=samples)
    res = run_excite(rec, export, scale=sc, rate_hz=rate, fmt=fmt.value, force=force)
    err.print(
        f"[bold]excite[/] {res.signals} signals at {res.rate_hz:g} Hz ({res.samples_per_period} samples per "
        f"period) -> {res.folder}: play each for {res.play_periods} periods, record after "
        f"{res.settle_s:g} s settling",
        highlight=False,
    )
    out.print(str(res.folder), highlight=False)


@command("import", epilog="Example: harmonicff import rig_run/ && harmonicff spectra")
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
    quiet: QuietOpt = False,
):
    """Read measured u(t), y(t) into an artifact that spectra accepts like a simulate artifact."""
    from .pipeline.importing import run_import

    rec, sc = _recipe(plant, plant_spec, scale) if (plant or plant_spec) else (None, "")
    res = run_import(
        folder, Store(store), recipe=rec, scale=sc, periods=periods, max_gap=max_gap, progress=RichProgress(quiet)
    )
    stage_line("import", res)


def _fit_command(name: str, stage_module: str, runner: str, doc: str) -> None:
    """fit-surrogate and fit-generator: the same options, the same call of their stage."""

    def fit(
        from_: FromOpt = None,
        plant: PlantOpt = None,
        recipe: RecipeOpt = None,
        scale: ScaleOpt = None,
        device: DeviceOpt = None,
        store: StoreOpt = None,
        quiet: QuietOpt = False,
    ):
        run_fit = getattr(importlib.import_module(stage_module), runner)
        res = run_fit(
            Store(store),
            from_key=from_,
            plant=plant,
            recipe=_maybe_recipe(plant, recipe, scale),
            progress=RichProgress(quiet),
            device=device or "cpu",
        )
        stage_line(name, res)

    fit.__doc__ = doc
    command(name, f"Example: harmonicff {name} --plant friction")(fit)


_fit_command(
    "fit-surrogate",
    "harmonicff.pipeline.surrogate",
    "run_fit_surrogate",
    "Train the surrogate F: U_hat -> Y_hat on a spectra artifact.",
)
_fit_command(
    "fit-generator",
    "harmonicff.pipeline.generator",
    "run_fit_generator",
    "Train the generator G: Y_r -> U through the frozen surrogate, with its constraint layer.",
)


@command(epilog="Example: harmonicff validate --ref square45mm --json")
def validate(
    ref: RefOpt = None,
    ref_file: RefFileOpt = None,
    from_: FromOpt = None,
    plant: PlantOpt = None,
    recipe: PlantRecipeOpt = None,
    store: StoreOpt = None,
    json_: JsonOpt = False,
    quiet: QuietOpt = False,
):
    """Play G's input on the physics plant and report tracking after steady state."""
    from .pipeline.validate import run_validate

    res = run_validate(**_task_args(store, recipe, ref, ref_file, from_, plant, quiet))
    if not json_:
        err.print(tracking_table([(res.metrics, res.artifact.key)]))
    _print_metrics("validate", res, json_, f"report: {res.artifact.path / 'report.md'}")


@command(epilog="Example: harmonicff run --plant friction --scale quick --ref sin10deg")
def run(
    plant: PlantOpt = None,
    recipe: RecipeOpt = None,
    scale: ScaleOpt = None,
    ref: Annotated[list[str] | None, typer.Option("--ref", help="references to validate (default: all named)")] = None,
    samples: SamplesOpt = None,
    device: DeviceOpt = None,
    store: StoreOpt = None,
    quiet: QuietOpt = False,
):
    """Chain every stage (cache hits where nothing changed) and print the validation metrics."""
    from .pipeline.run import run_all

    rec, sc = _recipe(plant, recipe, scale, samples=samples, device=device)
    results = run_all(
        rec,
        Store(store),
        scale=sc,
        refs=ref,
        progress=RichProgress(quiet),
        device=device or "cpu",
        on_stage=stage_line,
    )
    out.print(tracking_table([(r.metrics, r.artifact.key) for r in results]))


@command(epilog="Example: harmonicff refine --plant eha --ref twoharm --trials 5 --plant-param P_s=8e6")
def refine(
    ref: RefOpt = None,
    ref_file: RefFileOpt = None,
    trials: Annotated[int, typer.Option(help="plant trials after the first")] = 5,
    damping: Annotated[float, typer.Option(help="Levenberg-Marquardt damping (relative)")] = 1e-3,
    plant_param: Annotated[
        list[str] | None, typer.Option(help="NAME=VALUE: the plant played differs from the recipe's (repeatable)")
    ] = None,
    from_: FromOpt = None,
    plant: PlantOpt = None,
    recipe: PlantRecipeOpt = None,
    store: StoreOpt = None,
    json_: JsonOpt = False,
    quiet: QuietOpt = False,
):
    """Iterative learning on the plant: correct the input with the surrogate's Jacobian, trial by trial."""
    from .pipeline.refine import run_refine

    overrides = plant_params(plant_param)
    res = run_refine(
        **_task_args(store, recipe, ref, ref_file, from_, plant, quiet),
        trials=trials,
        damping=damping,
        plant_overrides=overrides,
    )
    _print_metrics("refine", res, json_, res.metrics.headline())


@command(epilog="Example: harmonicff acquire --plant friction --scale quick --rig virtual")
def acquire(
    plant_spec: SpecOpt = None,
    plant: PlantOpt = None,
    scale: ScaleOpt = None,
    samples: SamplesOpt = None,
    rig: Annotated[RigKind, typer.Option(help="virtual (the physics model in its own process) or command")] = (
        RigKind.virtual
    ),
    rig_command: Annotated[
        str | None, typer.Option(help="with --rig command: the command that plays FOLDER ({folder} is replaced)")
    ] = None,
    timeout: Annotated[float, typer.Option(help="seconds the rig may take for the batch")] = 3600.0,
    snr: Annotated[float | None, typer.Option(help="virtual rig: white noise on y [dB]")] = 30.0,
    folder: Annotated[Path | None, typer.Option(help="batch folder (default: under the store)")] = None,
    store: StoreOpt = None,
    quiet: QuietOpt = False,
):
    """Export the excitation, have the rig play it, import the recordings: the rig time is in the manifest."""
    from .adapters import CommandAdapter, virtual_adapter
    from .pipeline.acquire import run_acquire

    if (rig == RigKind.command) != (rig_command is not None):
        raise UserError("give --rig virtual, or --rig command with --rig-command 'your command {folder}'")
    adapter = (
        virtual_adapter(snr, timeout_s=timeout) if rig == RigKind.virtual else CommandAdapter(rig_command, timeout)
    )
    rec, sc = _recipe(plant, plant_spec, scale, samples=samples)
    res = run_acquire(rec, Store(store), adapter, scale=sc, folder=folder, progress=RichProgress(quiet))
    stage_line(f"acquire ({adapter.name} rig)", res)


# ------------------------------------------------------------------------------- inspection, bench
for _name, _fn, _epilog in cli_tools.COMMANDS:
    command(_name, _epilog)(_fn)


def main() -> None:
    """The console script: run the typer app and exit with its code."""
    try:
        app()
    except SystemExit as exc:
        sys.exit(exc.code)


if __name__ == "__main__":
    main()
