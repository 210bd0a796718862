"""The commands that make no artifact: ls, show, verify, gc, schema, bench and export (cli.py registers them)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from .cli_options import (
    Design,
    DeviceOpt,
    ExportFormat,
    JsonOpt,
    QuietOpt,
    ScaleOpt,
    StageName,
    StoreOpt,
)
from .errors import UserError
from .recipes import load_recipe
from .store import Store
from .terminal import artifacts_table, err, labelled, out, summary_of

if TYPE_CHECKING:
    from rich.text import Text


def ls_(
    stage: Annotated[StageName | None, typer.Option(help="only this stage")] = None,
    store: StoreOpt = None,
    json_: JsonOpt = False,
):
    """List the artifacts in the store, newest first."""
    st = Store(store)
    name = stage.value if stage else None
    arts = st.artifacts(name)
    if json_:
        rows = [
            {"stage": a.stage, "key": a.key, "plant": a.plant, "scale": a.manifest.get("scale", ""),
             "created": a.manifest.get("created", ""), "summary": summary_of(a),
             "metrics": a.manifest.get("metrics", {})}
            for a in arts
        ]  # fmt: skip
        out.print_json(json.dumps(rows))
    else:
        artifacts_table(arts).show(out)
    broken = st.broken(name)
    for path, why in broken:
        err.print(labelled("CORRUPT", "red", f" {path}: {why} (`harmonicff verify --all`)"), highlight=False)
    if not arts and not broken:
        where = "" if st.exists() else " (no such folder: nothing was run with this --store yet)"
        err.print(f"no {name + ' ' if name else ''}artifacts in store {st.root}{where}", highlight=False)


def show(key: str, store: StoreOpt = None):
    """Print an artifact's manifest (JSON)."""
    out.print_json(json.dumps(Store(store).resolve(key).manifest))


def verify(
    key: Annotated[str | None, typer.Argument(help="artifact key (prefix)")] = None,
    all_: Annotated[bool, typer.Option("--all", help="verify every artifact")] = False,
    store: StoreOpt = None,
    json_: JsonOpt = False,
):
    """Recompute every file digest of the manifest; exit 2 if any artifact is corrupt."""
    st = Store(store)
    whole = all_ or key is None
    arts = st.artifacts() if whole else [st.resolve(key)]
    report = [{"path": str(path), "ok": False, "problems": [why]} for path, why in (st.broken() if whole else [])]
    if whole and not arts and not report:  # a gate that checked nothing must not pass: a mistyped --store
        where = "is empty" if st.exists() else "does not exist"
        raise UserError(f"store {st.root} {where}: nothing was verified; check --store or HARMONICFF_STORE")
    for a in arts:
        problems = st.verify(a)
        report.append({"stage": a.stage, "key": a.key, "ok": not problems, "problems": problems,
                       "files": len(a.manifest.get("files", {}))})  # fmt: skip
    bad = sum(not r["ok"] for r in report)
    if json_:
        out.print_json(json.dumps(report))
    else:
        for r in report:
            name = f"{r['stage']}/{r['key'][:16]}" if "key" in r else "/".join(Path(r["path"]).parts[-2:])
            if r["ok"]:
                out.print(f"ok {name} ({r['files']} files)", highlight=False)
            else:
                err.print(labelled("CORRUPT", "red", f" {name}: " + "; ".join(r["problems"])), highlight=False)
    if bad:
        raise UserError(f"{bad} of {len(report)} artifact(s) failed verification")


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
    quiet: QuietOpt = False,
):
    """Simulation throughput side by side with numpy RK4 and solve_ivp; projected paper data-set times."""
    from .bench import bench_plant, format_report

    def log(message: str | Text) -> None:  # bench's lines, and a styled label (`labelled`)
        if not quiet:
            err.print(message)

    if out_file is not None:
        _check_report_path(out_file)
    solver = {k: v for k, v in (("dtype", dtype), ("device", device)) if v}
    # every plant's recipe first: a mistyped second plant failed after the first one's minutes of timing
    recipes = {p: load_recipe(p, scale, {"solver": solver})[0] for p in plant or ["friction", "eha"]}
    rows, sums = [], []
    for p, rec in recipes.items():
        log(labelled("bench", "bold", f" {p} ({scale})"))
        r, s = bench_plant(rec, batch or [10_000, 100_000], settle_batch, ivp_samples, numpy_batch, log=log)
        rows += r
        sums.append(s)
    text = format_report(rows, sums)
    out.print(text, highlight=False)
    if out_file:
        try:
            out_file.write_text(text + "\n")
        except OSError as exc:
            raise UserError(f"--out {out_file}: cannot write it ({exc.strerror}); the table is printed above") from None


def _check_report_path(path: Path) -> None:
    """UserError unless `path` can be written as a file: checked before the bench runs, not after it."""
    if path.is_dir():
        raise UserError(f"--out {path} is a directory: give a file name, e.g. {path / 'bench.md'}")
    if not path.parent.is_dir():
        raise UserError(f"--out {path}: folder {path.parent} does not exist: create it or write elsewhere")
    if not os.access(path.parent, os.W_OK):
        raise UserError(f"--out {path}: folder {path.parent} is not writable")


def gc(
    unreferenced: Annotated[
        bool, typer.Option(help="also remove artifacts no other artifact refers to (older than --keep-days)")
    ] = False,
    keep_days: Annotated[float, typer.Option(help="artifacts newer than this are always kept (days)")] = 7.0,
    dry_run: Annotated[bool, typer.Option(help="only print what would be removed")] = False,
    store: StoreOpt = None,
    json_: JsonOpt = False,
    quiet: QuietOpt = False,
):
    """Remove abandoned temporary folders (and, with a flag, unreferenced old artifacts)."""
    freed = Store(store).gc(unreferenced=unreferenced, keep_days=keep_days, dry_run=dry_run)
    verb = "would remove" if dry_run else "removed"
    if json_:
        out.print_json(json.dumps({"dry_run": dry_run, "items": [{"path": str(p), "bytes": n} for p, n in freed]}))
        return
    for p, n in freed:
        out.print(f"{verb} {p} ({n / 1e6:.2f} MB)", highlight=False)
    if not quiet:
        err.print(f"gc: {verb} {len(freed)} item(s), {sum(n for _, n in freed) / 1e6:.2f} MB", highlight=False)


def schema(
    name: Annotated[str, typer.Argument(help="recipe, grid, friction, eha, excitation, solver, ...")] = "recipe",
):
    """Print the JSON schema of a configuration object."""
    from .schemas import SCHEMAS

    if name not in SCHEMAS:
        raise UserError(f"unknown schema {name!r}; valid: {', '.join(SCHEMAS)}")
    out.print_json(json.dumps(SCHEMAS[name].model_json_schema()))


def export(
    out_file: Annotated[
        Path, typer.Option("--out", help="waveform file, .csv or .mat (a .h C header is written beside it)")
    ],
    rate: Annotated[float, typer.Option("--rate", help="sample rate of the waveform [Hz]")] = 1000.0,
    design: Design = Design(),
    generator: Annotated[
        Path | None,
        typer.Option(
            "--generator", help="also write G here: G.pt2 (torch.export) or G.onnx (ONNX, checked with onnxruntime)"
        ),
    ] = None,
    fmt: Annotated[
        ExportFormat | None,
        typer.Option(
            "--format", help="waveform file: csv (t_s,u_<unit>) or mat (MATLAB); default: --out's suffix, else csv"
        ),
    ] = None,
    store: StoreOpt = None,
    quiet: QuietOpt = False,
):
    """Write the feedforward waveform (CSV or .mat, and a C lookup table) and optionally G (.pt2 or .onnx)."""
    from .pipeline.export import run_export

    where = {"out": out_file, "rate_hz": rate, "generator_out": generator, "fmt": fmt and fmt.value}
    r = run_export(Store(store), **where, **design.selection())
    also = f", generator -> {r.generator}" if r.generator else ""
    if not quiet:
        err.print(f"export: {r.samples} samples from {r.source} -> {r.waveform}, {r.header}{also}", highlight=False)
        said = [f"generator.peak_input_limit {r.peak_limit:.4g} {r.input_unit}"] if r.peak_limit is not None else []
        if r.data_peak_input is not None:
            said.append(f"the surrogate's training inputs reach {r.data_peak_input:.4g} {r.input_unit}")
        also_said = f" ({'; '.join(said)})" if said else ""
        err.print(f"peak |u| {r.peak_input:.4g} {r.input_unit}{also_said}", highlight=False)
        v = r.validated
        if v:
            err.print(f"validated on the plant: max |e| {v['max_abs_error']:.4g} {v['unit']}", highlight=False)
        elif r.simulated:
            err.print(
                labelled(
                    "warning:",
                    "yellow",
                    " this input was never validated on the plant: `harmonicff validate` with the same "
                    "--ref/--ref-file and --from shows how it tracks before it drives the actuator",
                ),
                highlight=False,
            )
        else:
            err.print(
                labelled(
                    "note:",
                    "yellow",
                    " a rig has no simulator to validate this input on: `harmonicff refine --rig` plays it on the "
                    "rig and measures how it tracks there",
                ),
                highlight=False,
            )
    if r.peak_warning:  # said with --quiet too: it is about the actuator, not progress
        err.print(labelled("warning:", "yellow", " " + r.peak_warning), highlight=False)
    out.print(str(r.waveform), highlight=False)


COMMANDS = [
    ("ls", ls_, "Example: harmonicff ls --stage simulate"),
    ("show", show, "Example: harmonicff show 3fa2c1"),
    ("verify", verify, "Example: harmonicff verify --all"),
    ("bench", bench, "Example: harmonicff bench --plant friction --batch 10000 --batch 100000"),
    ("gc", gc, "Example: harmonicff gc --unreferenced --keep-days 30 --dry-run"),
    ("schema", schema, "Example: harmonicff schema eha"),
    ("export", export, "Example: harmonicff export --plant friction --ref sin10deg --rate 1000 --out ff/sin10deg.csv"),
]
