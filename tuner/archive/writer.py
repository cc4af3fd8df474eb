"""Writing a run file: :class:`RunWriter` and the streamed :class:`CaptureStream`.

The format and the API are described in :mod:`tuner.archive`.
"""

from __future__ import annotations

import contextlib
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
    CAPTURE_PREFIX,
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
    capture_schema,
    clean_name,
    encode,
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
    ) -> None:
        self._writer = writer
        self._channel_id = channel_id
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
        """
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
        joined = {s: np.concatenate(parts) for s, parts in self._pending.items()}
        message: dict[str, Any] = {
            "block": self._block,
            "first_index": self._written,
            "count": count,
            "sample_period_s": self.sample_period_s,
        }
        for s, column in joined.items():
            message[s] = array_to_json(column[:count])
            rest = column[count:]
            self._pending[s] = [rest] if len(rest) else []
        log_time = self._start_ns + round(self._written * self.sample_period_s * 1e9)
        self._writer._add(self._channel_id, encode(message), log_time)
        if self._preview is not None:
            self._emit_preview(message, count)
        self._written += count
        self._pending_count -= count
        self._block += 1

    def _emit_preview(self, block: Mapping[str, Any], count: int) -> None:
        # One scalar message per preview step, log time = sample time: what Foxglove's
        # plot panel wants (it plots message fields against log time, not arrays).
        assert self._preview is not None
        channel_id, step = self._preview
        first = (-self._written) % step
        for i in range(first, count, step):
            index = self._written + i
            scalars = {s: block[s][i] for s in self.signals}
            log_time = self._start_ns + round(index * self.sample_period_s * 1e9)
            self._writer._add(channel_id, encode({"index": index, **scalars}), log_time)

    def close(self) -> None:
        """Write the last partial block; later appends are errors."""
        if self._closed:
            return
        if self._pending_count:
            self._emit(self._pending_count)
        self._closed = True

    def __enter__(self) -> CaptureStream:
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
        self._writer = Writer(stream, chunk_size=CHUNK_SIZE_BYTES, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"servotune {__version__}")
        self._channels: dict[str, int] = {}
        self._frames: list[dict[str, Any]] = []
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
            stream.close()
            raise

    # --- writing -------------------------------------------------------------------------

    def _channel(self, topic: str, schema: Mapping[str, Any], **metadata: str) -> int:
        channel_id = self._channels.get(topic)
        if channel_id is None:
            title = str(schema.get("title", topic))
            schema_id = self._writer.register_schema(title, "jsonschema", schema_bytes(schema))
            channel_id = self._writer.register_channel(topic, "json", schema_id, dict(metadata))
            self._channels[topic] = channel_id
        return channel_id

    def _add(self, channel_id: int, data: bytes, log_time_ns: int | None = None) -> None:
        with self._lock:
            if self._closed:
                raise ArchiveError(f"run file {self.path} is already closed")
            now = time.time_ns()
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
        record = _frame_record(msg, direction)
        if timestamp is not None:
            record["timestamp"] = timestamp
        with self._lock:
            if self._closed:
                return  # frames still arriving after the end of the run are not part of it
            if not self._frames:
                self._frames_since = time.monotonic()
            self._frames.append(record)
            if (
                len(self._frames) >= FRAMES_PER_BATCH
                or time.monotonic() - self._frames_since >= FRAME_BATCH_S
            ):
                self._emit_frames()

    def _emit_frames(self) -> None:
        if not self._frames:
            return
        frames, self._frames = self._frames, []
        first = frames[0]["timestamp"]
        # python-can timestamps are epoch seconds on most interfaces; else use the clock.
        log_time = round(first * 1e9) if first > 1e9 else None
        self._add(
            self._channel(TOPIC_FRAMES, SCHEMA_FRAMES),
            encode({"count": len(frames), "frames": frames}),
            log_time,
        )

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

    def write_parameters(self, tag: str, parameters: Mapping[str, Any]) -> None:
        """Write a parameter snapshot: ``tag`` is ``before``, ``after``, ``backup``, ..."""
        self._write_json(
            TOPIC_PARAMETERS, SCHEMA_PARAMETERS, {"tag": tag, "parameters": dict(parameters)}
        )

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
            numpy dtype text per signal (``"<f8"``, ``"|b1"``); the reader
            restores them. Without, the reader infers bool, int or float.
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
            channel_id = self._channel(
                topic,
                capture_schema(clean_name(name), names),
                signals=encode(names).decode(),
                sample_period_s=repr(float(sample_period_s)),
                meta=encode(to_jsonable(dict(meta or {}))).decode(),
                dtypes=encode(dict(dtypes or {})).decode(),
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
        )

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
        """Write pending frames, close the chunk and hand everything to the OS."""
        with self._lock:
            if self._closed:
                return
            self._emit_frames()
            self._flush_writer()

    def _flush_writer(self) -> None:
        if hasattr(self._writer, "flush"):  # mcap >= 1.6
            self._writer.flush()
        else:  # older mcap has no public way to close the open chunk
            self._writer._Writer__finalize_chunk()  # type: ignore[attr-defined]
            self._stream.flush()

    def _flush_loop(self, interval_s: float) -> None:
        while not self._stop.wait(interval_s):
            try:
                self.flush()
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
        """
        with self._lock:
            if self._closed:
                return
            self._emit_frames()
            end = {
                "status": status,
                "exit_code": exit_code,
                "finished": iso_utc(time.time_ns()),
                "error": error,
            }
            self._add(self._channel(TOPIC_END, SCHEMA_END), encode(end))
            self._closed = True
            self.status = status
            self._stop.set()
            try:
                self._writer.finish()
                self._stream.flush()
                os.fsync(self._stream.fileno())
            finally:
                self._stream.close()
        if self._flusher is not threading.current_thread():
            self._flusher.join()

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
        elif isinstance(exc, KeyboardInterrupt):
            self.close(STATUS_INTERRUPTED, EXIT_INTERRUPTED, "interrupted")
        else:
            self.close(STATUS_FAILED, exit_code_for(exc), one_line_message(exc))


def _create_exclusive(directory: Path, stem: str) -> tuple[Path, BinaryIO]:
    """Open ``stem.mcap`` (else ``stem-2.mcap``, ...) with exclusive create."""
    for k in range(1, 10_000):
        path = directory / (f"{stem}{SUFFIX}" if k == 1 else f"{stem}-{k}{SUFFIX}")
        try:
            return path, open(path, "xb")
        except FileExistsError:
            continue
        except OSError as exc:
            raise ArchiveError(f"cannot create run file {path}: {exc}") from exc
    raise ArchiveError(f"too many run files named {stem} in {directory}")
