"""The progress bar on stderr while the axis moves."""

from __future__ import annotations

import sys
from typing import Any

import click


class Progress:
    """A progress bar on stderr while the axis moves (quiet when stderr is not a terminal).

    Called as ``progress(label, done, total)`` (a
    :data:`tuner.commissioning.identify.Progress`); a new label starts a new bar.
    Use as a context manager so that a bar left open is closed.
    """

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled and sys.stderr.isatty()
        self._bar: Any = None
        self._label = ""
        self._done = 0

    def __call__(self, label: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        if label != self._label or self._bar is None:
            self.close()
            self._bar = click.progressbar(length=total, label=f"{label:<11}", file=sys.stderr)
            self._bar.__enter__()
            self._label, self._done = label, 0
        self._bar.update(done - self._done)
        self._done = done
        if done >= total:
            self.close()

    def close(self) -> None:
        """End the bar shown, if any."""
        if self._bar is not None:
            self._bar.__exit__(None, None, None)
            self._bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
