"""Writing a run file: :class:`RunWriter` and the streamed :class:`CaptureStream`.

The format and the API are described in :mod:`tuner.archive`.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import platform
import socket
import sys
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from datetime import datetime, timezone
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

import can
import numpy as np
from mcap.writer import CompressionType, Writer
from numpy.typing import ArrayLike

from tuner import __version__
from tuner.archive.format import (
    BLOCK_ENCODING,
    CAPTURE_PREFIX,
    DEFAULT_DTYPE,
    PREVIEW_SUFFIX,
    RESULT_PREFIX,
    SCHEMA_END,
    SCHEMA_FRAMES,
    SCHEMA_IDENTITY,
    SCHEMA_META,
    SCHEMA_PARAMETERS,
    SCHEMA_RESULT,
    STATUS_FAILED,
    STATUS_INTERRUPTED,
    STATUS_OK,
    SUFFIX,
    TOPIC_END,
    TOPIC_FRAMES,
    TOPIC_IDENTITY,
    TOPIC_META,
    TOPIC_PARAMETERS,
    array_to_json,
    block_dtype,
    block_schema,
    clean_name,
    create_exclusive,
    encode,
    encode_block,
    iso_utc,
    preview_capture_schema,
    run_file_stem,
    schema_bytes,
    to_jsonable,
)
from tuner.errors import (
    EXIT_INTERRUPTED,
    ArchiveError,
    InputError,
    exit_code_for,
    one_line_message,
)

FRAMES_PER_BATCH = 100
FRAME_BATCH_S = 0.1
SAMPLES_PER_BLOCK = 500
PREVIEW_HZ = 50.0
FLUSH_INTERVAL_S = 0.5
# Chunks close on every flush anyway; the size bound matters for big captures
# written in one go, and keeps a truncated file's loss small.
CHUNK_SIZE_BYTES = 256 * 1024


def _frame_record(msg: can.Message, direction: str) -> dict[str, Any]:
    channel = msg.channel
    if channel is not None and not isinstance(channel, (str, int)):
        channel = str(channel)
    return {
        # Frames built for sending carry no time stamp (0.0): stamp them now.
        "timestamp": msg.timestamp or time.time(),
        "arbitration_id": msg.arbitration_id,
        "is_extended_id": msg.is_extended_id,
        "dlc": msg.dlc,
        "data": bytes(msg.data).hex(),
        "direction": direction,
        "is_error_frame": msg.is_error_frame,
        "is_remote_frame": msg.is_remote_frame,
        "is_fd": msg.is_fd,
        "bitrate_switch": msg.bitrate_switch,
        "error_state_indicator": msg.error_state_indicator,
        "channel": channel,
    }


_JSON_BOOL = {True: "true", False: "false"}


#: A frame's JSON around its time stamp and data ("head", "tail"), by everything else
#: it holds (COB-ID, DLC, flags, direction, channel): a run has a few dozen kinds.
_frame_templates: dict[tuple[Any, ...], tuple[str, str]] = {}
_MAX_FRAME_TEMPLATES = 4096


def _frame_json(msg: can.Message, direction: str, timestamp: float | None = None) -> str:
    """:func:`_frame_record` of ``msg`` as compact JSON, the text :func:`encode` gives it.

    Formatted directly: a --sim run archives some 80,000 frames, and building a dict
    per frame for ``json.dumps`` was a tenth of the run's CPU time; the text around
    the time stamp and the data is kept per kind of frame (:data:`_frame_templates`),
    which halves what is left (the host's receive thread on a slow machine, tests/vm).
    Anything but the plain field types (bools, ints, a finite float time stamp, a
    str or None channel) goes through :func:`_frame_record` and :func:`encode`.

    Parameters
    ----------
    msg : can.Message
        The frame.
    direction : {"rx", "tx"}
        Its direction.
    timestamp : float, optional
        Time stamp, s since the epoch, instead of ``msg.timestamp``.
    """
    stamp = (msg.timestamp or time.time()) if timestamp is None else timestamp
    key = (
        msg.arbitration_id,
        msg.dlc,
        msg.is_extended_id,
        msg.is_error_frame,
        msg.is_remote_frame,
        msg.is_fd,
        msg.bitrate_switch,
        msg.error_state_indicator,
        direction,
        msg.channel,
    )
    try:
        parts = _frame_templates.get(key)
    except TypeError:  # an unhashable channel (python-can allows any object)
        parts = None
    if parts is None or type(stamp) is not float or not math.isfinite(stamp):
        parts = _frame_template(msg, direction)
        if parts is None or type(stamp) is not float or not math.isfinite(stamp):
            record = _frame_record(msg, direction)
            record["timestamp"] = stamp
            return encode(record).decode()
        if len(_frame_templates) < _MAX_FRAME_TEMPLATES:
            _frame_templates[key] = parts
    return f'{{"timestamp":{stamp!r},{parts[0]}{bytes(msg.data).hex()}{parts[1]}'


def _frame_template(msg: can.Message, direction: str) -> tuple[str, str] | None:
    """The (head, tail) of ``msg``'s JSON (see :func:`_frame_json`); ``None`` for a
    frame whose fields are not the plain types."""
    ext, err, rtr = msg.is_extended_id, msg.is_error_frame, msg.is_remote_frame
    fd, brs, esi = msg.is_fd, msg.bitrate_switch, msg.error_state_indicator
    can_id, dlc = msg.arbitration_id, msg.dlc
    channel = msg.channel
    if channel is None:
        channel_json = "null"
    elif type(channel) is str:
        channel_json = json.dumps(channel)
    else:
        return None
    # Spelled out, not any() over tuples (once per kind of frame now, but still).
    if (
        type(can_id) is not int
        or type(dlc) is not int
        or type(ext) is not bool
        or type(err) is not bool
        or type(rtr) is not bool
        or type(fd) is not bool
        or type(brs) is not bool
        or type(esi) is not bool
        or direction not in ("rx", "tx")
    ):
        return None
    b = _JSON_BOOL
    head = f'"arbitration_id":{can_id},"is_extended_id":{b[ext]},"dlc":{dlc},"data":"'
    tail = (
        f'","direction":"{direction}","is_error_frame":{b[err]},'
        f'"is_remote_frame":{b[rtr]},"is_fd":{b[fd]},'
        f'"bitrate_switch":{b[brs]},"error_state_indicator":{b[esi]},'
        f'"channel":{channel_json}}}'
    )
    return head, tail


class ArchiveWriteError(ArchiveError):
    """Writing a run file failed (disk full, I/O error); the run stopped recording.

    An :class:`~tuner.errors.ArchiveError`, so exit code 2: the fix is the
    user's (free space, another ``--archive``), as for an unwritable directory.
    """


def _os_error_text(exc: OSError) -> str:
    name = errno.errorcode.get(exc.errno or 0)
    text = exc.strerror or str(exc) or type(exc).__name__
    return f"{text} ({name})" if name else text


class _FrameListener(can.Listener):
    """python-can listener that hands every received frame to a :class:`RunWriter`."""

    def __init__(self, writer: RunWriter, direction: str | None) -> None:
        self._writer = writer
        self._direction = direction

    def on_message_received(self, msg: can.Message) -> None:
        self._writer.add_frame(msg, self._direction)

    def stop(self) -> None:
        """Nothing to release: the writer owns the file."""


class CaptureStream:
    """Appends the samples of one capture to a run, in blocks, as they arrive.

    Made by :meth:`RunWriter.open_capture`; a context manager that writes the
    last partial block on exit.
    """

    def __init__(
        self,
        writer: RunWriter,
        channel_id: int,
        signals: list[str],
        sample_period_s: float,
        start_ns: int,
        block_samples: int,
        preview: tuple[int, int] | None = None,
        dtypes: Mapping[str, str] | None = None,
    ) -> None:
        self._writer = writer
        self._channel_id = channel_id
        dtypes = dtypes or {}
        self._dtypes = [block_dtype(dtypes.get(s, DEFAULT_DTYPE)) for s in signals]
        # (channel id, every how many samples) of the scalar preview stream, if any
        self._preview = preview
        self.signals = signals
        self.sample_period_s = sample_period_s
        self._start_ns = start_ns
        self._block_samples = block_samples
        self._pending: dict[str, list[np.ndarray]] = {s: [] for s in signals}
        self._pending_count = 0
        self._written = 0
        self._block = 0
        self._closed = False
        # Appends may come from an experiment's callback while the owner closes.
        self._lock = threading.Lock()

    @property
    def samples_written(self) -> int:
        """Number of samples appended so far (written or pending)."""
        return self._written + self._pending_count

    def append(self, arrays: Mapping[str, ArrayLike]) -> None:
        """Append samples: one equally long 1-D array per signal of the capture.

        Parameters
        ----------
        arrays : mapping of str to array_like, each shape (n,)
            Exactly the capture's signals.

        Raises
        ------
        ArchiveWriteError
            The run file can no longer be written (disk full, ...).
        """
        with self._lock:
            self._append(arrays)

    def _append(self, arrays: Mapping[str, ArrayLike]) -> None:
        if self._closed:
            raise ArchiveError("capture already closed")
        if set(arrays) != set(self.signals):
            raise InputError(
                f"capture signals {sorted(arrays)} differ from the declared {sorted(self.signals)}"
            )
        columns = {s: np.asarray(arrays[s]).reshape(-1) for s in self.signals}
        lengths = {len(c) for c in columns.values()}
        if len(lengths) != 1:
            raise InputError(f"capture signals have different lengths {sorted(lengths)}")
        count = lengths.pop()
        if count == 0:
            return
        for s, column in columns.items():
            self._pending[s].append(column)
        self._pending_count += count
        while self._pending_count >= self._block_samples:
            self._emit(self._block_samples)

    def _emit(self, count: int) -> None:
        columns: list[np.ndarray] = []
        for s in self.signals:
            parts = self._pending[s]
            column = parts[0] if len(parts) == 1 else np.concatenate(parts)
            columns.append(column[:count])
            rest = column[count:]
            self._pending[s] = [rest] if len(rest) else []
        data = encode_block(self._block, self._written, self.sample_period_s, columns, self._dtypes)
        log_time = self._start_ns + round(self._written * self.sample_period_s * 1e9)
        self._writer._add(self._channel_id, data, log_time)
        if self._preview is not None:
            self._emit_preview(columns, count)
        self._written += count
        self._pending_count -= count
        self._block += 1

    def _emit_preview(self, columns: list[np.ndarray], count: int) -> None:
        # One scalar message per preview step, log time = sample time: what Foxglove's
        # plot panel wants (it plots message fields against log time, not arrays).
        assert self._preview is not None
        channel_id, step = self._preview
        first = (-self._written) % step
        picked = [
            array_to_json(np.asarray(c[first:count:step], dtype=d))
            for c, d in zip(columns, self._dtypes, strict=True)
        ]
        for j, i in enumerate(range(first, count, step)):
            index = self._written + i
            scalars = {s: values[j] for s, values in zip(self.signals, picked, strict=True)}
            log_time = self._start_ns + round(index * self.sample_period_s * 1e9)
            self._writer._add(channel_id, encode({"index": index, **scalars}), log_time)

    def close(self) -> None:
        """Write the last partial block; later appends are errors."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if self._pending_count:
                self._emit(self._pending_count)

    def __enter__(self) -> CaptureStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class CaptureSink:
    """A capture fed block by block from a callback, e.g. ``Experiment.run(on_block=sink)``.

    Made by :meth:`RunWriter.capture_sink`. The first block decides the
    capture's signals, their dtypes and the message size (its length), so
    each block the caller hands over becomes one message that reaches the
    file with the next flush. Thread-safe; a context manager that closes the
    capture on exit.
    """

    def __init__(
        self,
        writer: RunWriter,
        name: str,
        sample_period_s: float,
        meta: Mapping[str, Any] | None,
        start_ns: int | None,
        preview_hz: float | None,
    ) -> None:
        self._writer = writer
        self.name = name
        self.sample_period_s = sample_period_s
        self._meta = dict(meta or {})
        self._start_ns = start_ns
        self._preview_hz = preview_hz
        self._stream: CaptureStream | None = None
        self._lock = threading.Lock()

    @property
    def samples_written(self) -> int:
        """Number of samples handed over so far."""
        return self._stream.samples_written if self._stream is not None else 0

    def __call__(self, block: Mapping[str, ArrayLike]) -> None:
        """Append one block: a 1-D array per signal, equally long, same signals every time.

        Raises
        ------
        ArchiveWriteError
            The run file can no longer be written; the caller should stop.
        """
        with self._lock:
            if self._stream is None:
                columns = {s: np.asarray(v).reshape(-1) for s, v in block.items()}
                count = len(next(iter(columns.values()), ()))
                start_ns = self._start_ns
                if start_ns is None:  # the block's samples have just arrived: date sample 0 back
                    start_ns = time.time_ns() - round(count * self.sample_period_s * 1e9)
                self._stream = self._writer.open_capture(
                    self.name,
                    list(columns),
                    self.sample_period_s,
                    self._meta,
                    start_ns=start_ns,
                    block_samples=max(1, count),
                    dtypes={s: c.dtype.str for s, c in columns.items()},
                    preview_hz=self._preview_hz,
                )
                block = columns
            self._stream.append(block)

    def close(self) -> None:
        """Write what is pending; a sink that never got a block writes nothing."""
        with self._lock:
            if self._stream is not None:
                self._stream.close()

    def __enter__(self) -> CaptureSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RunWriter:
    """Writes one run file as the command goes; a context manager.

    Use :meth:`create`. All methods are thread-safe. See the module docstring
    for the topics and the file name.
    """

    def __init__(
        self,
        path: Path,
        stream: BinaryIO,
        meta: dict[str, Any],
        flush_interval_s: float = FLUSH_INTERVAL_S,
    ) -> None:
        self.path = path
        self.name = path.stem
        self.meta = meta
        self.status: str | None = None
        self._stream = stream
        self._lock = threading.RLock()
        # The first write error; once set nothing more is written (see _writing).
        self._error: ArchiveWriteError | None = None
        self._dir_synced = False
        self._writer = Writer(stream, chunk_size=CHUNK_SIZE_BYTES, compression=CompressionType.ZSTD)
        with self._writing():
            self._writer.start(profile="", library=f"servotune {__version__}")
        self._channels: dict[str, int] = {}
        # Each frame's JSON (see _frame_json) and the first one's time stamp.
        self._frames: list[str] = []
        self._frames_first_s = 0.0
        self._frames_since = 0.0
        self._closed = False
        self._seq = 0
        self._channel(TOPIC_META, SCHEMA_META)
        self._add(self._channels[TOPIC_META], encode(to_jsonable(meta)), meta["started_ns"])
        self._flush_writer()
        self._stop = threading.Event()
        self._flusher = threading.Thread(
            target=self._flush_loop, args=(flush_interval_s,), name="servotune-archive-flush"
        )
        self._flusher.daemon = True
        self._flusher.start()

    @classmethod
    def create(
        cls,
        archive_dir: str | os.PathLike[str],
        command: str,
        node: int | None,
        argv: Sequence[str] | None = None,
        *,
        extra: Mapping[str, Any] | None = None,
        flush_interval_s: float = FLUSH_INTERVAL_S,
    ) -> RunWriter:
        """Create a new run file in ``archive_dir`` (made if missing) and write ``/run/meta``.

        Parameters
        ----------
        archive_dir : path
            The archive directory.
        command : str
            The command, e.g. ``"identify"``; part of the file name.
        node : int or None
            CANopen node id, part of the file name.
        argv : sequence of str, optional
            The command line; ``sys.argv`` if not given.
        extra : mapping, optional
            More JSON-able metadata (plant file, profile, ...).
        flush_interval_s : float
            Longest time, s, between flushes to the OS.
        """
        directory = Path(archive_dir)
        try:
            directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ArchiveError(f"cannot create the archive directory {directory}: {exc}") from exc
        started_ns = time.time_ns()
        stem = run_file_stem(command, node, datetime.fromtimestamp(started_ns / 1e9, timezone.utc))
        path, stream = _create_exclusive(directory, stem)
        args = [str(a) for a in (sys.argv if argv is None else argv)]
        meta: dict[str, Any] = {
            "run": path.stem,
            "command": command,
            "node": node,
            "argv": args,
            "command_line": " ".join(args),
            "tool_version": __version__,
            "started": iso_utc(started_ns),
            "started_ns": started_ns,
            "host": socket.gethostname(),
            "python": platform.python_version(),
            "extra": dict(extra or {}),
        }
        try:
            return cls(path, stream, meta, flush_interval_s)
        except BaseException:
            with contextlib.suppress(OSError):  # a full disk fails the close's flush too
                stream.close()
            path.unlink(missing_ok=True)  # a run file without its metadata is no run
            raise

    # --- writing -------------------------------------------------------------------------

    @property
    def error(self) -> ArchiveWriteError | None:
        """The first write error, if writing failed (nothing was written after it)."""
        return self._error

    def _failed(self, exc: OSError) -> ArchiveWriteError:
        with self._lock:
            if self._error is None:
                self._error = ArchiveWriteError(
                    f"cannot write run file {self.path}: {_os_error_text(exc)}; recording "
                    f"stopped there (`servotune runs recover {self.path}` saves the rest)"
                )
            return self._error

    @contextlib.contextmanager
    def _writing(self) -> Iterator[None]:
        """Guard every write: the first OSError stops all writing and is kept.

        The MCAP writer's state is undefined after a failed write, so later
        calls raise the kept error instead of writing half a record more.
        """
        if self._error is not None:
            raise self._error
        try:
            yield
        except OSError as exc:
            raise self._failed(exc) from exc

    def _channel(
        self,
        topic: str,
        schema: Mapping[str, Any],
        *,
        encoding: str = "json",
        **metadata: str,
    ) -> int:
        channel_id = self._channels.get(topic)
        if channel_id is None:
            title = str(schema.get("title", topic))
            schema_encoding = "jsonschema" if encoding == "json" else encoding
            with self._lock, self._writing():
                schema_id = self._writer.register_schema(
                    title, schema_encoding, schema_bytes(schema)
                )
                channel_id = self._writer.register_channel(
                    topic, encoding, schema_id, dict(metadata)
                )
            self._channels[topic] = channel_id
        return channel_id

    def _add(self, channel_id: int, data: bytes, log_time_ns: int | None = None) -> None:
        with self._lock:
            if self._closed:
                raise ArchiveError(f"run file {self.path} is already closed")
            now = time.time_ns()
            with self._writing():
                self._writer.add_message(
                    channel_id,
                    log_time=now if log_time_ns is None else log_time_ns,
                    data=data,
                    publish_time=now,
                    sequence=self._seq,
                )
            self._seq += 1

    def _write_json(self, topic: str, schema: Mapping[str, Any], obj: Any) -> None:
        data = encode(to_jsonable(obj))
        with self._lock:
            self._add(self._channel(topic, schema), data)

    def add_frame(
        self, msg: can.Message, direction: str | None = None, *, timestamp: float | None = None
    ) -> None:
        """Record one CAN frame; batched into ``/can/frames``. Thread-safe.

        Parameters
        ----------
        msg : can.Message
            The frame.
        direction : {"rx", "tx"} or None
            ``None`` takes it from ``msg.is_rx``.
        timestamp : float, optional
            Time stamp, s since the epoch, instead of ``msg.timestamp`` (which is
            0.0 on frames built for sending; those get the present time).
        """
        if direction is None:
            direction = "rx" if msg.is_rx else "tx"
        elif direction not in ("rx", "tx"):
            raise ValueError(f"direction must be 'rx' or 'tx', got {direction!r}")
        if timestamp is None:
            timestamp = msg.timestamp or time.time()
        record = _frame_json(msg, direction, timestamp)
        with self._lock:
            if self._closed or self._error is not None:
                # Frames after the end are not part of the run; after a write error the
                # error is kept for the main thread, and raising here would kill
                # python-can's notifier thread (the host would go blind) or a send.
                return
            if not self._frames:
                self._frames_since = time.monotonic()
                self._frames_first_s = timestamp
            self._frames.append(record)
            if (
                len(self._frames) >= FRAMES_PER_BATCH
                or time.monotonic() - self._frames_since >= FRAME_BATCH_S
            ):
                with contextlib.suppress(ArchiveWriteError):
                    self._emit_frames()

    def _emit_frames(self) -> None:
        if not self._frames:
            return
        frames, self._frames = self._frames, []
        first = self._frames_first_s
        # python-can timestamps are epoch seconds on most interfaces; else use the clock.
        log_time = round(first * 1e9) if first > 1e9 else None
        # What encode({"count": n, "frames": records}) gives, from each frame's JSON.
        data = f'{{"count":{len(frames)},"frames":[{",".join(frames)}]}}'.encode()
        self._add(self._channel(TOPIC_FRAMES, SCHEMA_FRAMES), data, log_time)

    def frame_listener(self, direction: str | None = None) -> can.Listener:
        """A python-can :class:`can.Listener` that records every frame it is given.

        Add it to a :class:`can.Notifier` (or to canopen's ``network.listeners``
        before ``connect()``). ``direction=None`` uses ``msg.is_rx``.
        """
        return _FrameListener(self, direction)

    @contextlib.contextmanager
    def tap_sent_frames(self, bus: can.BusABC) -> Iterator[None]:
        """Record every frame sent on ``bus`` (direction ``tx``) while in the block.

        python-can's notifier sees only received frames; this wraps
        ``bus.send`` of that one bus object (e.g. canopen's ``network.bus``
        after ``connect()``) and restores it on exit.
        """
        original = bus.send

        def send(msg: can.Message, timeout: float | None = None) -> None:
            sent_s = time.time()  # before the send, so the frame sorts before its echo
            original(msg, timeout)
            self.add_frame(msg, "tx", timestamp=msg.timestamp or sent_s)

        bus.send = send  # type: ignore[method-assign]
        try:
            yield
        finally:
            bus.send = original  # type: ignore[method-assign]

    def write_identity(self, identity: Mapping[str, Any]) -> None:
        """Write the drive's identity (vendor, product, revision, serial, name...)."""
        self._write_json(TOPIC_IDENTITY, SCHEMA_IDENTITY, {"identity": dict(identity)})

    def write_parameters(
        self, tag: str, parameters: Mapping[str, Any], *, durable: bool = False
    ) -> None:
        """Write a parameter snapshot: ``tag`` is ``before``, ``after``, ``backup``, ...

        Parameters
        ----------
        tag : str
            What the snapshot is.
        parameters : mapping
            Parameter values by name (SI units).
        durable : bool
            Also :meth:`sync`: the snapshot is on disk when this returns (for a
            backup taken before the drive is changed).
        """
        self._write_json(
            TOPIC_PARAMETERS, SCHEMA_PARAMETERS, {"tag": tag, "parameters": dict(parameters)}
        )
        if durable:
            self.sync()

    def write_result(self, kind: str, result: Mapping[str, Any]) -> None:
        """Write a result object on ``/result/<kind>`` (identify, apply, verify, ...)."""
        self._write_json(RESULT_PREFIX + clean_name(kind), SCHEMA_RESULT, dict(result))

    def open_capture(
        self,
        name: str,
        signals: Sequence[str],
        sample_period_s: float,
        meta: Mapping[str, Any] | None = None,
        *,
        start_ns: int | None = None,
        block_samples: int = SAMPLES_PER_BLOCK,
        dtypes: Mapping[str, str] | None = None,
        preview_hz: float | None = PREVIEW_HZ,
    ) -> CaptureStream:
        """Start a capture on ``/capture/<name>`` and return its :class:`CaptureStream`.

        Parameters
        ----------
        name : str
            Capture name (``identify``, ``step``, ``load_step``, ...).
        signals : sequence of str
            Signal names with units, e.g. ``t_s``, ``torque_offset_nm``, ``speed_rad_s``.
        sample_period_s : float
            Sample period, s.
        meta : mapping, optional
            JSON-able description (excitation, amplitude, band, ...).
        start_ns : int, optional
            Wall time of sample 0, ns since the epoch (log times of the blocks);
            now if not given.
        block_samples : int
            Samples per message.
        dtypes : mapping of str to str, optional
            numpy dtype text per signal (``"<f8"``, ``"|b1"``), bool, integer or
            float; the reader restores them. A signal not named is stored as
            float64.
        preview_hz : float or None
            Rate, Hz, of the scalar preview stream ``/capture/<name>/preview``
            (one message per sample, decimated, for Foxglove's plot panel);
            ``None`` for none.
        """
        names = [str(s) for s in signals]
        if not names or len(set(names)) != len(names):
            raise InputError(f"capture {name!r} needs distinct signal names, got {names}")
        if not sample_period_s > 0:
            raise InputError(f"capture {name!r}: sample period must be > 0 s")
        topic = CAPTURE_PREFIX + clean_name(name)
        with self._lock:
            if topic in self._channels:
                raise InputError(f"capture {name!r} is already in run {self.name}")
            stored = {s: block_dtype((dtypes or {}).get(s, DEFAULT_DTYPE)).str for s in names}
            channel_id = self._channel(
                topic,
                block_schema(clean_name(name), names, stored),
                encoding=BLOCK_ENCODING,
                signals=encode(names).decode(),
                sample_period_s=repr(float(sample_period_s)),
                meta=encode(to_jsonable(dict(meta or {}))).decode(),
                dtypes=encode(stored).decode(),
            )
            preview = None
            if preview_hz:
                step = max(1, round(1.0 / (preview_hz * sample_period_s)))
                preview_schema = preview_capture_schema(clean_name(name), names)
                preview = (self._channel(topic + PREVIEW_SUFFIX, preview_schema), step)
        return CaptureStream(
            self,
            channel_id,
            names,
            float(sample_period_s),
            time.time_ns() if start_ns is None else start_ns,
            block_samples,
            preview,
            stored,
        )

    def capture_sink(
        self,
        name: str,
        sample_period_s: float,
        meta: Mapping[str, Any] | None = None,
        *,
        start_ns: int | None = None,
        preview_hz: float | None = PREVIEW_HZ,
    ) -> CaptureSink:
        """A :class:`CaptureSink` for ``/capture/<name>``, to pass as a block callback.

        ``Experiment.run(on_block=run.capture_sink("identify", period, meta))``
        writes the samples as the blocks complete, so a killed run keeps all
        but the last block and flush interval. Signals and dtypes come from the
        first block; ``start_ns`` (wall time of sample 0, ns) defaults to that
        block's arrival less its duration.
        """
        return CaptureSink(self, name, float(sample_period_s), meta, start_ns, preview_hz)

    def write_capture(
        self,
        name: str,
        arrays: Mapping[str, ArrayLike],
        sample_period_s: float,
        meta: Mapping[str, Any] | None = None,
        *,
        start_ns: int | None = None,
    ) -> None:
        """Write a whole capture at once: one 1-D array per signal, equal lengths.

        The dtypes are kept (float, int, bool) and come back from
        :func:`read_run`.
        """
        columns = {s: np.asarray(v).reshape(-1) for s, v in arrays.items()}
        dtypes = {s: c.dtype.str for s, c in columns.items()}
        with self.open_capture(
            name, list(columns), sample_period_s, meta, start_ns=start_ns, dtypes=dtypes
        ) as capture:
            capture.append(columns)

    def flush(self) -> None:
        """Write pending frames, close the chunk and hand everything to the OS.

        Raises
        ------
        ArchiveWriteError
            Writing failed now or earlier.
        """
        with self._lock:
            if self._closed:
                return
            self._emit_frames()
            self._flush_writer()

    def sync(self) -> None:
        """Make everything written so far durable now: :meth:`flush`, then ``os.fsync``.

        After it returns, a killed process (or a power cut) leaves a file that
        :func:`~tuner.archive.recover_run` restores with all of it. Costs a
        chunk and a disk round trip (ms): for what must survive, such as
        the parameter backup before the drive is changed.

        Raises
        ------
        ArchiveWriteError
            Writing failed now or earlier.
        ArchiveError
            The run is closed already.
        """
        with self._lock:
            if self._closed:
                raise ArchiveError(f"run file {self.path} is already closed")
            self._emit_frames()
            self._flush_writer()
            with self._writing():
                os.fsync(self._stream.fileno())
                if not self._dir_synced:  # a new file's name is durable with its directory
                    self._dir_synced = _fsync_directory(self.path.parent)

    def _flush_writer(self) -> None:
        with self._lock, self._writing():
            if hasattr(self._writer, "flush"):  # mcap >= 1.6
                self._writer.flush()
            else:  # older mcap has no public way to close the open chunk
                self._writer._Writer__finalize_chunk()  # type: ignore[attr-defined]
                self._stream.flush()

    def _flush_loop(self, interval_s: float) -> None:
        while not self._stop.wait(interval_s):
            try:
                self.flush()
            except ArchiveError:
                return  # kept in self._error; the next call on the main thread raises it
            except (OSError, ValueError):
                return  # the file went away under us; close() will report it

    def close(
        self, status: str = STATUS_OK, exit_code: int | None = 0, error: str | None = None
    ) -> None:
        """Write ``/run/end`` and the index; the file is complete afterwards.

        Parameters
        ----------
        status : {"ok", "failed", "interrupted"}
            How the command ended.
        exit_code : int or None
            The command's exit code.
        error : str, optional
            The one-line error message, if any.

        Raises
        ------
        ArchiveWriteError
            Writing failed, now or earlier (the file is then truncated: what
            reached the disk can be recovered).
        """
        failure: ArchiveWriteError | None = None
        with self._lock:
            if self._closed:
                return
            try:
                self._emit_frames()
                end = {
                    "status": status,
                    "exit_code": exit_code,
                    "finished": iso_utc(time.time_ns()),
                    "error": error,
                }
                self._add(self._channel(TOPIC_END, SCHEMA_END), encode(end))
                with self._writing():
                    self._writer.finish()
                    self._stream.flush()
                    os.fsync(self._stream.fileno())
            except ArchiveWriteError as exc:
                failure = exc
            finally:
                self._closed = True
                self.status = status
                self._stop.set()
                # Closing flushes Python's buffer: after a failure that fails again.
                with contextlib.suppress(OSError):
                    self._stream.close()
        if self._flusher is not threading.current_thread():
            self._flusher.join()
        if failure is not None:
            raise failure

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is None:
            self.close(STATUS_OK, 0)
            return
        try:
            if isinstance(exc, KeyboardInterrupt):
                self.close(STATUS_INTERRUPTED, EXIT_INTERRUPTED, "interrupted")
            else:
                self.close(STATUS_FAILED, exit_code_for(exc), one_line_message(exc))
        except ArchiveWriteError as failure:
            # The error already on its way says more (and has the right exit code).
            if failure is not exc and hasattr(exc, "add_note"):  # Python >= 3.11
                exc.add_note(str(failure))


def _fsync_directory(directory: Path) -> bool:
    """fsync a directory (so a new file's entry is durable); False where unsupported."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return False
    try:
        os.fsync(fd)
    except OSError:
        return False  # some file systems refuse fsync on directories; the file itself is synced
    finally:
        os.close(fd)
    return True


def _create_exclusive(directory: Path, stem: str) -> tuple[Path, BinaryIO]:
    """Open ``stem.mcap`` (else ``stem-2.mcap``, ...) with exclusive create."""
    names = (
        directory / (f"{stem}{SUFFIX}" if k == 1 else f"{stem}-{k}{SUFFIX}")
        for k in range(1, 10_000)
    )
    return create_exclusive(names, "run file")
