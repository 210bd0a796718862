"""Where a stage reports how far it is: an abstract sink, and the silent one the library defaults to.

The CLI draws a sink as a rich progress bar (`harmonicff.terminal`); a caller of the library passes its
own subclass, or nothing.
"""

from __future__ import annotations

import abc


class ProgressSink(abc.ABC):
    """Progress of one stage: `start`, any number of `advance`, `stop`; `log` for messages between."""

    @abc.abstractmethod
    def start(self, total: int, label: str, unit: str = "traj") -> None:
        """A task of `total` items of `unit` begins."""

    @abc.abstractmethod
    def advance(self, n: int = 1, **info) -> None:
        """`n` more items are done; `info` are figures to show beside the bar (a loss, an error)."""

    @abc.abstractmethod
    def stop(self) -> None:
        """The task has ended (done, or interrupted)."""

    @abc.abstractmethod
    def log(self, message: str) -> None:
        """A message for the user (a warning, what was excluded and why)."""


class SilentProgress(ProgressSink):
    """Reports nothing: the library's default."""

    def start(self, total: int, label: str, unit: str = "traj") -> None:
        pass

    def advance(self, n: int = 1, **info) -> None:
        pass

    def stop(self) -> None:
        pass

    def log(self, message: str) -> None:
        pass
