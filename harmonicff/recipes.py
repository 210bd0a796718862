"""Load a recipe (a `stages/*.toml` file) by plant name or path, apply a scale and CLI overrides.

A recipe file holds the paper's settings at top level and named scales under `[scales.NAME]`, each a
partial recipe deep-merged over the top level. `default_scale` names the scale used when none is asked.
"""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

from pydantic import ValidationError

from .errors import UserError
from .schemas import Recipe

PAPER_SCALE = "paper"


def stages_dir() -> Path:
    """The recipes shipped with the package (inside the wheel) or the repository's stages/ folder."""
    inside = Path(__file__).parent / "stages"
    if inside.is_dir():
        return inside
    return Path(__file__).resolve().parent.parent / "stages"


def builtin_recipes() -> list[str]:
    return sorted(p.stem for p in stages_dir().glob("*.toml"))


def deep_merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def format_validation_error(exc: ValidationError, source: str) -> str:
    lines = [f"{source}: invalid recipe:"]
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"] if not str(p).startswith("function-after"))
        msg = err["msg"].removeprefix("Value error, ")
        lines.append(f"  - {loc or '(recipe)'}: {msg}")
    return "\n".join(lines)


def read_toml(path: Path) -> dict:
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path}: malformed TOML ({exc}); fix the file and rerun") from None
    except OSError as exc:
        raise UserError(f"cannot read recipe {path}: {exc.strerror}") from None


def recipe_source(plant_or_path: str) -> Path:
    p = Path(plant_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise UserError(f"recipe file {p} does not exist")
        return p
    cand = stages_dir() / f"{plant_or_path}.toml"
    if not cand.is_file():
        raise UserError(
            f"unknown plant {plant_or_path!r}: valid plants are {', '.join(builtin_recipes())}, or give --recipe FILE"
        )
    return cand


def resolve_raw(raw: dict, scale: str | None, overrides: dict | None, source: str) -> tuple[dict, str]:
    scales = raw.pop("scales", {})
    default = raw.pop("default_scale", PAPER_SCALE)
    scale = scale or default
    if scale != PAPER_SCALE:
        if scale not in scales:
            raise UserError(f"{source}: unknown scale {scale!r}; valid scales: {', '.join([PAPER_SCALE, *scales])}")
        raw = deep_merge(raw, scales[scale])
    if overrides:
        raw = deep_merge(raw, overrides)
    return raw, scale


def load_recipe(plant_or_path: str, scale: str | None = None, overrides: dict | None = None) -> tuple[Recipe, str]:
    """Validated recipe and the scale applied. Refuses bad input with a UserError naming the field."""
    path = recipe_source(plant_or_path)
    raw, scale = resolve_raw(read_toml(path), scale, overrides, str(path))
    return validate_recipe(raw, str(path)), scale


def validate_recipe(raw: dict, source: str = "recipe") -> Recipe:
    try:
        return Recipe.model_validate(raw)
    except ValidationError as exc:
        raise UserError(format_validation_error(exc, source)) from None
