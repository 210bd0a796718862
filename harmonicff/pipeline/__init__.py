"""One module per stage. Each takes validated config and a Store and returns a StageResult."""

from .common import NullProgress, Progress, StageResult

__all__ = ["NullProgress", "Progress", "StageResult"]
