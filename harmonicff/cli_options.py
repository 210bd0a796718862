"""The options the harmonicff commands share, as typed annotations, and the parsers of their values."""

from __future__ import annotations

import math
from enum import Enum, StrEnum
from pathlib import Path
from typing import Annotated

import typer

from .errors import UserError
from .store import STAGES

StageName = Enum("StageName", {s: s for s in STAGES}, type=str)


class RigKind(StrEnum):
    """The rig `acquire` drives: the virtual rig in its own process, or the user's command."""

    virtual = "virtual"
    command = "command"


class SignalFormat(StrEnum):
    """How `excite --export` writes the signals: one CSV per signal, or one zarr table."""

    csv = "csv"
    zarr = "zarr"


def plant_params(items: list[str] | None) -> dict[str, float]:
    """--plant-param NAME=VALUE (repeatable) as a dict; UserError for anything else."""
    params = {}
    for item in items or []:
        name, sep, val = item.partition("=")
        try:
            params[name.strip()] = float(val)
        except ValueError:
            raise UserError(f"--plant-param {item!r}: give NAME=NUMBER, e.g. P_s=8e6") from None
        if not sep or not math.isfinite(params[name.strip()]):
            raise UserError(f"--plant-param {item!r}: give NAME=NUMBER with a finite number")
    return params


PlantOpt = Annotated[str | None, typer.Option("--plant", "-p", help="case study: friction or eha")]
RecipeOpt = Annotated[Path | None, typer.Option("--recipe", help="recipe TOML file (instead of --plant)")]
ScaleOpt = Annotated[str | None, typer.Option("--scale", "-s", help="recipe scale: quick, laptop, paper")]
StoreOpt = Annotated[Path | None, typer.Option("--store", help="artifact store folder (default ./.harmonicff)")]
FromOpt = Annotated[str | None, typer.Option("--from", help="parent artifact key (prefix); default: newest")]
QuietOpt = Annotated[bool, typer.Option(help="no progress output")]
JsonOpt = Annotated[bool, typer.Option("--json", help="print the metrics as JSON on stdout")]
SamplesOpt = Annotated[int | None, typer.Option(help="number of signals (overrides the recipe)")]
DeviceOpt = Annotated[str | None, typer.Option("--device", help="torch device: cpu or cuda")]
RefOpt = Annotated[str | None, typer.Option("--ref", help="named reference, e.g. sin10deg, square45mm")]
RefFileOpt = Annotated[Path | None, typer.Option("--ref-file", help="reference TOML file")]
SpecOpt = Annotated[
    Path | None, typer.Option("--plant-spec", help="recipe TOML describing the plant (or rig), grid and excitation")
]
PlantRecipeOpt = Annotated[
    Path | None,
    typer.Option(
        "--recipe",
        help='the recipe file of a python plant (kind = "python"): harmonicff imports a plant\'s code only from '
        "a recipe you name, never from the store; its plant must equal the one the artifact was made for",
    ),
]
