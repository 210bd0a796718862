"""The `harmonicff` app and what its commands share: the one error handler, the progress sink that
notices Ctrl-C, and the recipe and task arguments built from options (cli.py holds the commands)."""

from __future__ import annotations

import dataclasses
import functools
import inspect
import json
import signal
import typing
from pathlib import Path

import typer

from ._version import __version__
from .cli_options import ErrorGate, QuietOpt, StoreOpt
from .errors import UserError
from .recipes import load_recipe
from .store import Store
from .terminal import RichProgress as _RichProgress
from .terminal import err, labelled, made_from, out

app = typer.Typer(
    name="harmonicff",
    help="Data-driven steady-state feedforward design for unknown nonlinear plants.\n\n"
    "Example: harmonicff run --plant friction --scale quick",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help text is plain: rich markup would swallow "[samples]", "[dB]" and the like
)


def _print_version(value: bool) -> None:
    if value:
        out.print(f"harmonicff {__version__}", highlight=False)
        raise typer.Exit()


@app.callback()
def _global_options(
    version: bool = typer.Option(
        False, "--version", callback=_print_version, is_eager=True, help="print the version and exit"
    ),
) -> None:
    """Data-driven steady-state feedforward design for unknown nonlinear plants."""


_interrupted = False  # set by the first Ctrl-C of this process


def _on_sigint(signum, frame) -> None:
    """Ctrl-C: raise KeyboardInterrupt now, and remember it. Python drops an exception raised while a
    finaliser (__del__, a weakref callback) runs, so a Ctrl-C that lands there would be lost and the run
    would go on to exit 0; the next progress report raises it again."""
    global _interrupted
    _interrupted = True
    raise KeyboardInterrupt


RichProgress = functools.partial(_RichProgress, interrupted=lambda: _interrupted)


@dataclasses.dataclass(frozen=True)
class Session:
    """The artifact store and whether to draw progress: the option group every stage command takes."""

    store: StoreOpt = None
    quiet: QuietOpt = False

    def open(self) -> Store:
        """The store of `--store` (or $HARMONICFF_STORE, or ./.harmonicff)."""
        return Store(self.store)

    def progress(self) -> _RichProgress:
        """The progress sink: drawn unless `--quiet`, and noticing Ctrl-C."""
        return RichProgress(self.quiet)


def command(name: str | None = None, epilog: str | None = None):
    """Register a command whose body runs under the one error handler: UserError -> its message and its
    exit code (2); Ctrl-C -> a message and 130."""

    def register(fn):
        signature, groups = spread_groups(fn)

        @functools.wraps(fn)
        def guarded(**kwargs):
            signal.signal(signal.SIGINT, _on_sigint)
            for name, (group, fields) in groups.items():
                kwargs[name] = group(**{f: kwargs.pop(f) for f in fields})
            try:
                return fn(**kwargs)
            except UserError as exc:
                err.print(labelled("error:", "bold red", f" {exc}"), highlight=False)
                raise typer.Exit(exc.exit_code) from None
            except KeyboardInterrupt:
                err.print(
                    labelled(
                        "interrupted:", "bold yellow", " finished chunks are kept; rerun the same command to resume"
                    )
                )
                raise typer.Exit(130) from None

        guarded.__signature__ = signature
        return app.command(name, epilog=epilog)(guarded)

    return register


def spread_groups(fn) -> tuple[inspect.Signature, dict[str, tuple[type, list[str]]]]:
    """The signature typer reads for `fn`: each parameter annotated with an option group (a dataclass of
    option annotations, such as `Session` or `cli_options.Design`) replaced by the group's fields, and
    {parameter: (group, its field names)}."""
    hints = typing.get_type_hints(fn, include_extras=True)
    params, groups = [], {}
    for p in inspect.signature(fn).parameters.values():
        kind = hints.get(p.name, p.annotation)
        if not (isinstance(kind, type) and dataclasses.is_dataclass(kind)):
            params.append(p.replace(kind=inspect.Parameter.KEYWORD_ONLY, annotation=kind))
            continue
        fields = typing.get_type_hints(kind, include_extras=True)
        groups[p.name] = (kind, list(fields))
        params += [
            inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=f.default, annotation=fields[f.name])
            for f in dataclasses.fields(kind)
        ]
    return inspect.Signature(params), groups


def recipe_from(plant: str | None, recipe: Path | None, scale: str | None, samples=None, device=None, seed=None):
    """The recipe named by --plant or --recipe, with the command line's overrides."""
    if recipe is None and plant is None:
        raise UserError("name a case study with --plant friction|eha, or a recipe file with --recipe FILE")
    ov: dict = {}
    for section, name, value in (("excitation", "samples", samples), ("excitation", "seed", seed)):
        if value is not None:
            ov.setdefault(section, {})[name] = value
    if device is not None:
        ov["solver"] = {"device": device}
    return load_recipe(str(recipe) if recipe else plant, scale, ov)


def maybe_recipe(plant, recipe, scale):
    """A recipe only when the user names one; otherwise the stage takes its parent's recipe."""
    if recipe is None and scale is None:
        return None
    if plant is None and recipe is None:
        raise UserError("--scale needs --plant (or --recipe) to know which recipe to load")
    return recipe_from(plant, recipe, scale)[0]


def task_args(session: Session, design, recipe: Path | None) -> dict:
    """The arguments validate and refine share: the store, the recipe a user names to authorise a python
    plant recorded in the store (None if not given), the design (`cli_options.Design`) and the progress sink."""
    return {
        "store": session.open(),
        "recipe": load_recipe(str(recipe))[0] if recipe is not None else None,
        **design.selection(),
        "progress": session.progress(),
    }


def print_metrics(command_name: str, res, as_json: bool, text) -> None:
    """A task stage's result: JSON on stdout, or `text` and the key; the status line on stderr."""
    if as_json:
        out.print_json(json.dumps(dict(res.summary, key=res.artifact.key)))
    else:
        err.print(text, highlight=False)
    status = "cache hit" if res.cached else "built"
    err.print(
        labelled(
            command_name, "bold", f" {res.artifact.short} ({status}) in {res.seconds:.1f} s{made_from(res.artifact)}"
        ),
        highlight=False,
    )
    if not as_json:
        out.print(res.artifact.key, highlight=False)


def gate(metrics, max_error: ErrorGate | None) -> None:
    """`--max-error`: exit 1 (tracking worse than the gate) after the result was printed and stored; a
    passed gate says so too, in the report's unit, so a CI log shows what was checked."""
    if max_error is None:
        return
    limit, u = max_error.in_unit(metrics.unit), metrics.unit
    typed = "" if max_error.unit in (None, u) else f" ({max_error})"
    said = f" max |e| {metrics.max_abs_error:.4g} {u} on {metrics.reference}"
    if metrics.max_abs_error > limit:
        err.print(
            labelled("gate failed:", "bold red", f"{said} exceeds --max-error {limit:.6g} {u}{typed}"), highlight=False
        )
        raise typer.Exit(1)
    err.print(
        labelled("gate passed:", "bold green", f"{said} within --max-error {limit:.6g} {u}{typed}"), highlight=False
    )
