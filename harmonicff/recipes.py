"""Load a recipe (a `stages/*.toml` file) by plant name or path, apply a scale and CLI overrides.

A recipe file holds the paper's settings at top level and named scales under `[scales.NAME]`, each a
partial recipe deep-merged over the top level. `default_scale` names the scale used when none is asked.
"""

from __future__ import annotations

import copy
import math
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
    """The recipes shipped in stages/, by plant name."""
    return sorted(p.stem for p in stages_dir().glob("*.toml"))


def deep_merge(base: dict, over: dict) -> dict:
    """`base` with `over` merged into it, tables key by key (a scale over the top level)."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def format_validation_error(exc: ValidationError, source: str) -> str:
    """A pydantic ValidationError as one line per field: `dotted.path: what is wrong`."""
    lines = [f"{source}: invalid recipe:"]
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"] if not str(p).startswith("function-after"))
        msg = err["msg"].removeprefix("Value error, ")
        lines.append(f"  - {loc or '(recipe)'}: {msg}")
    return "\n".join(lines)


MAX_FILE_BYTES = 16 * 2**20  # a recipe or reference is a few kB; a larger "file" is not one


def read_text_file(path: Path, what: str, max_bytes: int = MAX_FILE_BYTES) -> str:
    """A user's text file; UserError naming the file for a folder, a device or link to one, a file larger
    than `max_bytes`, text that is not UTF-8, or one that cannot be read."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{what} {path} is a directory, not a file: give the file's path")
    try:
        if not path.is_file():
            raise UserError(f"{what} {path} does not exist or is not a regular file")
        if path.stat().st_size > max_bytes:
            raise UserError(f"{what} {path} is larger than {max_bytes >> 20} MiB: not a {what}")
        return path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise UserError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start}); save it as UTF-8") from None
    except OSError as exc:
        raise UserError(f"cannot read {what} {path}: {exc.strerror}") from None


def read_toml(path: Path, what: str = "recipe", max_bytes: int = MAX_FILE_BYTES, looks_like: str = "") -> dict:
    """A user's TOML file as a dict; UserError naming the file for anything unreadable (`read_text_file`).

    `looks_like`, if given, is a short example of the file, added to the message when it is no TOML (a
    CSV of samples given where a TOML reference is wanted, say)."""
    text = read_text_file(path, what, max_bytes)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        example = f"; a {what} is TOML, e.g. {looks_like}" if looks_like else ""
        raise UserError(f"{path}: malformed TOML ({exc}){example}; fix the file and rerun") from None


def recipe_source(plant_or_path: str) -> Path:
    """The recipe file a plant name or a path names; UserError if there is none."""
    p = Path(plant_or_path)
    if p.suffix == ".toml" or p.exists() or "/" in plant_or_path:
        if not p.exists():
            raise UserError(f"recipe file {p} does not exist")
        return p  # read_toml refuses a directory or anything else that is not a regular file
    cand = stages_dir() / f"{plant_or_path}.toml"
    if not cand.is_file():
        # the commands name the option that takes a file differently (excite, import and acquire said
        # "give --recipe FILE", an option they do not have); every --plant takes the file's path
        raise UserError(
            f"unknown plant {plant_or_path!r}: valid plants are {', '.join(builtin_recipes())}; for your own, give "
            "the path of its recipe TOML file (here, or as --recipe; excite, import and acquire: --plant-spec)"
        )
    return cand


def resolve_raw(raw: dict, scale: str | None, overrides: dict | None, source: str) -> tuple[dict, str]:
    """The raw recipe with the scale's tables and the overrides merged in, and the scale applied."""
    raw = dict(raw)
    scales = raw.pop("scales", {})
    default = raw.pop("default_scale", PAPER_SCALE)
    if not isinstance(scales, dict) or not all(isinstance(v, dict) for v in scales.values()):
        raise UserError(f"{source}: scales must be a table of tables ([scales.NAME] sections), got {scales!r:.80}")
    if not isinstance(default, str):
        raise UserError(f"{source}: default_scale must be the name of a scale (a string), got {default!r:.80}")
    scale = scale or default
    if scale != PAPER_SCALE:
        if scale not in scales:
            raise UserError(f"{source}: unknown scale {scale!r}; valid scales: {', '.join([PAPER_SCALE, *scales])}")
        raw = deep_merge(raw, scales[scale])
    if overrides:
        raw = deep_merge(raw, overrides)
    return raw, scale


def load_recipe(plant_or_path: str, scale: str | None = None, overrides: dict | None = None) -> tuple[Recipe, str]:
    """Validated recipe and the scale applied. Refuses bad input with a UserError naming the field.

    This is the one place a recipe comes from a file the user names, so it is the one place whose
    python plant (`kind = "python"`) may be imported: it is marked as user-named, built once to check
    the plant protocol and the RK4 step limits, and stages build it again only from this object.
    """
    path = recipe_source(plant_or_path)
    raw, scale = resolve_raw(read_toml(path), scale, overrides, str(path))
    try:
        recipe = validate_recipe(raw, str(path))
    except UserError:
        _step_limit_first(raw, str(path))  # a step beyond RK4's limit is the cause of the other errors: say it
        raise
    if recipe.plant.kind == "python":
        recipe.plant._user_named = True
    check_step_limits(recipe, str(path))
    return recipe, scale


def _step_limit_first(raw: dict, source: str) -> None:
    """Raise the RK4 step-limit error for a raw recipe whose built-in plant and solver.dt_s parse."""
    from pydantic import TypeAdapter

    from .schemas import Plant

    try:
        plant = TypeAdapter(Plant).validate_python(raw["plant"])
        dt = float(raw["solver"]["dt_s"])
    except (KeyError, TypeError, ValueError):
        return
    if plant.kind in ("friction", "eha"):
        refuse_unstable_steps(source, _rk4_limit(plant, source), [("solver.dt_s makes the step", dt, "lower dt_s")])


def _rk4_limit(plant, source: str) -> float:
    """The plant's largest RK4-stable step at rest [s] (builds the plant: a python one only if user-named)."""
    from .plants import build_plant

    try:
        return build_plant(plant).rk4_stable_dt()
    except UserError as exc:
        raise UserError(f"{source}: plant: {exc}") from None
    except Exception as exc:  # the plant's own derivative failed under autograd at rest
        raise UserError(f"{source}: plant: linearising at rest (for the RK4 step limit) raised {exc!r}") from None


def refuse_unstable_steps(source: str, dt_max: float, steps: list[tuple[str, float, str]]) -> None:
    """UserError for the first (what, step [s], fix) whose step exceeds dt_max."""
    for name, dt, fix in steps:
        if dt > dt_max:
            raise UserError(
                f"{source}: invalid recipe:\n  - {name} {dt:g} s, too large for RK4 on this plant: "
                f"its fastest linearised mode needs dt < {dt_max:.3g} s; {fix}"
            )


def check_step_limits(recipe: Recipe, source: str = "recipe") -> None:
    """Refuse RK4 steps (solver, presettling, validation) beyond the plant's stability limit at rest.

    Builds the plant (a user's python plant only when it is user-named), so it runs where a recipe is
    loaded, not inside the schema.
    """
    if recipe.plant.kind == "rig":
        return
    sol = recipe.solver
    steps = [("solver.dt_s makes the step", sol.dt_s, "lower dt_s")]
    if sol.presettle_factor > 1:
        c = sol.presettle_factor
        steps.append((f"solver.presettle_factor ({c}) makes the coarse step", c * sol.dt_s, "lower presettle_factor"))
    if recipe.validation.dt_s is not None:
        steps.append(("validation.dt_s makes the step", recipe.validation.dt_s, "lower validation.dt_s"))
    refuse_unstable_steps(source, _rk4_limit(recipe.plant, source), steps)


def validate_recipe(raw: dict, source: str = "recipe") -> Recipe:
    """A Recipe from raw data (validated as data: no plant is built); UserError naming each bad field."""
    try:
        return Recipe.model_validate(raw)
    except ValidationError as exc:
        raise UserError(format_validation_error(exc, source)) from None


def with_plant_overrides(recipe: Recipe, overrides: dict[str, float], flag: str = "--plant-param") -> Recipe:
    """The recipe with some plant parameters changed (refused if a name is not a plant parameter, or a
    value not one the plant takes: the message names `flag`, the option the user typed them with)."""
    if not overrides:
        return recipe
    fields = set(type(recipe.plant).model_fields) - {"kind"}
    bad = sorted(set(overrides) - fields)
    if bad:
        raise UserError(
            f"{flag}: unknown plant parameter(s) {bad} for plant {recipe.plant.kind!r}; valid: {sorted(fields)}"
        )
    raw = recipe.model_dump(mode="json")
    raw["plant"].update(overrides)
    out = validate_recipe(raw, flag)
    if getattr(recipe.plant, "_user_named", False):
        out.plant._user_named = True
    check_step_limits(out, flag)
    return out


def plant_params(items: list[str] | None, flag: str = "--plant-param") -> dict[str, float]:
    """NAME=VALUE items of a repeatable option (`flag`: --plant-param, --prior-param) as a dict; UserError
    for anything else."""
    params = {}
    for item in items or []:
        name, sep, val = item.partition("=")
        try:
            params[name.strip()] = float(val)
        except ValueError:
            raise UserError(f"{flag} {item!r}: give NAME=NUMBER, e.g. P_s=8e6") from None
        if not sep or not math.isfinite(params[name.strip()]):
            raise UserError(f"{flag} {item!r}: give NAME=NUMBER with a finite number")
    return params
