"""Reading run files: one run, the archive index, and the recovery of truncated files.

The API is documented in :mod:`tuner.archive`, which re-exports it.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import can
import numpy as np
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from tuner import __version__
from tuner.archive.format import (
    CAPTURE_PREFIX,
    MCAP_MAGIC,
    PREVIEW_SUFFIX,
    RESULT_PREFIX,
    SCHEMA_END,
    STATUS_RECOVERED,
    STATUS_TRUNCATED,
    STATUS_UNFINISHED,
    SUFFIX,
    TOPIC_END,
    TOPIC_FRAMES,
    TOPIC_IDENTITY,
    TOPIC_META,
    TOPIC_PARAMETERS,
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
            topics = None
            if wanted is not None:
                summary = reader.get_summary()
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
    def __init__(self, channel: Channel) -> None:
        meta = channel.metadata
        self.name = channel.topic[len(CAPTURE_PREFIX) :]
        self.signals: list[str] = json.loads(meta.get("signals", "[]"))
        self.dtypes: dict[str, str] = json.loads(meta.get("dtypes", "{}"))
        self.meta: dict[str, Any] = json.loads(meta.get("meta", "{}"))
        self.sample_period_s = float(meta.get("sample_period_s", "nan"))
        self.blocks: list[tuple[int, dict[str, Any]]] = []

    def add(self, block: dict[str, Any]) -> None:
        self.blocks.append((int(block["first_index"]), block))

    def build(self) -> RunCapture:
        self.blocks.sort(key=lambda item: item[0])
        signals: dict[str, np.ndarray] = {}
        for signal in self.signals:
            values: list[Any] = []
            for _first, block in self.blocks:
                values.extend(block[signal])
            signals[signal] = _column(values, self.dtypes.get(signal))
        return RunCapture(self.name, self.sample_period_s, signals, self.meta)


def read_run(path: str | os.PathLike[str], *, frames: bool = False) -> Run:
    """Read a complete run file.

    Parameters
    ----------
    path : path
        The ``.mcap`` file.
    frames : bool
        Also load the CAN frames into ``Run.frames`` (a long run holds millions;
        :func:`iter_frames` streams them instead).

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

    for channel, message in _iter_complete(path, wanted):
        topic = channel.topic
        if topic == TOPIC_FRAMES:
            if frames:
                batch = _decode(message, path)
                run.frames.extend(_frame_from_record(r) for r in batch["frames"])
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
        elif topic.startswith(CAPTURE_PREFIX) and "/" not in topic[len(CAPTURE_PREFIX) :]:
            builder = captures.get(topic)
            if builder is None:
                builder = captures[topic] = _CaptureBuilder(channel)
            builder.add(obj)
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
    if is_complete(path):
        for channel, message in _iter_complete(path, _is_summary_topic):
            topic = channel.topic
            obj = _decode(message, path)
            if topic == TOPIC_META:
                meta = obj
            elif topic == TOPIC_END:
                end = obj
            else:
                results[topic[len(RESULT_PREFIX) :]] = obj
        status = str(end["status"]) if end else STATUS_UNFINISHED
    else:
        status = STATUS_TRUNCATED
        for channel, message in _iter_salvage(path):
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


def _iter_salvage(path: Path) -> Iterator[tuple[Channel, Message]]:
    """Messages of a possibly truncated file, in file order, up to the last whole chunk."""
    with open(path, "rb") as f:
        reader = NonSeekingReader(f, validate_crcs=True)
        messages = reader.iter_messages(log_time_order=False)
        while True:
            try:
                _schema, channel, message = next(messages)
            except StopIteration:
                return
            except Exception:  # mcap, zstd or struct errors: the torn tail; keep what came before
                return
            yield channel, message


def _schemas_of(path: Path) -> dict[int, Schema]:
    # NonSeekingReader keeps schemas private; read them from the record stream again.
    schemas: dict[int, Schema] = {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
        except Exception:  # stop at the torn tail, as _iter_salvage does
            pass
    return schemas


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
    for k in range(1, 1000):
        suffix = "-recovered" if k == 1 else f"-recovered-{k}"
        target = path.with_name(f"{path.stem}{suffix}{SUFFIX}")
        try:
            return target, open(target, "xb")
        except FileExistsError:
            continue
        except OSError as exc:
            raise ArchiveError(f"cannot create {target}: {exc}") from exc
    raise ArchiveError(f"too many recovered copies of {path}")


def recover_run(path: str | os.PathLike[str], out: str | os.PathLike[str] | None = None) -> Path:
    """Copy what a truncated run file holds into a new, valid run file.

    Reads up to the last whole chunk, writes every message again and a
    ``/run/end`` with status ``recovered`` (the original end, if it survived,
    goes into ``original_end``).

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
        The file is missing, complete already, or holds no run metadata.
    """
    path = Path(path)
    if not path.is_file():
        raise ArchiveError(f"no run file {path}")
    if is_complete(path) and _reads_cleanly(path):
        raise ArchiveError(f"run file {path} is complete; nothing to recover")
    first = next(_iter_salvage(path), None)  # the writer puts /run/meta first
    if first is None or first[0].topic != TOPIC_META:
        raise ArchiveError(f"run file {path} holds nothing recoverable (no /run/meta)")
    schemas = _schemas_of(path)
    if out is None:
        target, stream = _default_recovery_target(path)
    else:
        target = Path(out)
        stream = _new_exclusive(target)
    try:
        with stream:
            _copy_salvaged(path, stream, schemas)
    except BaseException:
        target.unlink(missing_ok=True)  # no half-written copy left behind
        raise
    return target


def _copy_salvaged(path: Path, stream: BinaryIO, schemas: Mapping[int, Schema]) -> None:
    """Stream the salvageable messages of ``path`` into a new file, then a recovered end."""
    writer = Writer(stream, compression=CompressionType.ZSTD)
    writer.start(profile="", library=f"servotune {__version__} (recovered)")
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    original_end: Any = None
    last_log_time = 0
    for channel, message in _iter_salvage(path):
        if channel.topic == TOPIC_END:
            original_end = json.loads(message.data)
            continue
        if channel.id not in channel_ids:
            schema = schemas.get(channel.schema_id)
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
    end_schema = writer.register_schema("servotune.RunEnd", "jsonschema", schema_bytes(SCHEMA_END))
    end_channel = writer.register_channel(TOPIC_END, "json", end_schema)
    now = time.time_ns()
    end = {
        "status": STATUS_RECOVERED,
        "exit_code": None,
        "finished": iso_utc(last_log_time or now),
        "error": f"recovered from the truncated file {path.name}",
        "original_end": original_end,
    }
    writer.add_message(
        end_channel, log_time=max(last_log_time, now), data=encode(end), publish_time=now
    )
    writer.finish()
