"""What the axis is doing, on stderr: each stage named, with its remaining time."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO

from tuner.cli.formatting import terminal_columns

#: Names people read for the labels the commissioning code reports.
STAGE_NAMES = {
    "identify": "excitation",
    "open loop": "verify: open loop",
    "speed step": "verify: speed step",
    "load step": "verify: load step",
}
_LABEL_WIDTH = 20


def _duration(seconds: float) -> str:
    if seconds < 60.0:
        return f"{seconds:.1f} s"
    minutes, secs = divmod(round(seconds), 60)
    return f"{minutes} min {secs:02d} s"


class Progress:
    """Stages of a command on stderr (quiet when stderr is not a terminal).

    Called as ``progress(label, done, total)`` (a
    :data:`tuner.commissioning.identify.Progress`): ``total`` > 0 is an experiment
    of known length in samples, drawn as a bar with its remaining time (from the
    samples still to come at the rate they arrive: the SYNC clock's, so a real
    time); ``total`` == 0 starts a stage of unknown length (analysis, design),
    shown with its elapsed time. Each stage ends on its own line with the time it
    took. Use as a context manager so that a stage left open is closed.

    Parameters
    ----------
    enabled : bool
        ``False`` (``--json``) shows nothing.
    stream : text stream, optional
        Where to draw (default ``sys.stderr``); drawn only if it is a terminal.
    clock : callable, optional
        Monotonic time in s (tests pass their own).
    """

    def __init__(
        self,
        enabled: bool,
        stream: TextIO | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled and self.stream.isatty()
        self._clock = clock
        self._label: str | None = None
        self._started = 0.0
        self._first_sample_at: tuple[float, int] | None = None
        self.lines: list[str] = []  # every line drawn, last state of each stage

    def stage(self, label: str) -> None:
        """Start a stage of unknown length (``connect``, ``analysis``, ``design``...)."""
        self(label, 0, 0)

    def __call__(self, label: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        name = STAGE_NAMES.get(label, label)
        now = self._clock()
        if name != self._label:
            self.close()
            self._label, self._started, self._first_sample_at = name, now, None
        if total <= 0:
            self._draw(f"{name:<{_LABEL_WIDTH}} ...")
            return
        if self._label is None:  # a bar that ended at 100 % and is updated again
            self._label, self._started = name, now
        if self._first_sample_at is None or done < self._first_sample_at[1]:
            self._first_sample_at = (now, done)
        t0, d0 = self._first_sample_at
        remaining = "estimating"
        if done > d0 and now > t0:
            per_sample_s = (now - t0) / (done - d0)
            remaining = f"{_duration(max(0, total - done) * per_sample_s)} left"
        fraction = min(1.0, max(0.0, done / total))
        self._draw(self._bar_line(name, fraction, remaining))
        if done >= total:
            self.close()

    def _bar_line(self, name: str, fraction: float, remaining: str) -> str:
        tail = f" {100 * fraction:3.0f}%  {remaining}"
        room = terminal_columns() - 1 - _LABEL_WIDTH - len(tail) - 3
        width = max(5, min(40, room))
        filled = round(width * fraction)
        return f"{name:<{_LABEL_WIDTH}} [{'#' * filled}{'-' * (width - filled)}]{tail}"

    def _draw(self, line: str) -> None:
        line = line[: terminal_columns() - 1]
        self.stream.write("\r" + line + "\x1b[K")
        self.stream.flush()

    def close(self, stopped: bool = False) -> None:
        """End the stage shown, if any, with the time it took (or where it stopped)."""
        if not self.enabled or self._label is None:
            return
        took = _duration(self._clock() - self._started)
        end = f"stopped after {took}" if stopped else f"done in {took}"
        line = f"{self._label:<{_LABEL_WIDTH}} {end}"[: terminal_columns() - 1]
        self.stream.write("\r" + line + "\x1b[K\n")
        self.stream.flush()
        self.lines.append(line)
        self._label = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.close(stopped=exc_type is not None)
