"""export: the feedforward for a controller: one period of u(t) at a sample rate (CSV and a C header of
a lookup table), and optionally G with its constraint layer as TorchScript (reference coefficients in,
input coefficients out), for use without harmonicff."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import UserError
from ..modelio import load_generator, load_surrogate
from ..objective import feature_weights
from ..plants import build_plant
from ..polish import polish
from ..references import named_reference, reference_from_file
from ..spectral import synthesis_matrix
from ..store import Store
from .common import parent_artifact, recipe_of


@dataclass
class Exported:
    waveform_csv: Path
    header: Path
    generator: Path | None
    samples: int
    source: str
    u_features: np.ndarray


def headline_input(store: Store, from_key: str | None, plant: str | None, ref):
    """The input validate reports for a reference: a refine artifact's, else G polished through F."""
    if from_key and store.resolve(from_key).stage == "refine":
        art = parent_artifact(store, "refine", from_key, plant)
        gen_art = parent_artifact(store, "generator", art.manifest["parents"]["generator"], plant)
        return np.asarray(json.loads(art.file("report.json").read_text())["u_features"]), art, gen_art
    gen_art = parent_artifact(store, "generator", from_key, plant)
    recipe = recipe_of(gen_art)
    gen, _ = load_generator(gen_art.file("model.pt"))
    with torch.no_grad():
        u = gen(torch.as_tensor(ref(recipe).features[None, :])).numpy()[0]
    if recipe.validation.polish:
        sur_art = parent_artifact(store, "surrogate", gen_art.manifest["parents"]["surrogate"], plant)
        sur, sp = load_surrogate(sur_art.file("model.pt"))
        w = feature_weights(recipe.grid.harmonics, recipe.generator.bin_weights)
        u = polish(
            sur, gen, ref(recipe).features[None, :], w, float(sp["display_scale"]), recipe.validation.polish_iterations
        )[0][0]
    return u, gen_art, gen_art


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
    if (ref_name is None) == (ref_file is None) and generator_out is None:
        raise UserError("give --ref NAME or --ref-file FILE (and/or --generator FILE)")

    def ref(recipe):
        return (
            named_reference(recipe.plant.kind, ref_name, recipe.grid)
            if ref_name
            else reference_from_file(ref_file, recipe.grid)
        )

    u, src, gen_art = headline_input(store, from_key, plant, ref)
    recipe = recipe_of(gen_art)
    n = rate_hz * recipe.grid.period_s
    if rate_hz <= 0 or abs(n - round(n)) > 1e-9 * max(n, 1):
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
    unit = build_plant(recipe.plant).input_unit
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    csv_path = out if out.suffix == ".csv" else out.with_suffix(".csv")
    with open(csv_path, "w") as fh:
        fh.write("t_s,u\n")
        for ti, x in zip(t, wave, strict=True):
            fh.write(f"{ti:.12g},{x:.17g}\n")
    hdr = csv_path.with_suffix(".h")
    name = "harmonicff_u"
    body = ",\n  ".join(", ".join(f"{x:.9e}f" for x in wave[i : i + 6]) for i in range(0, n, 6))
    hdr.write_text(
        f"/* Feedforward input from harmonicff ({src.stage} {src.short}), plant {recipe.name}.\n"
        f" * One period of u(t) [{unit}], {n} samples at {rate_hz:g} Hz (period {recipe.grid.period_s:g} s).\n"
        f" * Play it cyclically, sample k at t = k / {rate_hz:g} s. */\n"
        f"#ifndef HARMONICFF_U_H\n#define HARMONICFF_U_H\n"
        f"#define HARMONICFF_U_LEN {n}\n#define HARMONICFF_SAMPLE_RATE_HZ {rate_hz:.17g}\n"
        f"static const float {name}[HARMONICFF_U_LEN] = {{\n  {body}\n}};\n#endif\n"
    )
    gpath = None
    if generator_out is not None:
        gpath = export_generator(gen_art, Path(generator_out))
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
