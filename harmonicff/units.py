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


_TABLE: dict[str, tuple[str, float]] = {
    "rad": ("angle", 1.0),
    "mrad": ("angle", 1e-3),
    "urad": ("angle", 1e-6),
    "deg": ("angle", math.pi / 180),
    "degree": ("angle", math.pi / 180),
    "degrees": ("angle", math.pi / 180),
    "°": ("angle", math.pi / 180),
    "m": ("length", 1.0),
    "cm": ("length", 1e-2),
    "mm": ("length", 1e-3),
    "um": ("length", 1e-6),
    "nm": ("length", 1e-9),
    "V": ("voltage", 1.0),
    "mV": ("voltage", 1e-3),
    "kV": ("voltage", 1e3),
    "A": ("current", 1.0),
    "mA": ("current", 1e-3),
    "uA": ("current", 1e-6),
    "N": ("force", 1.0),
    "mN": ("force", 1e-3),
    "kN": ("force", 1e3),
    "N m": ("torque", 1.0),
    "Nm": ("torque", 1.0),
    "Pa": ("pressure", 1.0),
    "kPa": ("pressure", 1e3),
    "MPa": ("pressure", 1e6),
    "bar": ("pressure", 1e5),
    "s": ("time", 1.0),
    "ms": ("time", 1e-3),
}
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
