"""The `harmonicff` command line: one thin command per stage, plus run, ls, show, verify, schema, bench.

Every command parses its options, builds validated config and calls a library function; drawing is
`terminal`'s. A UserError (bad input, missing or corrupt artifact) prints its message on stderr and
exits with code 2; Ctrl-C exits with 130.
"""

from __future__ import annotations

import importlib
import json
import os
import sys
from pathlib import Path
from typing import Annotated

import typer

from . import cli_tools
from .cli_app import Session, app, command, gate, maybe_recipe, print_metrics, recipe_from, task_args
from .cli_campaign import CampaignSettings
from .cli_options import (
    Design,
    DeviceOpt,
    FromOpt,
    JsonOpt,
    MaxErrorOpt,
    PlantOpt,
    PlantRecipeOpt,
    QuietOpt,
    RecipeOpt,
    RefineMatch,
    RigKind,
    RigOpt,
    RigSettings,
    SamplesOpt,
    ScaleOpt,
    SignalFormat,
    SpecOpt,
    TrialRigOpt,
    folder_option,
)
from .errors import UserError
from .recipes import plant_params
from .resources import free_cores
from .terminal import (
    campaign_lines,
    err,
    labelled,
    model_note,
    out,
    recorded_warnings,
    scale_note,
    stage_line,
    tracking_table,
)

HEAVY_COMMANDS = {"simulate", "fit-surrogate", "fit-generator", "validate", "run", "refine", "acquire", "bench"}


def smoke_note(results) -> None:
    """Under validated figures, say it when they are of a smoke-test scale, or of the recipe's model while
    the data came from a rig, and repeat what a cache hit's validate warned of when it was built (on stderr)."""
    for line in recorded_warnings(results):
        err.print(line, highlight=False, style="yellow")
    sources = {getattr(getattr(r.metrics, "data", None), "source", "") for r in results}
    for note in (scale_note({r.artifact.manifest.get("scale", "") for r in results}), model_note(sources)):
        if note:
            err.print(note, highlight=False, style="yellow")


# ---------------------------------------------------------------------------------------- stages
@command(epilog="Example: harmonicff simulate --plant eha --scale quick --samples 500")
def simulate(
    plant: PlantOpt = None,
    recipe: RecipeOpt = None,
    scale: ScaleOpt = None,
    samples: SamplesOpt = None,
    seed: Annotated[int | None, typer.Option(help="design seed (overrides the recipe)")] = None,
    device: DeviceOpt = None,
    workers: Annotated[int | None, typer.Option(help="run chunks on a local dask cluster of N workers")] = None,
    scheduler: Annotated[str | None, typer.Option(help="address of a dask.distributed scheduler")] = None,
    scheduler_timeout: Annotated[
        float | None, typer.Option(help="seconds to wait for the --scheduler before giving up (default 10)")
    ] = None,
    session: Session = Session(),
):
    """Excite the plant with multisines and record its periodic steady state."""
    rec, sc = recipe_from(plant, recipe, scale, samples=samples, device=device, seed=seed)
    from .pipeline.simulate import run_simulate  # after the recipe: a bad one is refused without torch

    runner = None
    if workers is not None or scheduler or scheduler_timeout is not None:
        from .distributed import dask_chunk_runner

        runner = dask_chunk_runner(workers=workers, scheduler=scheduler, connect_timeout_s=scheduler_timeout)
    res = run_simulate(rec, session.open(), scale=sc, progress=session.progress(), chunk_runner=runner)
    stage_line(f"simulate ({rec.name}, {sc})", res)


@command(epilog="Example: harmonicff spectra --from 3fa2c1")
def spectra(from_: FromOpt = None, plant: PlantOpt = None, session: Session = Session()):
    """DFT over whole periods at the grid bins: U_hat, Y_hat per sample."""
    from .pipeline.spectra import run_spectra

    stage_line("spectra", run_spectra(session.open(), from_key=from_, plant=plant, progress=session.progress()))


@command(epilog="Example: harmonicff excite --plant-spec my_rig.toml --export rig_run/ --rate 1000")
def excite(
    export: Annotated[str, folder_option("--export", "folder to write the signal files into")],
    plant_spec: SpecOpt = None,
    plant: PlantOpt = None,
    scale: ScaleOpt = None,
    rate: Annotated[float | None, typer.Option(help="the rig's sample rate [Hz]; default: the recipe's")] = None,
    fmt: Annotated[
        SignalFormat, typer.Option("--format", help="csv (one file per signal) or zarr (one table)")
    ] = SignalFormat.csv,
    samples: SamplesOpt = None,
    force: Annotated[bool, typer.Option(help="overwrite a non-empty export folder")] = False,
    quiet: QuietOpt = False,
):
    """Write the excitation design as signal files a test rig can play, with the settling time."""
    rec, sc = recipe_from(plant, plant_spec, scale, samples=samples)
    from .pipeline.excite import run_excite

    res = run_excite(rec, export, scale=sc, rate_hz=rate, fmt=fmt.value, force=force)
    if not quiet:
        err.print(
            labelled(
                "excite",
                "bold",
                f" {res.signals} signals at {res.rate_hz:g} Hz ({res.samples_per_period} samples per period) -> "
                f"{res.folder}: play each for {res.play_periods} periods, record after {res.settle_s:g} s settling",
            ),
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
    session: Session = Session(),
):
    """Read measured u(t), y(t) into an artifact that spectra accepts like a simulate artifact."""
    from .pipeline.importing import run_import

    rec, sc = recipe_from(plant, plant_spec, scale) if (plant or plant_spec) else (None, "")
    res = run_import(
        folder, session.open(), recipe=rec, scale=sc, periods=periods, max_gap=max_gap, progress=session.progress()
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
        session: Session = Session(),
    ):
        run_fit = getattr(importlib.import_module(stage_module), runner)
        store, progress, recipe = session.open(), session.progress(), maybe_recipe(plant, recipe, scale)
        res = run_fit(store, from_key=from_, plant=plant, recipe=recipe, progress=progress, device=device or "cpu")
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
    design: Design = Design(),
    recipe: PlantRecipeOpt = None,
    session: Session = Session(),
    json_: JsonOpt = False,
    max_error: MaxErrorOpt = None,
    figures: Annotated[
        bool,
        typer.Option(
            "--figures/--no-figures",
            help="draw the figures, report.md and report.html; --no-figures: report.json and the metrics only "
            "(the same numbers, in an artifact of its own: a CI gate that reads no figures)",
        ),
    ] = True,
):
    """Play G's input on the physics plant and report tracking after steady state."""
    from .pipeline.validate import run_validate

    res = run_validate(**task_args(session, design, recipe), figures=figures)
    if not json_:
        tracking_table([(res.metrics, res.artifact.key)]).show(err)
        smoke_note([res])
    report = res.artifact.path / ("report.md" if figures else "report.json")
    print_metrics("validate", res, json_, f"report: {report}")
    gate(res.metrics, max_error)


@command(epilog="Example: harmonicff run --plant friction --scale quick --ref sin10deg")
def run(
    plant: PlantOpt = None,
    recipe: RecipeOpt = None,
    scale: ScaleOpt = None,
    ref: Annotated[list[str] | None, typer.Option("--ref", help="references to validate (default: all named)")] = None,
    samples: SamplesOpt = None,
    device: DeviceOpt = None,
    session: Session = Session(),
    json_: JsonOpt = False,
):
    """Chain every stage (cache hits where nothing changed) and print the validation metrics."""
    from .pipeline.run import run_all

    rec, sc = recipe_from(plant, recipe, scale, samples=samples, device=device)
    on_stage = None if json_ else stage_line
    store, progress = session.open(), session.progress()
    results = run_all(rec, store, scale=sc, refs=ref, progress=progress, device=device or "cpu", on_stage=on_stage)
    if json_:
        out.print_json(json.dumps([dict(r.summary, key=r.artifact.key) for r in results]))
    else:
        tracking_table([(r.metrics, r.artifact.key) for r in results]).show(out)
        smoke_note(results)
    if not results:
        err.print(
            f"note: nothing validated: plant kind {rec.plant.kind!r} has no named references; "
            "`harmonicff validate --recipe RECIPE --ref-file FILE` measures how the generator tracks yours",
            highlight=False,
            style="yellow",
        )


@command(epilog="Example: harmonicff refine --plant eha --ref twoharm --trials 5 --plant-param P_s=8e6")
def refine(
    design: Design = Design(),
    trials: Annotated[int, typer.Option(help="plant trials after the first")] = 5,
    damping: Annotated[float, typer.Option(help="Levenberg-Marquardt damping (relative)")] = 1e-3,
    plant_param: Annotated[
        list[str] | None, typer.Option(help="NAME=VALUE: the plant played differs from the recipe's (repeatable)")
    ] = None,
    rig: TrialRigOpt = None,
    rig_settings: RigSettings = RigSettings(),
    rig_periods: Annotated[
        int | None, typer.Option(help="with --rig: periods the rig logs per trial [default: 4]")
    ] = None,
    sets: Annotated[
        int, typer.Option(help="refine the N component sets F ranks best, --trials each; the plant picks one")
    ] = 1,
    match: Annotated[
        RefineMatch, typer.Option(help="least squares over the grid's bins, or zero error at the input's bins")
    ] = RefineMatch.grid,
    recipe: PlantRecipeOpt = None,
    session: Session = Session(),
    json_: JsonOpt = False,
    max_error: MaxErrorOpt = None,
):
    """Iterative learning on the plant or a rig: correct the input with the surrogate's Jacobian, trial by trial."""
    from .pipeline.refine import run_refine

    rig_only = rig_settings.given() + ([] if rig_periods is None else ["--rig-periods"])
    if rig is None and rig_only:
        raise UserError(f"{', '.join(rig_only)} set how refine reaches a rig: give --rig too, or leave them out")
    adapter = rig_settings.adapter(rig) if rig else None
    trial = {"trials": trials, "damping": damping, "plant_overrides": plant_params(plant_param), "rig": adapter}
    how = {"rig_periods": rig_periods, "sets": sets, "match": match.value}
    res = run_refine(**task_args(session, design, recipe), **trial, **how)
    print_metrics("refine", res, json_, res.metrics.headline())
    gate(res.metrics, max_error)


@command(epilog="Example: harmonicff acquire --plant friction --scale rig --rig virtual --budget 1h")
def acquire(
    rig: RigOpt = RigKind.virtual,
    rig_settings: RigSettings = RigSettings(),
    plant_spec: SpecOpt = None,
    plant: PlantOpt = None,
    scale: ScaleOpt = None,
    samples: SamplesOpt = None,
    campaign: CampaignSettings = CampaignSettings(),
    folder: Annotated[str | None, folder_option("--folder", "batch folder (default: under the store)")] = None,
    rate: Annotated[float | None, typer.Option(help="the rig's sample rate [Hz]; default: the recipe's")] = None,
    session: Session = Session(),
):
    """Have the rig play the excitation (or, with --budget, a sequential campaign) and import it."""
    from .pipeline.acquire import run_acquire
    from .pipeline.campaign import run_campaign

    adapter = rig_settings.adapter(rig)
    rec, sc = recipe_from(plant, plant_spec, scale, samples=samples)
    if campaign.budget is None:  # one batch: the recipe's excitation (plan refuses the campaign's options)
        campaign.plan(rec)
        res = run_acquire(
            rec, session.open(), adapter, scale=sc, folder=folder, rate_hz=rate, progress=session.progress()
        )
        return stage_line(f"acquire ({adapter.name} rig)", res)
    if samples is not None or folder is not None:  # a campaign sizes and files its rounds itself
        raise UserError(
            "--samples and --folder are one batch's size and folder; a campaign sizes its rounds from --budget and "
            "keeps them under the store's campaigns/: leave them out"
        )
    plan = campaign.plan(rec)
    res = run_campaign(rec, session.open(), adapter, plan, scale=sc, rate_hz=rate, progress=session.progress())
    campaign_lines(res)


# ------------------------------------------------------------------------------- inspection, bench
for _name, _fn, _epilog in cli_tools.COMMANDS:
    command(_name, _epilog)(_fn)


def main() -> None:
    """The console script: run the typer app and exit with its code.

    Unless OMP_NUM_THREADS is set, torch gets as many threads as there are cores free when the command
    starts: a thread on a core another process holds makes every parallel region wait for it (with one
    of two cores busy, simulate took 4.6x its idle time; docs/results/bench.md)."""
    if "OMP_NUM_THREADS" not in os.environ and len(sys.argv) > 1 and sys.argv[1] in HEAVY_COMMANDS:
        os.environ["OMP_NUM_THREADS"] = str(free_cores())
    try:
        app()
    except SystemExit as exc:
        sys.exit(exc.code)


if __name__ == "__main__":
    main()
