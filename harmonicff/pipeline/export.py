"""export: the feedforward for a controller: one period of u(t) at a sample rate (CSV and a C header of
a lookup table), and optionally G with its constraint layer as TorchScript (reference coefficients in,
input coefficients out), for use without harmonicff."""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import UserError
from ..modelio import load_generator, load_surrogate
from ..objective import feature_weights
from ..polish import polish
from ..spectral import synthesis_matrix
from ..store import Store
from .common import data_units, holds_store
from .task import Task, resolve_task


@dataclass
class Exported:
    """What export wrote: the waveform CSV, the C header, G's file, the samples and the input [packed features]."""

    waveform_csv: Path
    header: Path
    generator: Path | None
    samples: int
    source: str
    u_features: np.ndarray


MAX_SAMPLES = 1_000_000  # one period; a controller's table is kB, and 1e6 rows is already a 40 MB CSV
SAFE = re.compile(r"[^A-Za-z0-9 _.,:+=()/-]")


def c_comment_text(text: str, limit: int = 120) -> str:
    """Text that is safe inside a C block comment: a fixed alphabet without `*`, newline or `?`, so it
    cannot close the comment, start a directive or form a trigraph."""
    return SAFE.sub("_", str(text))[:limit]


def headline_input(task: Task) -> np.ndarray:
    """The input validate reports for a task: its refine artifact's, else G polished through F."""
    if task.refined is not None:
        return np.asarray(json.loads(task.refined.file("report.json").read_text())["u_features"])
    recipe, ref = task.recipe, task.reference
    gen, _ = load_generator(task.generator.file("model.pt"))
    with torch.no_grad():
        u = gen(torch.as_tensor(ref.features[None, :])).numpy()[0]
    if recipe.validation.polish:
        sur, sp = load_surrogate(task.surrogate.file("model.pt"))
        w = feature_weights(recipe.grid.harmonics, recipe.generator.bin_weights)
        scale = float(sp["display_scale"])
        u = polish(sur, gen, ref.features[None, :], w, scale, recipe.validation.polish_iterations)[0][0]
    return u


def check_out_path(out: Path) -> Path:
    """The CSV path to write; UserError for a directory or a folder that cannot be written."""
    out = Path(out)
    if out.is_dir() or str(out).endswith(os.sep):
        raise UserError(f"--out {out} is a directory: give a file name, e.g. {out / 'u.csv'}")
    csv_path = out if out.suffix == ".csv" else out.with_suffix(".csv")
    for p in (csv_path, csv_path.with_suffix(".h")):
        if p.is_dir():
            raise UserError(f"--out: {p} is a directory: give another file name")
    try:
        csv_path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {out}: cannot create folder {csv_path.parent} ({exc.strerror})") from None
    if not os.access(csv_path.parent, os.W_OK):
        raise UserError(f"--out {out}: folder {csv_path.parent} is not writable")
    return csv_path


@holds_store
def run_export(
    store: Store,
    *,
    out: Path,
    rate_hz: float,
    ref_name: str | None = None,
    ref_file=None,
    from_key: str | None = None,
    plant: str | None = None,
    generator_out: Path | None = None,
) -> Exported:
    """Write one period of the feedforward input for a reference as a CSV and a C header.

    Parameters
    ----------
    out : the CSV path (the .h header goes beside it)
    rate_hz : the controller's sample rate [Hz]; must give a whole number of samples per period
    ref_name, ref_file : the reference, by name or as a TOML file (exactly one)
    from_key : a generator, or a refine artifact whose input is exported (default: the newest generator)
    generator_out : also write G as TorchScript here

    Returns
    -------
    Exported : the files written and the input [input unit, packed features]"""
    if (ref_name is None) == (ref_file is None):
        raise UserError("give exactly one of --ref NAME or --ref-file FILE (the task whose waveform is exported)")
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise UserError(f"--rate must be a finite sample rate > 0 [Hz], got {rate_hz}")
    csv_path = check_out_path(out)
    task = resolve_task(store, from_key=from_key, plant=plant, ref_name=ref_name, ref_file=ref_file)
    recipe = task.recipe
    input_unit = data_units(task.root)[0]
    u = headline_input(task)
    src = task.refined or task.generator
    n = rate_hz * recipe.grid.period_s
    if n > MAX_SAMPLES:
        raise UserError(
            f"--rate {rate_hz:g} Hz gives {n:.6g} samples per period, more than {MAX_SAMPLES:,}: a controller "
            f"plays one period from a table; use a lower rate"
        )
    if abs(n - round(n)) > 1e-9 * max(n, 1):
        raise UserError(
            f"--rate {rate_hz:g} Hz does not give a whole number of samples per period "
            f"({recipe.grid.period_s:g} s): use a multiple of f0 = {recipe.grid.f0_hz:g} Hz, "
            f"e.g. {round(max(n, 1)) * recipe.grid.f0_hz:g} Hz"
        )
    n = int(round(n))
    if n < 2 * recipe.grid.harmonics + 2:
        raise UserError(
            f"--rate {rate_hz:g} Hz is below twice the highest grid frequency; use at least "
            f"{(2 * recipe.grid.harmonics + 2) * recipe.grid.f0_hz:g} Hz"
        )
    t = np.arange(n) / rate_hz
    wave = synthesis_matrix(recipe.grid.harmonics, 2 * np.pi * recipe.grid.f0_hz * t) @ u
    try:
        with open(csv_path, "w") as fh:
            fh.write("t_s,u\n")
            for ti, x in zip(t, wave, strict=True):
                fh.write(f"{ti:.12g},{x:.17g}\n")
        hdr = csv_path.with_suffix(".h")
        name = "harmonicff_u"
        body = ",\n  ".join(", ".join(f"{x:.9e}f" for x in wave[i : i + 6]) for i in range(0, n, 6))
        hdr.write_text(
            f"/* Feedforward input from harmonicff ({src.stage} {src.short}), plant {c_comment_text(recipe.name)}.\n"
            f" * One period of u(t) [{c_comment_text(input_unit, 20)}], {n} samples at {rate_hz:g} Hz "
            f"(period {recipe.grid.period_s:g} s).\n"
            f" * Play it cyclically, sample k at t = k / {rate_hz:g} s. */\n"
            f"#ifndef HARMONICFF_U_H\n#define HARMONICFF_U_H\n"
            f"#define HARMONICFF_U_LEN {n}\n#define HARMONICFF_SAMPLE_RATE_HZ {rate_hz:.17g}\n"
            f"static const float {name}[HARMONICFF_U_LEN] = {{\n  {body}\n}};\n#endif\n"
        )
    except OSError as exc:
        raise UserError(f"--out {out}: cannot write {exc.filename} ({exc.strerror})") from None
    gpath = None
    if generator_out is not None:
        gpath = export_generator(task.generator, Path(generator_out))
    return Exported(csv_path, hdr, gpath, n, f"{src.stage}/{src.short}", u)


class _Scripted(torch.nn.Module):
    def __init__(self, gen):
        super().__init__()
        self.gen = gen

    def forward(self, ref: torch.Tensor) -> torch.Tensor:
        return self.gen(ref)


def export_generator(gen_art, path: Path) -> Path:
    """G with its constraint layer as TorchScript: (B, 2H+1) reference features [SI] -> input features."""
    gen, _ = load_generator(gen_art.file("model.pt"))
    example = torch.zeros(3, gen.constraint.synth.shape[1], dtype=torch.float64)
    example[:, 1] = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    with torch.no_grad():
        traced = torch.jit.trace(_Scripted(gen), (example,), check_trace=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    traced.save(str(path))
    return path
