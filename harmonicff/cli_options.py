"""The options the harmonicff commands share, as typed annotations, and the parsers of their values."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, fields
from enum import Enum, StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from .errors import UserError
from .results import REFINE_MATCHES
from .store import STAGES
from .units import factor, unit

if TYPE_CHECKING:
    from .adapters import RigAdapter

StageName = Enum("StageName", {s: s for s in STAGES}, type=str)


class ExportFormat(StrEnum):
    """The waveform file export writes (the C header is always written beside it)."""

    csv = "csv"
    mat = "mat"


class RigKind(StrEnum):
    """The rig `acquire` drives: the virtual rig in its own process, or the user's command."""

    virtual = "virtual"
    command = "command"
    opcua = "opcua"


# what refine's trials drive down (`run_refine(match=...)`): the members are `results.REFINE_MATCHES`
RefineMatch = StrEnum("RefineMatch", {m.replace("-", "_"): m for m in REFINE_MATCHES})


DURATION_UNITS = {"s": 1.0, "sec": 1.0, "min": 60.0, "m": 60.0, "h": 3600.0, "hr": 3600.0, "d": 86400.0}


def duration_s(text: str | None) -> float | None:
    """A duration such as '1h', '15min', '90s', '2.5h' or a plain number of seconds, in seconds."""
    if text is None:
        return None
    t = text.strip().lower()
    unit = next((u for u in sorted(DURATION_UNITS, key=len, reverse=True) if t.endswith(u)), "")
    try:
        value = float(t[: len(t) - len(unit)] if unit else t)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise UserError(f"--budget {text!r}: give a rig time such as 1h, 15min or 900s (a number > 0 with a unit)")
    return value * DURATION_UNITS.get(unit, 1.0)


class SignalFormat(StrEnum):
    """How `excite --export` writes the signals: one CSV per signal, or one zarr table."""

    csv = "csv"
    zarr = "zarr"


PlantOpt = Annotated[str | None, typer.Option("--plant", "-p", help="case study: friction or eha")]
RecipeOpt = Annotated[Path | None, typer.Option("--recipe", help="recipe TOML file (instead of --plant)")]
ScaleOpt = Annotated[
    str | None,
    typer.Option("--scale", "-s", help="recipe scale: paper or the recipe's [scales.NAME] (quick, laptop, rig, …)"),
]


def _folder(value: str | None) -> Path | None:
    """A folder harmonicff writes into (--store, excite --export, acquire --folder): an empty value is
    refused, not read as the current folder: it is what `--store "$STORE"` gives with STORE unset, and
    the stages would write their folders into the working directory."""
    if value is not None and not value.strip():
        raise typer.BadParameter("is empty: give a folder (is a variable in your script unset?)")
    return None if value is None else Path(value)


def folder_option(name: str, help: str, **more) -> typer.models.OptionInfo:
    """A typer option for a folder harmonicff writes into, refusing an empty value (`_folder`)."""
    return typer.Option(name, callback=_folder, metavar="<path>", help=help, **more)


StoreOpt = Annotated[
    str | None,
    folder_option(
        "--store", "artifact store folder (default ./.harmonicff)", envvar="HARMONICFF_STORE", show_envvar=True
    ),
]
FromOpt = Annotated[str | None, typer.Option("--from", help="parent artifact key (prefix); default: newest")]
QuietOpt = Annotated[bool, typer.Option(help="no progress output")]


@dataclass(frozen=True)
class ErrorGate:
    """--max-error as given: a number and, if typed with it, its unit (None: the unit validate reports)."""

    value: float
    unit: str | None = None

    def in_unit(self, report_unit: str) -> float:
        """The gate in the report's unit; UserError for a unit of another dimension."""
        return self.value if self.unit is None else self.value * factor(self.unit, report_unit, "--max-error")

    def __str__(self) -> str:
        return f"{self.value:g}" + ("" if self.unit is None else f" {self.unit}")


_GATE = re.compile(r"\s*([+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)\s*(\S.*?)?\s*")


def _gate_value(value: str | None) -> ErrorGate | None:
    """--max-error: a finite number >= 0, with a unit or without (NaN failed the old `min` with "greater
    than or equal to 0", and inf made a gate that can never fail)."""
    if value is None:
        return None
    m = _GATE.fullmatch(value)
    number = float(m.group(1)) if m else math.nan
    if not (math.isfinite(number) and number >= 0):
        raise typer.BadParameter(
            f"give a finite number >= 0, in the unit validate reports (deg, mm) or with its unit (50um, 0.002rad), "
            f"got {value!r}"
        )
    if m.group(2) is not None:
        try:
            unit(m.group(2), "--max-error")
        except UserError as exc:
            raise typer.BadParameter(str(exc)) from None
    return ErrorGate(number, m.group(2))


MaxErrorOpt = Annotated[
    ErrorGate | None,
    typer.Option(
        parser=_gate_value,
        metavar="X[UNIT]",
        help="CI gate: exit 1 when the steady-state max |e| exceeds X, in the unit validate reports (deg, mm) "
        "or in the unit typed with it (--max-error 50um)",
    ),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="print the metrics as JSON on stdout")]
SamplesOpt = Annotated[int | None, typer.Option(help="number of signals (overrides the recipe)")]
DeviceOpt = Annotated[str | None, typer.Option("--device", help="torch device: cpu or cuda")]
RefOpt = Annotated[str | None, typer.Option("--ref", help="named reference, e.g. sin10deg, square45mm")]
RefFileOpt = Annotated[
    Path | None, typer.Option("--ref-file", help="reference file: TOML, or a t_s,y_<unit> CSV of one period")
]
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

# acquire: the rig and the campaign
RigOpt = Annotated[RigKind, typer.Option(help="virtual (the physics model in its own process), command or opcua")]
TrialRigOpt = Annotated[
    RigKind | None, typer.Option("--rig", help="play the trials on this rig (default: the physics plant)")
]
RigCommandOpt = Annotated[
    str | None, typer.Option(help="with --rig command: the command that plays FOLDER ({folder} is replaced)")
]
EndpointOpt = Annotated[str | None, typer.Option(help="with --rig opcua: the server, e.g. opc.tcp://10.0.0.5:4840")]
TimeoutOpt = Annotated[float, typer.Option(help="seconds the rig may take for one batch")]
SnrOpt = Annotated[float | None, typer.Option(help="virtual rig: white noise on y [dB]")]


def rig_adapter(
    kind: str,
    *,
    command: str | None = None,
    endpoint: str | None = None,
    timeout_s: float = 3600.0,
    snr_db: float | None = 30.0,
) -> RigAdapter:
    """The adapter `acquire --rig KIND` drives: 'virtual', 'command' (with `command`) or 'opcua' (with
    `endpoint`); UserError for a kind given the other's settings."""
    if (kind == "command") != (command is not None):
        raise UserError("--rig-command goes with --rig command (and --rig command needs it): 'your command {folder}'")
    if (kind == "opcua") != (endpoint is not None):
        raise UserError("--endpoint goes with --rig opcua (and --rig opcua needs it): opc.tcp://HOST:PORT")
    from .adapters import CommandAdapter, virtual_adapter

    if kind == "virtual":
        return virtual_adapter(snr_db, timeout_s=timeout_s, chains="auto")
    if kind == "command":
        return CommandAdapter(command, timeout_s)
    if kind == "opcua":
        from .opcua import OpcUaAdapter

        return OpcUaAdapter(endpoint, timeout_s=timeout_s)
    raise UserError(f"unknown rig {kind!r}: use virtual, command or opcua")


# ---------------------------------------------------------------------------------- option groups
# A command parameter annotated with one of these dataclasses stands for the group's options on the
# command line (`cli_app.command` spreads them into the signature typer reads, and gathers them back;
# `cli_app.Session` is the one whose methods need the app).
@dataclass(frozen=True)
class Design:
    """Which feedforward design a task command (validate, refine, export) works on: the reference and
    the artifact it comes from."""

    ref: RefOpt = None
    ref_file: RefFileOpt = None
    from_: FromOpt = None
    plant: PlantOpt = None

    def selection(self) -> dict:
        """The keywords of `run_validate`, `run_refine` and `run_export` that name the design."""
        return {"ref_name": self.ref, "ref_file": self.ref_file, "from_key": self.from_, "plant": self.plant}


@dataclass(frozen=True)
class RigSettings:
    """How to reach the rig of `--rig`, and what the virtual rig adds."""

    rig_command: RigCommandOpt = None
    endpoint: EndpointOpt = None
    timeout: TimeoutOpt = 3600.0
    snr: SnrOpt = 30.0

    def given(self) -> list[str]:
        """The options set to other than their defaults: on a command run without --rig they do nothing."""
        return [f"--{f.name.replace('_', '-')}" for f in fields(self) if getattr(self, f.name) != f.default]

    def adapter(self, kind: RigKind) -> RigAdapter:
        """The adapter for `--rig KIND` with these settings (`rig_adapter`)."""
        if kind is not RigKind.virtual and "--snr" in self.given():
            raise UserError(
                "--snr sets the virtual rig's output noise; a command or OPC UA rig has its own: leave it out"
            )
        return rig_adapter(
            kind.value, command=self.rig_command, endpoint=self.endpoint, timeout_s=self.timeout, snr_db=self.snr
        )
