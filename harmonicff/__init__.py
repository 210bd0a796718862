"""harmonicff: data-driven steady-state feedforward for unknown nonlinear plants.

The public API: load a recipe, run stages against a store and read their typed results, train a
surrogate on arrays in memory, design the input for a reference (`harmonicff.api` documents it). The
stage functions are imported on first use, so `import harmonicff` stays light (no torch).
"""

from ._exports import API as _API
from ._version import __version__
from .errors import IntegrityError, UserError  # noqa: E402
from .recipes import load_recipe  # noqa: E402
from .schemas import Recipe  # noqa: E402
from .store import Artifact, Store  # noqa: E402

__all__ = ["Artifact", "IntegrityError", "Recipe", "Store", "UserError", "__version__", "load_recipe", *_API]


def __getattr__(name: str):
    if name in _API:
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'harmonicff' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
