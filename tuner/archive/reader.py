"""Reading run files: one run, the archive index, and the recovery of truncated files.

The API is documented in :mod:`tuner.archive`, which re-exports it.
"""

from __future__ import annotations

import contextlib
import io
import json
import mmap
import os
import struct
import time
from collections.abc import Callable, Collection, Generator, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import can
import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, MessageIndex, Schema
from mcap.stream_reader import breakup_chunk, get_chunk_data_stream
from mcap.writer import CompressionType, Writer

from tuner import __version__
from tuner.archive.format import (
    BLOCK_ENCODING,
    CAPTURE_PREFIX,
    DEFAULT_DTYPE,
    MCAP_MAGIC,
    PREVIEW_SUFFIX,
    RESULT_PREFIX,
    SCHEMA_END,
    STATUS_DAMAGED,
    STATUS_RECOVERED,
    STATUS_TRUNCATED,
    STATUS_UNFINISHED,
    SUFFIX,
    TOPIC_END,
    TOPIC_FRAMES,
    TOPIC_IDENTITY,
    TOPIC_META,
    TOPIC_PARAMETERS,
    block_dtype,
    create_exclusive,
    decode_block,
    encode,
    iso_utc,
    schema_bytes,
)
from tuner.errors import ArchiveError, InputError

_SUMMARY_TOPICS = (TOPIC_META, TOPIC_END)


@dataclass
class RunCapture:
    """One capture of a run.

    Attributes
    ----------
    name : str
        Capture name.
    sample_period_s : float
        Sample period, s.
    signals : dict of str to numpy.ndarray, each shape (n,)
        The samples per signal, in the dtype they were written with.
    meta : dict
        What the writer said about the capture.
    """

    name: str
    sample_period_s: float
    signals: dict[str, np.ndarray]
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_samples(self) -> int:
        """Number of samples per signal."""
        return len(next(iter(self.signals.values()))) if self.signals else 0


@dataclass
class Run:
    """Everything one run file holds (see :mod:`tuner.archive` for the topics)."""

    path: Path
    meta: dict[str, Any]
    identity: dict[str, Any] | None = None
    parameters: dict[str, dict[str, Any]] = field(default_factory=dict)
    captures: dict[str, RunCapture] = field(default_factory=dict)
    results: dict[str, dict[str, Any]] = field(default_factory=dict)
    end: dict[str, Any] | None = None
    frames: list[can.Message] = field(default_factory=list)

    @property
    def name(self) -> str:
        """Run name: the file's stem."""
        return self.path.stem

    @property
    def command(self) -> str:
        """The command that wrote the run."""
        return str(self.meta.get("command", "?"))

    @property
    def node(self) -> int | None:
        """The CANopen node id of the run."""
        node = self.meta.get("node")
        return int(node) if node is not None else None

    @property
    def status(self) -> str:
        """``ok``, ``failed``, ``interrupted``, ``recovered``, or ``unfinished``."""
        return str(self.end["status"]) if self.end else STATUS_UNFINISHED


@dataclass(frozen=True)
class RunSummary:
    """One line of ``servotune runs list``."""

    path: Path
    run: str
    command: str
    node: int | None
    started: str
    started_ns: int
    result: str
    results: tuple[str, ...] = ()
    summary: str = ""

    def as_json(self) -> dict[str, Any]:
        """The JSON object of ``runs list --json``."""
        return {
            "run": self.run,
            "command": self.command,
            "node": self.node,
            "started": self.started,
            "result": self.result,
            "results": list(self.results),
            "summary": self.summary,
            "path": str(self.path),
        }


def is_complete(path: Path) -> bool:
    """True if the file ends with the MCAP footer magic (it was closed properly)."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            if size < 2 * len(MCAP_MAGIC):
                return False
            head = f.read(len(MCAP_MAGIC))
            f.seek(-len(MCAP_MAGIC), os.SEEK_END)
            tail = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise ArchiveError(f"cannot read run file {path}: {exc}") from exc
    if head != MCAP_MAGIC:
        raise ArchiveError(f"{path} is not an MCAP run file")
    return tail == MCAP_MAGIC


def _truncated(path: Path) -> ArchiveError:
    return ArchiveError(
        f"run file {path} is truncated; run `servotune runs recover {path}` to make a valid copy"
    )


def _open_checked(path: Path) -> BinaryIO:
    if not path.is_file():
        raise ArchiveError(f"no run file {path}")
    if not is_complete(path):
        raise _truncated(path)
    return open(path, "rb")


def _iter_complete(
    path: Path, wanted: Callable[[str], bool] | None = None
) -> Iterator[tuple[Channel, Message]]:
    """Messages of a complete file in file order; ``wanted`` picks topics (chunks are skipped)."""
    with _open_checked(path) as f:
        reader = SeekingReader(f, validate_crcs=True)
        try:
            summary = reader.get_summary()
            if summary is not None and summary.chunk_indexes:
                yield from _iter_chunks(f, summary, wanted)
                return
            topics = None
            if wanted is not None:
                channels = summary.channels.values() if summary is not None else ()
                topics = [c.topic for c in channels if wanted(c.topic)]
            for _schema, channel, message in reader.iter_messages(
                topics=topics, log_time_order=False
            ):
                yield channel, message
        except ArchiveError:
            raise
        except Exception as exc:  # any mcap/zstd/struct error: the file is damaged
            raise ArchiveError(
                f"run file {path} is damaged ({type(exc).__name__}: {exc}); "
                f"run `servotune runs recover {path}` to save what it holds"
            ) from exc


_CHUNK_RECORD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")


def _iter_chunks(
    f: BinaryIO, summary: Any, wanted: Callable[[str], bool] | None
) -> Iterator[tuple[Channel, Message]]:
    """Messages chunk by chunk in file order, one chunk decompressed at a time.

    (mcap's ``iter_messages(log_time_order=False)`` queues every chunk's messages
    before yielding the first: an hour of capture blocks would all be in memory.)
    """
    channels = summary.channels
    keep = {cid for cid, c in channels.items() if wanted is None or wanted(c.topic)}
    for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        if index.message_index_offsets and not keep.intersection(index.message_index_offsets):
            continue
        starts = _message_starts(f, index, keep)
        f.seek(index.chunk_start_offset + 1 + 8)
        chunk = Chunk.read(ReadDataStream(f))
        stream, length = get_chunk_data_stream(chunk, validate_crc=True)
        data = stream.read(length)
        if starts is not None:
            # The chunk's message indexes say where the wanted messages are: the others
            # (a capture's preview has 25 per block) are not even stepped over.
            for pos in starts:
                yield _message_at(data, pos, length, channels)
            continue
        # Only the wanted messages become objects.
        pos = 0
        while pos < length:
            opcode, size = _CHUNK_RECORD.unpack_from(data, pos)
            if opcode == Opcode.MESSAGE:
                (channel_id,) = _CHANNEL_ID.unpack_from(data, pos + _CHUNK_RECORD.size)
                if channel_id in keep:
                    yield _message_at(data, pos, length, channels)
            pos += _CHUNK_RECORD.size + size
        if pos != length:
            raise ArchiveError("a chunk's records overrun its end")


_CHANNEL_ID = struct.Struct("<H")


def _message_starts(f: BinaryIO, index: Any, keep: set[int]) -> list[int] | None:
    """Offsets of the wanted channels' messages in a chunk's records, in file order,
    from its message indexes (``None`` when the chunk has none: step through it)."""
    if not index.message_index_offsets:
        return None
    starts: list[int] = []
    for channel_id, offset in index.message_index_offsets.items():
        if channel_id not in keep:
            continue
        f.seek(offset)
        opcode, _size = _CHUNK_RECORD.unpack(f.read(_CHUNK_RECORD.size))
        if opcode != Opcode.MESSAGE_INDEX:
            raise ArchiveError("a chunk's message index is not where the summary says")
        message_index = MessageIndex.read(ReadDataStream(f))
        starts.extend(at for _log_time, at in message_index.records)
    starts.sort()
    return starts


def _message_at(
    data: bytes, pos: int, length: int, channels: Mapping[int, Channel]
) -> tuple[Channel, Message]:
    """The message record at ``pos`` of a chunk's ``length`` bytes of records."""
    opcode, size = _CHUNK_RECORD.unpack_from(data, pos)
    body = pos + _CHUNK_RECORD.size
    end = body + size
    if opcode != Opcode.MESSAGE or end > length:
        raise ArchiveError("a chunk's message index points at no message")
    channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(data, body)
    message = Message(
        channel_id=channel_id,
        log_time=log_time,
        data=data[body + _MESSAGE_HEAD.size : end],
        publish_time=publish_time,
        sequence=sequence,
    )
    return channels[channel_id], message


def _decode(message: Message, path: Path) -> Any:
    try:
        return json.loads(message.data)
    except ValueError as exc:
        raise ArchiveError(f"run file {path} has a message that is not JSON: {exc}") from exc


def _frame_from_record(record: Mapping[str, Any]) -> can.Message:
    return can.Message(
        timestamp=float(record["timestamp"]),
        arbitration_id=int(record["arbitration_id"]),
        is_extended_id=bool(record.get("is_extended_id", False)),
        is_remote_frame=bool(record.get("is_remote_frame", False)),
        is_error_frame=bool(record.get("is_error_frame", False)),
        channel=record.get("channel"),
        dlc=int(record["dlc"]),
        data=bytes.fromhex(record["data"]),
        is_fd=bool(record.get("is_fd", False)),
        is_rx=record.get("direction", "rx") == "rx",
        bitrate_switch=bool(record.get("bitrate_switch", False)),
        error_state_indicator=bool(record.get("error_state_indicator", False)),
        check=False,
    )


def _column(values: list[Any], dtype: str | None) -> np.ndarray:
    if dtype:
        return np.asarray([np.nan if v is None else v for v in values], dtype=np.dtype(dtype))
    if values and all(isinstance(v, bool) for v in values):
        return np.asarray(values, dtype=bool)
    if values and all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return np.asarray(values, dtype=np.int64)
    return np.asarray(values, dtype=float)  # None (a stored NaN) becomes NaN


class _CaptureBuilder:
    """Collects the blocks of one capture: binary columns, or JSON (files before 0.x)."""

    def __init__(
        self,
        channel: Channel,
        path: Path,
        expected_blocks: int = 1,
        signals: Collection[str] | None = None,
    ) -> None:
        meta = channel.metadata
        self.path = path
        self.name = channel.topic[len(CAPTURE_PREFIX) :]
        try:
            self.signals: list[str] = json.loads(meta.get("signals", "[]"))
            self.dtypes: dict[str, str] = json.loads(meta.get("dtypes", "{}"))
            self.meta: dict[str, Any] = json.loads(meta.get("meta", "{}"))
            self.sample_period_s = float(meta.get("sample_period_s", "nan"))
            if not isinstance(self.dtypes, dict) or not isinstance(self.signals, list):
                raise ValueError("signals or dtypes of the wrong kind")
        except ValueError as exc:
            raise ArchiveError(
                f"run file {path} is damaged (capture {self.name}: {exc}); "
                f"run `servotune runs recover {path}` to save what it holds"
            ) from None
        # The columns kept (every block is still decoded and checked): an hour's unused
        # columns would hold hundreds of MB.
        self.kept = [i for i, s in enumerate(self.signals) if signals is None or s in signals]
        self.binary = channel.message_encoding == BLOCK_ENCODING
        self.blocks: list[tuple[int, dict[str, Any]]] = []
        # Binary blocks are copied into preallocated columns as they arrive (their bytes
        # go at once): ``expected_blocks`` (from the file's statistics) sizes them.
        self.expected_blocks = max(1, expected_blocks)
        self.arrays: list[np.ndarray] = []
        self.filled = 0
        self.firsts: list[int] = []  # first index and place of each block, to keep order
        self.places: list[tuple[int, int]] = []
        if self.binary:
            try:
                self._block_dtypes = [
                    block_dtype(self.dtypes.get(s, DEFAULT_DTYPE)) for s in self.signals
                ]
            except InputError as exc:
                raise ArchiveError(f"run file {path}, capture {self.name}: {exc}") from None

    def add(self, message: Message) -> None:
        if not self.binary:
            block = _decode(message, self.path)
            self.blocks.append((int(block["first_index"]), block))
            return
        try:
            first, count, columns = decode_block(message.data, self._block_dtypes)
        except ValueError as exc:
            raise ArchiveError(f"run file {self.path}, capture {self.name}: {exc}") from None
        columns = [columns[i] for i in self.kept]
        if not self.arrays:
            size = max(count, 1) * self.expected_blocks
            self.arrays = [np.empty(size, self._block_dtypes[i]) for i in self.kept]
        elif self.filled + count > self.arrays[0].size:
            # More blocks than the statistics said (or a short first one): grow in place.
            size = max(2 * self.arrays[0].size, self.filled + count)
            for array in self.arrays:
                array.resize(size, refcheck=False)
        for array, column in zip(self.arrays, columns, strict=True):
            array[self.filled : self.filled + count] = column
        self.firsts.append(first)
        self.places.append((self.filled, count))
        self.filled += count

    def build(self) -> RunCapture:
        signals: dict[str, np.ndarray] = {}
        if self.binary:
            order = np.argsort(np.asarray(self.firsts, dtype=np.int64), kind="stable")
            in_order = bool(np.all(order == np.arange(order.size)))
            for j, i in enumerate(self.kept):
                signal = self.signals[i]
                if not self.arrays:
                    signals[signal] = np.empty(0, self._block_dtypes[i])
                    continue
                array = self.arrays[j]
                if in_order:  # the usual case: trim the spare room, no copy
                    array.resize(self.filled, refcheck=False)
                else:  # blocks written out of order: one copy in first-index order
                    array = np.concatenate(
                        [array[a : a + n] for a, n in (self.places[k] for k in order)]
                    )
                signals[signal] = array
            self.arrays = []
            return RunCapture(self.name, self.sample_period_s, signals, self.meta)
        self.blocks.sort(key=lambda item: item[0])
        for signal in (self.signals[i] for i in self.kept):
            values: list[Any] = []
            for _first, block in self.blocks:
                values.extend(block[signal])
            signals[signal] = _column(values, self.dtypes.get(signal))
        return RunCapture(self.name, self.sample_period_s, signals, self.meta)


def _block_counts(path: Path) -> dict[int, int]:
    """Messages per channel id from the file's statistics (empty if it has none)."""
    try:
        with open(path, "rb") as f:
            summary = SeekingReader(f, validate_crcs=False).get_summary()
    except Exception:  # the read that follows reports a damaged file properly
        return {}
    if summary is None or summary.statistics is None:
        return {}
    return dict(summary.statistics.channel_message_counts)


def read_run(
    path: str | os.PathLike[str],
    *,
    frames: bool = False,
    signals: Collection[str] | None = None,
) -> Run:
    """Read a complete run file.

    Parameters
    ----------
    path : path
        The ``.mcap`` file.
    frames : bool
        Also load the CAN frames into ``Run.frames`` (a long run holds millions;
        :func:`iter_frames` streams them instead).
    signals : collection of str, optional
        Only these columns of the captures (default: every column); a capture's
        ``signals`` then holds those of them it has.

    Raises
    ------
    ArchiveError
        The file is missing, truncated (with the recover command to run) or damaged.
    """
    path = Path(path)
    run = Run(path=path, meta={})
    captures: dict[str, _CaptureBuilder] = {}

    def wanted(topic: str) -> bool:
        return not topic.endswith(PREVIEW_SUFFIX) and (frames or topic != TOPIC_FRAMES)

    counts = _block_counts(path)
    for channel, message in _iter_complete(path, wanted):
        topic = channel.topic
        if topic == TOPIC_FRAMES:
            if frames:
                batch = _decode(message, path)
                run.frames.extend(_frame_from_record(r) for r in batch["frames"])
            continue
        if topic.startswith(CAPTURE_PREFIX) and "/" not in topic[len(CAPTURE_PREFIX) :]:
            builder = captures.get(topic)
            if builder is None:
                builder = captures[topic] = _CaptureBuilder(
                    channel, path, counts.get(channel.id, 1), signals
                )
            builder.add(message)
            continue
        obj = _decode(message, path)
        if topic == TOPIC_META:
            run.meta = obj
        elif topic == TOPIC_END:
            run.end = obj
        elif topic == TOPIC_IDENTITY:
            run.identity = obj.get("identity", {})
        elif topic == TOPIC_PARAMETERS:
            run.parameters[str(obj["tag"])] = obj.get("parameters", {})
        elif topic.startswith(RESULT_PREFIX):
            run.results[topic[len(RESULT_PREFIX) :]] = obj
    if not run.meta:
        raise ArchiveError(f"run file {path} has no /run/meta: not a servotune run")
    run.captures = {b.name: b.build() for b in captures.values()}
    return run


def iter_frames(path: str | os.PathLike[str]) -> Iterator[can.Message]:
    """Stream the CAN frames of a complete run file, in recorded order."""
    path = Path(path)
    for _channel, message in _iter_complete(path, lambda topic: topic == TOPIC_FRAMES):
        for record in _decode(message, path)["frames"]:
            yield _frame_from_record(record)


def _summary_line(results: Mapping[str, Mapping[str, Any]]) -> str:
    parts: list[str] = []
    identify = results.get("identify")
    if identify and isinstance(identify.get("resonance_hz"), (int, float)):
        parts.append(f"resonance {identify['resonance_hz']:.1f} Hz")
    apply = results.get("apply")
    if apply and apply.get("compensator"):
        parts.append(f"compensator {apply['compensator']}")
    verify = results.get("verify")
    if verify and "passed" in verify:
        text = "passed" if verify["passed"] else "FAILED"
        if isinstance(verify.get("gain_margin_db"), (int, float)):
            text += f" GM {verify['gain_margin_db']:.1f} dB"
        parts.append(text)
    return ", ".join(parts)


def _is_summary_topic(topic: str) -> bool:
    return topic in _SUMMARY_TOPICS or topic.startswith(RESULT_PREFIX)


def _summarise(path: Path) -> RunSummary:
    meta: dict[str, Any] = {}
    end: dict[str, Any] | None = None
    results: dict[str, dict[str, Any]] = {}
    damaged = False
    if is_complete(path):
        try:
            for channel, message in _iter_complete(path, _is_summary_topic):
                topic = channel.topic
                obj = _decode(message, path)
                if topic == TOPIC_META:
                    meta = obj
                elif topic == TOPIC_END:
                    end = obj
                else:
                    results[topic[len(RESULT_PREFIX) :]] = obj
        except ArchiveError:
            damaged = True  # still listed, so that `runs recover` can be found for it
            meta, end, results = {}, None, {}
        status = str(end["status"]) if end else STATUS_UNFINISHED
    if damaged or not is_complete(path):
        status = STATUS_DAMAGED if damaged else STATUS_TRUNCATED
        with contextlib.closing(_iter_salvage(path)) as messages:
            for channel, message in messages:
                if channel.topic == TOPIC_META:
                    meta = _decode(message, path)
                    break
    return RunSummary(
        path=path,
        run=path.stem,
        command=str(meta.get("command", "?")),
        node=meta.get("node"),
        started=str(meta.get("started", "?")),
        started_ns=int(meta.get("started_ns", 0)),
        result=status,
        results=tuple(results),
        summary=_summary_line(results),
    )


def list_runs(archive_dir: str | os.PathLike[str]) -> list[RunSummary]:
    """Summaries of every run file in ``archive_dir``, oldest first.

    A missing directory is an empty archive. Files that are not run files
    are skipped.
    """
    directory = Path(archive_dir)
    if not directory.is_dir():
        return []
    summaries: list[RunSummary] = []
    for path in sorted(directory.glob(f"*{SUFFIX}")):
        try:
            summaries.append(_summarise(path))
        except ArchiveError:
            continue
    summaries.sort(key=lambda s: (s.started_ns, s.run))
    return summaries


def newest_run(
    archive_dir: str | os.PathLike[str],
    *,
    command: str | None = None,
    node: int | None = None,
    status: str | None = "ok",
    has_result: str | None = None,
) -> RunSummary | None:
    """The newest run matching every filter given, or ``None``.

    Parameters
    ----------
    archive_dir : path
        The archive directory.
    command : str, optional
        Only runs of this command.
    node : int, optional
        Only runs of this node.
    status : str or None
        Only runs that ended so (``"ok"`` by default); ``None`` for any.
    has_result : str, optional
        Only runs holding this result kind (``"identify"`` also matches ``tune`` runs).
    """
    for summary in reversed(list_runs(archive_dir)):
        if command is not None and summary.command != command:
            continue
        if node is not None and summary.node != node:
            continue
        if status is not None and summary.result != status:
            continue
        if has_result is not None and has_result not in summary.results:
            continue
        return summary
    return None


def resolve_run(archive_dir: str | os.PathLike[str], run: str) -> Path:
    """Find a run file from what a user typed.

    Accepts a path of an existing file, a run name (with or without ``.mcap``),
    a unique prefix of a name in ``archive_dir``, or ``latest``.

    Raises
    ------
    InputError
        No run or more than one matches.
    """
    given = Path(run)
    if given.is_file():
        return given
    directory = Path(archive_dir)
    names = sorted(p.name for p in directory.glob(f"*{SUFFIX}")) if directory.is_dir() else []
    if run == "latest":
        summaries = list_runs(directory)
        if not summaries:
            raise InputError(f"no runs in {directory}")
        return summaries[-1].path
    stem = run[: -len(SUFFIX)] if run.endswith(SUFFIX) else run
    if f"{stem}{SUFFIX}" in names:
        return directory / f"{stem}{SUFFIX}"
    matches = [n for n in names if n.startswith(stem)]
    if len(matches) == 1:
        return directory / matches[0]
    if not matches:
        raise InputError(f"no run {run!r} in {directory} (see `servotune runs list`)")
    shown = ", ".join(m[: -len(SUFFIX)] for m in matches[:5])
    more = f" and {len(matches) - 5} more" if len(matches) > 5 else ""
    raise InputError(f"run {run!r} is ambiguous: {shown}{more}")


# Chunk record body: start time, end time, uncompressed size (8 each), CRC (4),
# compression (4 + n), data (8 + n).
_CHUNK_HEAD = struct.Struct("<QQQII")
_COMPRESSIONS = (b"zstd", b"lz4", b"")
_MAX_CHUNK_BYTES = 1 << 30  # a bigger size field is damage (the writer's chunks are ~256 KiB)
_RECORD_HEAD = 9  # opcode (1) + length (8)
_FOOTER_RECORD = _RECORD_HEAD + 20


class _Salvage:
    """Reads what survives of a run file, record by record (not via its index).

    MCAP records are self-delimiting (opcode, length, body) and chunks carry a
    CRC of their content, so a damaged chunk is skipped and reading goes on
    with the next one; where a length itself is damaged, the next record is
    found by scanning for a chunk header that parses. A torn tail (the file
    of a killed run) ends the reading. Channels and schemas whose own chunk
    was lost are taken from the summary section, if the file has one.

    Attributes
    ----------
    damaged : int
        Damaged regions skipped (chunks that failed their CRC or did not parse).
    dropped_messages : int
        Messages read whose channel definition was lost with a damaged chunk.
    torn : bool
        The file ends inside a record (it was not closed).
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.damaged = 0
        self.dropped_messages = 0
        self.torn = False
        self._summary_read = False

    def messages(self) -> Generator[tuple[Channel, Message], None, None]:
        """Every readable message, in file order, with its channel."""
        try:
            with open(self.path, "rb") as f:
                size = os.fstat(f.fileno()).st_size
                if size <= len(MCAP_MAGIC):
                    return
                with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
                    if data[: len(MCAP_MAGIC)] != MCAP_MAGIC:
                        return
                    yield from self._records(data, len(MCAP_MAGIC))
        except OSError as exc:
            raise ArchiveError(f"cannot read run file {self.path}: {exc}") from exc

    def _records(self, data: mmap.mmap, pos: int) -> Iterator[tuple[Channel, Message]]:
        size = len(data)
        while pos + _RECORD_HEAD <= size:
            opcode = data[pos]
            length = int.from_bytes(data[pos + 1 : pos + _RECORD_HEAD], "little")
            end = pos + _RECORD_HEAD + length
            if opcode == Opcode.FOOTER and end <= size:
                return
            records = self._parse(data, opcode, pos + _RECORD_HEAD, end)
            if records is None:  # not a record boundary any more: find the next chunk
                found = self._next_chunk(data, pos + 1)
                if found is None:
                    self.torn = True
                    return
                self.damaged += 1
                pos = found
                continue
            for record in records:
                if isinstance(record, Schema):
                    self.schemas.setdefault(record.id, record)
                elif isinstance(record, Channel):
                    self.channels.setdefault(record.id, record)
                elif isinstance(record, Message):
                    channel = self._channel(record.channel_id, data)
                    if channel is None:
                        self.dropped_messages += 1
                    else:
                        yield channel, record
            pos = end

    def _parse(self, data: mmap.mmap, opcode: int, start: int, end: int) -> list[Any] | None:
        """The records of one top-level record; ``[]`` to skip it, ``None`` if not one."""
        if end > len(data) or opcode not in _KNOWN_OPCODES:
            return None
        if opcode == Opcode.CHUNK and not _is_chunk_head(data, start, end - start):
            return None
        body = data[start:end]
        if opcode == Opcode.CHUNK:
            try:
                chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
                return list(breakup_chunk(chunk, validate_crc=True))
            except Exception:  # zstd, CRC or struct errors: a damaged chunk; skip it only
                self.damaged += 1
                return []
        readers: dict[int, Callable[[ReadDataStream], Any]] = {
            Opcode.SCHEMA: Schema.read,
            Opcode.CHANNEL: Channel.read,
            Opcode.MESSAGE: lambda stream: Message.read(stream, len(body)),
        }
        read = readers.get(opcode)
        if read is None:
            return []  # header, indexes, statistics...: nothing to copy
        try:
            return [read(ReadDataStream(io.BytesIO(body)))]
        except Exception:  # a damaged record outside chunks
            return None

    def _next_chunk(self, data: mmap.mmap, pos: int) -> int | None:
        """Offset of the next chunk record whose header parses, from ``pos`` on."""
        size = len(data)
        while True:
            pos = data.find(bytes([Opcode.CHUNK]), pos)
            if pos < 0 or pos + _RECORD_HEAD > size:
                return None
            length = int.from_bytes(data[pos + 1 : pos + _RECORD_HEAD], "little")
            if pos + _RECORD_HEAD + length <= size and _is_chunk_head(
                data, pos + _RECORD_HEAD, length
            ):
                return pos
            pos += 1

    def _channel(self, channel_id: int, data: mmap.mmap) -> Channel | None:
        channel = self.channels.get(channel_id)
        if channel is None and not self._summary_read:
            self._read_summary(data)
            channel = self.channels.get(channel_id)
        return channel

    def _read_summary(self, data: mmap.mmap) -> None:
        """Schemas and channels of the summary section (complete files only)."""
        self._summary_read = True
        size = len(data)
        footer = size - len(MCAP_MAGIC) - _FOOTER_RECORD
        if footer < 0 or data[size - len(MCAP_MAGIC) :] != MCAP_MAGIC:
            return
        if data[footer] != Opcode.FOOTER:
            return
        pos = int.from_bytes(data[footer + _RECORD_HEAD : footer + _RECORD_HEAD + 8], "little")
        while pos > 0 and pos + _RECORD_HEAD <= footer:
            opcode = data[pos]
            length = int.from_bytes(data[pos + 1 : pos + _RECORD_HEAD], "little")
            end = pos + _RECORD_HEAD + length
            if opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                records = self._parse(data, opcode, pos + _RECORD_HEAD, end)
                if records is None:
                    return
                for record in records:
                    if isinstance(record, Schema):
                        self.schemas.setdefault(record.id, record)
                    else:
                        self.channels.setdefault(record.id, record)
            pos = end


_KNOWN_OPCODES = frozenset(int(op) for op in Opcode)


def _is_chunk_head(data: mmap.mmap, start: int, length: int) -> bool:
    """True if the ``length`` bytes at ``start`` begin like a chunk record body and fit it."""
    head = data[start : start + min(length, _CHUNK_HEAD.size + 4 + 8)]
    if len(head) < _CHUNK_HEAD.size:
        return False
    _start_ns, _end_ns, uncompressed, _crc, comp_len = _CHUNK_HEAD.unpack_from(head)
    at = _CHUNK_HEAD.size
    if comp_len > 4 or uncompressed > _MAX_CHUNK_BYTES or len(head) < at + comp_len + 8:
        return False
    if head[at : at + comp_len] not in _COMPRESSIONS:
        return False
    data_len = int.from_bytes(head[at + comp_len : at + comp_len + 8], "little")
    return at + comp_len + 8 + data_len <= length


def _iter_salvage(path: Path) -> Generator[tuple[Channel, Message], None, None]:
    """Messages of a possibly truncated or damaged file, in file order (see _Salvage)."""
    return _Salvage(path).messages()


def _new_exclusive(path: Path) -> BinaryIO:
    try:
        return open(path, "xb")
    except FileExistsError as exc:
        raise ArchiveError(f"{path} exists; not overwriting it (give another --out)") from exc
    except OSError as exc:
        raise ArchiveError(f"cannot create {path}: {exc}") from exc


def _reads_cleanly(path: Path) -> bool:
    try:
        for _ in _iter_complete(path):
            pass
    except ArchiveError:
        return False
    return True


def _default_recovery_target(path: Path) -> tuple[Path, BinaryIO]:
    names = (
        path.with_name(f"{path.stem}{'-recovered' if k == 1 else f'-recovered-{k}'}{SUFFIX}")
        for k in range(1, 1000)
    )
    return create_exclusive(names, "recovered copy")


def recover_run(path: str | os.PathLike[str], out: str | os.PathLike[str] | None = None) -> Path:
    """Copy what a truncated or damaged run file holds into a new, valid run file.

    Reads record by record up to the torn tail, skipping damaged chunks (their
    messages are lost, everything after them is kept), writes every message
    again and a ``/run/end`` with status ``recovered`` (the original end, if it
    survived, goes into ``original_end``; ``damaged_chunks`` counts what was
    skipped).

    Parameters
    ----------
    path : path
        The truncated file.
    out : path, optional
        The new file; ``<stem>-recovered.mcap`` next to it by default
        (``-recovered-2`` etc. if taken). Never overwritten.

    Returns
    -------
    pathlib.Path
        The new file.

    Raises
    ------
    ArchiveError
        The file is missing, complete already, holds no run metadata, or the
        copy cannot be written.
    """
    path = Path(path)
    if not path.is_file():
        raise ArchiveError(f"no run file {path}")
    if is_complete(path) and _reads_cleanly(path):
        raise ArchiveError(f"run file {path} is complete; nothing to recover")
    with contextlib.closing(_iter_salvage(path)) as messages:
        first = next(messages, None)  # the writer puts /run/meta first
    if first is None or first[0].topic != TOPIC_META:
        raise ArchiveError(f"run file {path} holds nothing recoverable (no /run/meta)")
    if out is None:
        target, stream = _default_recovery_target(path)
    else:
        target = Path(out)
        stream = _new_exclusive(target)
    try:
        with stream:
            _copy_salvaged(path, stream)
    except BaseException as exc:
        target.unlink(missing_ok=True)  # no half-written copy left behind
        if isinstance(exc, OSError):
            raise ArchiveError(f"cannot write {target}: {exc.strerror or exc}") from exc
        raise
    return target


def _copy_salvaged(path: Path, stream: BinaryIO) -> None:
    """Stream the salvageable messages of ``path`` into a new file, then a recovered end."""
    writer = Writer(stream, compression=CompressionType.ZSTD)
    writer.start(profile="", library=f"servotune {__version__} (recovered)")
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    original_end: Any = None
    last_log_time = 0
    salvage = _Salvage(path)
    for channel, message in salvage.messages():
        if channel.topic == TOPIC_END:
            with contextlib.suppress(ValueError):
                original_end = json.loads(message.data)
            continue
        if channel.id not in channel_ids:
            schema = salvage.schemas.get(channel.schema_id)
            new_schema = 0
            if schema is not None:
                if schema.id not in schema_ids:
                    schema_ids[schema.id] = writer.register_schema(
                        schema.name, schema.encoding, schema.data
                    )
                new_schema = schema_ids[schema.id]
            channel_ids[channel.id] = writer.register_channel(
                channel.topic, channel.message_encoding, new_schema, dict(channel.metadata)
            )
        writer.add_message(
            channel_ids[channel.id],
            log_time=message.log_time,
            data=message.data,
            publish_time=message.publish_time,
            sequence=message.sequence,
        )
        last_log_time = max(last_log_time, message.log_time)
    what = "truncated" if salvage.torn else "damaged"
    if salvage.damaged:
        what += f", {salvage.damaged} damaged chunk(s) skipped"
    if salvage.dropped_messages:
        what += f", {salvage.dropped_messages} message(s) without a channel dropped"
    end_schema = writer.register_schema("servotune.RunEnd", "jsonschema", schema_bytes(SCHEMA_END))
    end_channel = writer.register_channel(TOPIC_END, "json", end_schema)
    now = time.time_ns()
    end = {
        "status": STATUS_RECOVERED,
        "exit_code": None,
        "finished": iso_utc(last_log_time or now),
        "error": f"recovered from {path.name} ({what})",
        "original_end": original_end,
        "damaged_chunks": salvage.damaged,
    }
    writer.add_message(
        end_channel, log_time=max(last_log_time, now), data=encode(end), publish_time=now
    )
    writer.finish()
