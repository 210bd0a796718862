"""harmonicff: data-driven steady-state feedforward for unknown nonlinear plants.

The public API: load a recipe, run stages against a store, read their results.
"""

from ._version import __version__
from .errors import IntegrityError, UserError  # noqa: E402
from .recipes import load_recipe  # noqa: E402
from .schemas import Recipe  # noqa: E402
from .store import Artifact, Store  # noqa: E402

__all__ = ["Artifact", "IntegrityError", "Recipe", "Store", "UserError", "__version__", "load_recipe"]
