"""export: the feedforward for a controller: one period of u(t) at a sample rate (CSV or a MATLAB .mat
file, and a C header of a lookup table), and optionally G with its constraint layer as a torch.export
program (.pt2) or an ONNX model (.onnx): reference coefficients in, input coefficients out, for use
without harmonicff."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Unpack

import numpy as np
import torch

from ..errors import UserError
from ..feedforward import Feedforward, c_comment_text, require_sample_rate  # noqa: F401  (c_comment_text: re-exported)
from ..modelio import load_generator, load_payload, surrogate_from_payload
from ..objective import feature_weights
from ..polish import polish
from ..store import Store
from .common import holds_store, open_zarr
from .task import Task, TaskNames, resolve_task, task_names
from .validate import validate_config, validate_parents


@dataclass
class Exported:
    """What export wrote: the waveform (CSV or .mat), the C header, G's file, the samples and the input
    [packed features]."""

    waveform: Path
    header: Path
    generator: Path | None
    samples: int
    source: str
    u_features: np.ndarray
    validated: dict = field(default_factory=dict)  # validate's metrics of this very task ({}: never validated)
    simulated: bool = True  # whether harmonicff can validate it (False: a rig without a simulator)
    input_unit: str = ""
    peak_input: float = 0.0  # max |u| of the table written [input unit]
    data_peak_input: float | None = None  # the surrogate's training inputs' largest peak |u| (None: not recorded)
    peak_limit: float | None = None  # generator.peak_input_limit [input unit] (None: none given)
    peak_warning: str | None = None  # `Feedforward.peak_warning`: said when the peak is beyond the data's

    @property
    def waveform_csv(self) -> Path:
        """The waveform file (its name before `--format mat` existed)."""
        return self.waveform


FORMATS = ("csv", "mat")


def headline_input(task: Task, surrogate_payload: dict) -> np.ndarray:
    """The input validate reports for a task: its refine artifact's, else G polished through F (the
    surrogate file's payload, `load_payload`)."""
    if task.refined is not None:
        return np.asarray(json.loads(task.refined.file("report.json").read_text())["u_features"])
    recipe, ref = task.recipe, task.reference
    gen, _ = load_generator(task.generator.file("model.pt"))
    with torch.no_grad():
        u = gen(torch.as_tensor(ref.features[None, :])).numpy()[0]
    if recipe.validation.polish:
        sp = surrogate_payload
        sur = surrogate_from_payload(sp, task.surrogate.file("model.pt"))
        w = feature_weights(recipe.grid.harmonics, recipe.generator.bin_weights)
        scale = float(sp["display_scale"])
        u = polish(sur, gen, ref.features[None, :], w, scale, recipe.validation.polish_iterations).best()[0][0]
    return u


def check_out_path(out: Path, fmt: str | None = None) -> tuple[Path, str]:
    """The waveform path to write and its format; UserError for a directory, a folder that cannot be
    written, or a name that says another format.

    `fmt` None takes the format from the suffix (`.csv`, `.mat`); a name without a suffix gets `.csv`
    (or `fmt`'s). Any other suffix, or one that contradicts `fmt`, is refused: writing `u.csv` for
    `--out u.mat` (or `u.txt`) left the user's script reading a file that was never written."""
    out = Path(out)
    if out.is_dir() or str(out).endswith(os.sep):
        raise UserError(f"--out {out} is a directory: give a file name, e.g. {out / ('u.' + (fmt or 'csv'))}")
    said = out.suffix[1:].lower()
    if said and said not in FORMATS:
        hint = out.with_suffix(".csv") if said.isalpha() else out.with_name(out.name + ".csv")  # v1.2 -> v1.2.csv
        raise UserError(f"--out {out}: the waveform is a .csv or .mat file, not .{said}: give e.g. {hint}")
    if said and fmt is not None and said != fmt:
        raise UserError(f"--out {out} names a .{said} file, --format {fmt} writes .{fmt}: make them agree")
    fmt = fmt or said or "csv"
    path = out if said else out.with_suffix(f".{fmt}")
    for p in (path, path.with_suffix(".h")):
        if p.is_dir():
            raise UserError(f"--out: {p} is a directory: give another file name")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {out}: cannot create folder {path.parent} ({exc.strerror})") from None
    if not os.access(path.parent, os.W_OK):
        raise UserError(f"--out {out}: folder {path.parent} is not writable")
    return path, fmt


@holds_store
def design(store: Store, **names: Unpack[TaskNames]) -> Feedforward:
    """The feedforward input for a reference, as validate plays it: a refine artifact's input, else G's
    (polished through F when the recipe polishes).

    Parameters
    ----------
    store : the artifact store
    **names : the task (`TaskNames`): `ref_name` or `ref_file`, and `from_key` (a generator or a refine
        artifact; default the newest generator) or `plant`

    Returns
    -------
    Feedforward : the input [input unit, packed features], with `.waveform(rate)`, `.to_csv`, `.to_mat`,
        `.plot()` and validate's metrics for it when it was validated
    """
    return feedforward_of(store, resolve_task(store, task_names(names, "design")))


def feedforward_of(store: Store, task: Task) -> Feedforward:
    """The headline input of a resolved task as a Feedforward, with its units and validate's metrics."""
    src = task.refined or task.generator
    attrs = open_zarr(task.root).attrs  # units and report scale, read once
    payload = load_payload(task.surrogate.file("model.pt"), "surrogate")  # F for the polish, its envelope
    return Feedforward(
        reference=task.reference,
        u_features=headline_input(task, payload),
        grid=task.recipe.grid,
        input_unit=str(attrs["input_unit"]),
        output_unit=str(attrs["output_unit"]),
        display_unit=str(attrs["display_unit"]),
        display_scale=float(attrs["display_scale"]),
        plant=task.recipe.name,
        source=f"{src.stage} {src.short}",
        metrics=validated_metrics(store, task),
        data_peak_input=payload["envelope"].get("input_peak_max"),
        peak_limit=task.recipe.generator.peak_input_limit,
    )


@holds_store
def run_export(
    store: Store,
    *,
    out: Path,
    rate_hz: float,
    generator_out: Path | None = None,
    fmt: str | None = None,
    **names: Unpack[TaskNames],
) -> Exported:
    """Write one period of the feedforward input for a reference as a CSV (or .mat) and a C header.

    Parameters
    ----------
    out : the waveform's path (the .h header goes beside it)
    rate_hz : the controller's sample rate [Hz]; must give a whole number of samples per period
    generator_out : also write G here: `.pt2` a torch.export program, `.onnx` an ONNX model (checked
        with onnxruntime against G before it is kept)
    fmt : "csv" (t_s,u_<input unit>) or "mat" (MATLAB: t, u, y_ref, units, rate, the validate metrics of the task);
        None: from `out`'s suffix (`.csv`, `.mat`; none: csv). A suffix that says otherwise is refused
    **names : the task (`TaskNames`): `ref_name` or `ref_file`, and `from_key` (a generator, or a refine
        artifact whose input is exported; default the newest generator) or `plant`

    Returns
    -------
    Exported : the files written and the input [input unit, packed features]"""
    names = task_names(names, "export")
    require_sample_rate(rate_hz)
    if fmt is not None and fmt not in FORMATS:
        raise UserError(f"--format {fmt!r} is not one of {', '.join(FORMATS)}")
    path, fmt = check_out_path(out, fmt)
    task = resolve_task(store, names)
    ff = feedforward_of(store, task)
    n = ff.samples_per_period(rate_hz)
    if generator_out is not None:  # before anything is written
        check_generator_path(Path(generator_out))
    try:
        (ff.to_mat if fmt == "mat" else ff.to_csv)(path, rate_hz)
        header = ff.to_c_header(path.with_suffix(".h"), rate_hz)
    except OSError as exc:
        raise UserError(f"--out {out}: cannot write {exc.filename} ({exc.strerror})") from None
    gpath = None
    if generator_out is not None:
        gpath = export_generator(task.generator, Path(generator_out))
    source = ff.source.replace(" ", "/")
    return Exported(
        path,
        header,
        gpath,
        n,
        source,
        ff.u_features,
        ff.metrics,
        simulated=task.recipe.plant.kind != "rig",
        input_unit=ff.input_unit,
        peak_input=ff.peak_input(rate_hz),
        data_peak_input=ff.data_peak_input,
        peak_limit=ff.peak_limit,
        peak_warning=ff.peak_warning(rate_hz),
    )


def validated_metrics(store: Store, task: Task) -> dict:
    """The metrics of the newest validate artifact of exactly this task; {} when it was never validated.

    Exactly: the same input (the parents, the generator and the refine artifact of a refined input), the
    same reference (name, features and file digest: a file named like a built-in reference, or the same
    file edited since, is another reference) and the same validation settings (they decide the input
    played). A validate with or without figures measured the same numbers, so either one is it.
    """
    parents = validate_parents(task)
    either = (validate_config(task, figures=True), validate_config(task, figures=False))
    for art in store.artifacts("validate"):
        if art.manifest.get("parents") == parents and art.manifest.get("config") in either:
            return art.manifest["metrics"]
    return {}


GENERATOR_SUFFIXES = (".pt2", ".onnx")


def check_generator_path(path: Path) -> None:
    """UserError unless `path` names a format G is exported in."""
    if path.suffix == ".pt":
        raise UserError(
            f"--generator {path}: TorchScript export was removed (deprecated in torch 2.13); use a .pt2 file "
            f"(torch.export, load with torch.export.load) or a .onnx file (ONNX)"
        )
    if path.suffix not in GENERATOR_SUFFIXES:
        raise UserError(f"--generator {path}: give a .pt2 (torch.export) or .onnx (ONNX) file name")
    if path.is_dir():
        raise UserError(f"--generator {path} is a directory: give a file name")


class _Generator(torch.nn.Module):
    """G with its constraint layer, one tensor in and out (what an exported program takes)."""

    def __init__(self, gen):
        super().__init__()
        self.gen = gen

    def forward(self, ref: torch.Tensor) -> torch.Tensor:
        return self.gen(ref)


ONNX_CHECK_BATCHES = (1, 5, 64)  # batch sizes the exported model is checked on: none is the example's (3)


def export_generator(gen_art, path: Path) -> Path:
    """G with its constraint layer as a torch.export program (.pt2) or an ONNX model (.onnx), with a
    dynamic batch: (B, 2H+1) reference features [SI] -> (B, 2H+1) input features, float64. An ONNX model is
    run with onnxruntime on random references at other batch sizes before it is kept: UserError if it
    differs from G by more than 1e-9 of G's output scale."""
    check_generator_path(path)
    gen, _ = load_generator(gen_art.file("model.pt"))
    module = _Generator(gen).eval()
    n = gen.constraint.synth.shape[1]
    example = torch.zeros(3, n, dtype=torch.float64)
    example[:, 1] = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    dynamic = {"ref": {0: torch.export.Dim("batch", min=1)}}
    path.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        if path.suffix == ".pt2":
            torch.export.save(torch.export.export(module, (example,), dynamic_shapes=dynamic), str(path))
            return path
        export_onnx(module, example, dynamic, path)
        check_onnx(module, path, gen.r_std.mean.numpy(), gen.r_std.std.numpy())
    return path


def export_onnx(module: torch.nn.Module, example: torch.Tensor, dynamic: dict, path: Path) -> None:
    try:
        import onnxscript  # noqa: F401  (torch.onnx's exporter needs it)
    except ImportError:
        raise UserError("--generator *.onnx needs onnx and onnxscript: pip install 'harmonicff[onnx]'") from None
    import logging

    quiet = logging.getLogger("torch.onnx")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # the exporter logs every optional op library it does not find
    try:
        program = torch.onnx.export(
            module, (example,), dynamic_shapes=dynamic, input_names=["ref"], output_names=["u"], dynamo=True,
            verbose=False,
        )  # fmt: skip
    finally:
        quiet.setLevel(level)
    program.save(str(path))


def check_onnx(module: torch.nn.Module, path: Path, mean: np.ndarray, std: np.ndarray) -> None:
    """Run the ONNX model on random references drawn like G's training references (its standardiser's
    mean and spread, per feature), at batch sizes it was not exported with, against G."""
    try:
        import onnxruntime
    except ImportError:
        raise UserError("--generator *.onnx is checked with onnxruntime: pip install 'harmonicff[onnx]'") from None
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    for b in ONNX_CHECK_BATCHES:
        ref = mean + std * rng.normal(size=(b, len(mean)))
        got = session.run(None, {"ref": ref})[0]
        want = module(torch.as_tensor(ref)).numpy()
        worst = float(np.max(np.abs(got - want)))
        if worst > 1e-9 * max(float(np.max(np.abs(want))), 1e-30):
            path.unlink(missing_ok=True)
            raise UserError(
                f"the ONNX model differs from G by {worst:.3g} at batch {b}; nothing was kept at {path}: report "
                f"this with your torch and onnxruntime versions, and use --generator G.pt2 meanwhile"
            )
