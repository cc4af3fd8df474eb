"""Exports of a run file: samples to CSV, CAN frames to candump .log / .asc / .blf.

The CSV starts with one comment line ``# servotune-capture: {json}`` (the
capture's name, sample period and metadata: the loop it ran in, so that
``identify --from-csv`` of the file models the same loop as ``--from-run``),
then one header row of signal names (with units, e.g. ``t_s``,
``speed_rad_s``) and one row per sample; floats are written with ``repr`` so
they read back exactly. Frames go through python-can's own writers, chosen
by the file extension, so every CAN tool that reads those formats reads them.
An output that cannot be written (no such directory, disk full) is an
:class:`~tuner.errors.InputError` of one line, and a partial file is removed.
"""

from __future__ import annotations

import contextlib
import csv
import heapq
import json
import math
import os
from collections.abc import Iterator
from pathlib import Path

import can
from can.util import channel2int

from tuner.archive.reader import RunCapture, iter_frames, read_run
from tuner.errors import InputError

FRAME_WRITERS: dict[str, type[can.io.generic.MessageWriter]] = {
    ".log": can.CanutilsLogWriter,
    ".asc": can.ASCWriter,
    ".blf": can.BLFWriter,
}


# BLF stores the channel as an unsigned 16-bit number, ASC as a small one: python-can
# takes the trailing digits of a channel name ("can0" -> 0), which can be out of range.
_MAX_CHANNEL = 255


def _loggable(msg: can.Message) -> can.Message:
    number = channel2int(msg.channel)
    if msg.channel is not None and (number is None or not 0 <= number <= _MAX_CHANNEL):
        msg.channel = None  # the writer's default channel
    return msg


def _refuse_existing(out: Path) -> None:
    if out.exists():
        raise InputError(f"{out} exists; not overwriting it (choose another file name)")


@contextlib.contextmanager
def _writing_export(out: Path, created: list[bool]) -> Iterator[None]:
    """Turn an OSError while writing ``out`` into one line; remove a partial file.

    ``created[0]`` says whether ``out`` was made here (only then is it removed).
    """
    try:
        yield
    except OSError as exc:
        if created[0]:
            with contextlib.suppress(OSError):
                out.unlink()
        raise InputError(f"cannot write {out}: {exc.strerror or exc}") from exc


#: Start of the CSV comment line describing the capture; the same text that
#: ``identification.csvdata.META_PREFIX`` reads (the archive may not import it).
META_PREFIX = "# servotune-capture:"


def choose_capture(captures: dict[str, RunCapture], name: str | None, run: str) -> RunCapture:
    """The capture called ``name``, or the only one when ``name`` is ``None``."""
    if not captures:
        raise InputError(f"run {run} holds no captured samples")
    if name is None:
        if len(captures) == 1:
            return next(iter(captures.values()))
        raise InputError(
            f"run {run} holds several captures ({', '.join(captures)}): pick one with --capture"
        )
    if name not in captures:
        raise InputError(f"run {run} has no capture {name!r} (it has {', '.join(captures)})")
    return captures[name]


def export_samples_csv(
    run_path: str | os.PathLike[str], out: str | os.PathLike[str], capture: str | None = None
) -> tuple[str, int]:
    """Write one capture of a run to a CSV file.

    Returns
    -------
    (str, int)
        The capture's name and the number of rows written.
    """
    out = Path(out)
    _refuse_existing(out)
    run = read_run(run_path)
    chosen = choose_capture(run.captures, capture, run.name)
    names = list(chosen.signals)
    columns = [chosen.signals[n].tolist() for n in names]
    created = [False]
    with _writing_export(out, created), open(out, "x", newline="", encoding="utf-8") as f:
        created[0] = True
        description = {
            "capture": chosen.name,
            "sample_period_s": chosen.sample_period_s,
            "meta": chosen.meta,
        }
        f.write(f"{META_PREFIX} {json.dumps(description, sort_keys=True)}\n")
        writer = csv.writer(f)
        writer.writerow(names)
        writer.writerows(zip(*columns, strict=True))
    return chosen.name, chosen.n_samples


# Frames reach the file in the order they were handed to the writer, which can differ
# from time-stamp order by the notifier's latency (a sent frame and its echo).
REORDER_WINDOW_S = 1.0


def time_ordered(
    frames: Iterator[can.Message], window_s: float = REORDER_WINDOW_S
) -> Iterator[can.Message]:
    """Yield ``frames`` sorted by time stamp, allowing each to be ``window_s`` late.

    Streams with memory bounded by the frames of one window (a run may hold
    millions); equal stamps keep their recorded order.
    """
    heap: list[tuple[float, int, can.Message]] = []
    newest = -math.inf
    for seq, msg in enumerate(frames):
        heapq.heappush(heap, (msg.timestamp, seq, msg))
        newest = max(newest, msg.timestamp)
        while heap and heap[0][0] < newest - window_s:
            yield heapq.heappop(heap)[2]
    while heap:
        yield heapq.heappop(heap)[2]


def export_frames(run_path: str | os.PathLike[str], out: str | os.PathLike[str]) -> int:
    """Write the CAN frames of a run with python-can's writer for ``out``'s extension.

    Returns
    -------
    int
        The number of frames written.
    """
    out = Path(out)
    writer_cls = FRAME_WRITERS.get(out.suffix.lower())
    if writer_cls is None:
        raise InputError(
            f"cannot export frames to {out.name}: use a .log (candump), .asc or .blf file"
        )
    _refuse_existing(out)
    frames = time_ordered(iter_frames(run_path))  # checks the run before making the file
    first = next(frames, None)
    count = 0
    created = [False]
    with _writing_export(out, created), writer_cls(out) as writer:
        created[0] = True
        if first is not None:
            writer.on_message_received(_loggable(first))
            count = 1
            for msg in frames:
                writer.on_message_received(_loggable(msg))
                count += 1
    return count
