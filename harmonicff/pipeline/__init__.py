"""One module per stage. Each takes validated config and a Store and returns a StageResult."""

from .lifecycle import StageResult, StageSpec, run_stage

__all__ = ["StageResult", "StageSpec", "run_stage"]
