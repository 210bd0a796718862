"""Units with dimensions: the one table references, recordings and plants are converted through.

A unit is a name, a dimension and its factor to the SI unit of that dimension. A value in one unit is
converted to another only when both have the same dimension; anything else is refused naming both units,
so a reference in mm on an angle plant is an error rather than 0.01 rad.

(We keep a table instead of depending on pint: the set a rig or reference uses is small, and pint's
parser accepts expressions such as "2*mm" or "mm**2/s" that a unit field should refuse.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import UserError


@dataclass(frozen=True)
class Unit:
    """A unit of the table: its dimension and its factor to SI."""

    name: str
    dimension: str
    to_si: float  # value [SI] = value [unit] * to_si


PREFIXES = {"n": 1e-9, "u": 1e-6, "m": 1e-3, "c": 1e-2, "k": 1e3, "M": 1e6}

# dimension: its SI unit, the prefixes rigs and references use with it, and other names with their factor
_DIMENSIONS: dict[str, tuple[str, str, dict[str, float]]] = {
    "angle": (
        "rad",
        "mu",
        {"deg": math.pi / 180, "degree": math.pi / 180, "degrees": math.pi / 180, "°": math.pi / 180},
    ),
    "length": ("m", "cmun", {}),
    "voltage": ("V", "mk", {}),
    "current": ("A", "mu", {}),
    "force": ("N", "mk", {}),
    "torque": ("N m", "", {"Nm": 1.0}),
    "pressure": ("Pa", "kM", {"bar": 1e5}),
    "time": ("s", "m", {}),
}
_TABLE: dict[str, tuple[str, float]] = {}
for _dim, (_si, _prefixes, _others) in _DIMENSIONS.items():
    _TABLE[_si] = (_dim, 1.0)
    _TABLE.update({p + _si: (_dim, PREFIXES[p]) for p in _prefixes})
    _TABLE.update({name: (_dim, k) for name, k in _others.items()})
# both micro signs people type (U+00B5 and the Greek U+03BC) spell the "u" prefix
for _name, _v in list(_TABLE.items()):
    if _name.startswith("u"):
        _TABLE["\u00b5" + _name[1:]] = _v
        _TABLE["\u03bc" + _name[1:]] = _v

UNITS: dict[str, Unit] = {name: Unit(name, dim, k) for name, (dim, k) in _TABLE.items()}


def known() -> str:
    """The unit names, for messages."""
    return ", ".join(n for n in UNITS if n.isascii())


def unit(name, what: str) -> Unit:
    """The unit called `name`; UserError naming `what` (the field or file) if it is not one."""
    if not isinstance(name, str) or name.strip() not in UNITS:
        raise UserError(f"{what}: unknown unit {name!r:.40}; use one of {known()}")
    return UNITS[name.strip()]


def factor(from_unit, to_unit, what: str) -> float:
    """Multiplier that turns values in `from_unit` into `to_unit`; UserError if the dimensions differ.
    The same spelling on both sides is 1 even for a unit the table lacks (a python plant's own)."""
    if isinstance(from_unit, str) and from_unit == to_unit:
        return 1.0
    a, b = unit(from_unit, what), unit(to_unit, f"{what} (the plant's unit)")
    if a.dimension != b.dimension:
        raise UserError(
            f"{what} is in {a.name!r} ({a.dimension}) but the plant's is {b.name!r} ({b.dimension}): "
            f"{a.dimension} cannot be converted to {b.dimension}; give the values in {b.name!r} or another "
            f"{b.dimension} unit"
        )
    return a.to_si / b.to_si


DISPLAY_SCALE_TOLERANCE = 1e-3  # relative: 57.3 for rad -> deg passes, a factor of 1000 or 57 does not


def display_scale_between(output_unit: str, display_unit: str) -> float | None:
    """y[display] / y[output] for two units of the table with the same dimension; None where either is
    not in the table (a python plant's own unit) or their dimensions differ."""
    a, b = UNITS.get(output_unit), UNITS.get(display_unit)
    if a is None or b is None or a.dimension != b.dimension:
        return None
    return a.to_si / b.to_si


def check_display(output_unit: str, display_unit: str, display_scale: float) -> None:
    """ValueError unless a plant's reports are in the unit they say: the output in an SI unit, the
    display unit of the output's dimension, and display_scale the factor between the two (within 0.1 %).
    Units outside the table (a python plant's own) are taken as given."""
    if not (isinstance(display_scale, int | float) and math.isfinite(display_scale) and display_scale > 0):
        raise ValueError(f"display_scale must be a finite number > 0, got {display_scale!r}")
    out, shown = UNITS.get(output_unit), UNITS.get(display_unit or output_unit)
    if out is not None and out.to_si != 1.0:
        si = next(u.name for u in UNITS.values() if u.dimension == out.dimension and u.to_si == 1.0)
        raise ValueError(
            f"output_unit must be the SI unit of its dimension ({si!r} for {out.dimension}), got "
            f"{output_unit!r}: harmonicff computes in SI; set display_unit = {output_unit!r} for reports"
        )
    if out is None or shown is None:
        return
    if shown.dimension != out.dimension:
        raise ValueError(
            f"display_unit {shown.name!r} ({shown.dimension}) is not a unit of the output's dimension "
            f"({output_unit!r}, {out.dimension})"
        )
    want = display_scale_between(output_unit, shown.name)
    if not math.isclose(display_scale, want, rel_tol=DISPLAY_SCALE_TOLERANCE):
        raise ValueError(
            f"display_scale {display_scale:.10g} does not turn {output_unit!r} into {shown.name!r}: that takes "
            f"{want:.10g}. Every report would show values {display_scale / want:.4g} times the true ones in "
            f"{shown.name!r}; leave display_scale out (it follows from the units) or set it to {want:.10g}"
        )
