"""The on-disk format of a servotune run file: topics, JSON schemas, names, encoding.

Shared by the writer (:mod:`tuner.archive`), the reader (:mod:`tuner.archive.reader`)
and the exports (:mod:`tuner.archive.export`). Every message is JSON
(``message_encoding="json"``) with a JSON schema (``encoding="jsonschema"``),
so Foxglove opens and plots the file as it is, except the sample blocks of the
captures (``/capture/<name>``): those are binary columns (:data:`BLOCK_ENCODING`,
layout below), a quarter of the size of JSON numbers and read without parsing; their
JSON preview topic (``/capture/<name>/preview``) is what Foxglove plots. Files
written before (JSON sample blocks) are still read.

Binary sample block (``message_encoding`` and schema encoding
``servotune.columns.v1``), all little-endian::

    offset  size  field
    0       4     magic b"STB1"
    4       4     block           uint32, block number from 0
    8       8     first_index     uint64, sample index of the block's first sample
    16      4     count           uint32, samples in the block (n)
    20      8     sample_period_s float64, s
    28      ...   one column per signal, in the channel's ``signals`` order: n values
                  of the signal's dtype (channel metadata ``dtypes``: ``<f8``, ``<f4``,
                  ``<i8``, ``<u2``, ... or ``|b1``, a bool as one byte 0/1); NaN stays NaN

The schema record (:func:`block_schema`) states the same as JSON text.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import struct
from collections.abc import Iterable, Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from tuner.errors import ArchiveError, InputError

MCAP_MAGIC = b"\x89MCAP0\r\n"
SUFFIX = ".mcap"
DEFAULT_ARCHIVE_DIR = "servotune-runs"
ARCHIVE_ENVVAR = "SERVOTUNE_ARCHIVE"

TOPIC_META = "/run/meta"
TOPIC_END = "/run/end"
TOPIC_IDENTITY = "/drive/identity"
TOPIC_PARAMETERS = "/drive/parameters"
TOPIC_FRAMES = "/can/frames"
CAPTURE_PREFIX = "/capture/"
RESULT_PREFIX = "/result/"
PREVIEW_SUFFIX = "/preview"

STATUS_OK = "ok"
STATUS_FAILED = "failed"
STATUS_INTERRUPTED = "interrupted"
STATUS_RECOVERED = "recovered"
# Not written by anybody: what a reader calls a file without a /run/end message.
STATUS_UNFINISHED = "unfinished"
STATUS_TRUNCATED = "truncated"
# Also a reader's word: a closed file with a chunk that fails its CRC (or does not parse).
STATUS_DAMAGED = "damaged"

_NAME_PART = re.compile(r"[^A-Za-z0-9_.]+")

_NUMBER_ARRAY = {"type": "array", "items": {"type": ["number", "boolean", "null"]}}
_ANY_OBJECT: dict[str, Any] = {"type": "object", "additionalProperties": True}

SCHEMA_META: dict[str, Any] = {
    "title": "servotune.RunMeta",
    "type": "object",
    "properties": {
        "run": {"type": "string", "description": "run name (file stem)"},
        "command": {"type": "string"},
        "node": {"type": ["integer", "null"]},
        "argv": {"type": "array", "items": {"type": "string"}},
        "command_line": {"type": "string"},
        "tool_version": {"type": "string"},
        "started": {"type": "string", "description": "ISO 8601, UTC"},
        "started_ns": {"type": "integer", "description": "ns since the Unix epoch"},
        "host": {"type": "string"},
        "python": {"type": "string"},
        "extra": _ANY_OBJECT,
    },
    "required": ["run", "command", "argv", "tool_version", "started", "started_ns"],
}

SCHEMA_END: dict[str, Any] = {
    "title": "servotune.RunEnd",
    "type": "object",
    "properties": {
        "status": {"type": "string", "enum": ["ok", "failed", "interrupted", "recovered"]},
        "exit_code": {"type": ["integer", "null"]},
        "finished": {"type": "string", "description": "ISO 8601, UTC"},
        "error": {"type": ["string", "null"]},
        "original_end": {"type": ["object", "null"]},
        "damaged_chunks": {"type": "integer", "description": "recovery: chunks skipped"},
    },
    "required": ["status", "exit_code", "finished"],
}

SCHEMA_IDENTITY: dict[str, Any] = {
    "title": "servotune.DriveIdentity",
    "type": "object",
    "properties": {"identity": _ANY_OBJECT},
    "required": ["identity"],
}

SCHEMA_PARAMETERS: dict[str, Any] = {
    "title": "servotune.DriveParameters",
    "type": "object",
    "properties": {
        "tag": {"type": "string", "description": "before, after, backup, ..."},
        "parameters": _ANY_OBJECT,
    },
    "required": ["tag", "parameters"],
}

SCHEMA_FRAMES: dict[str, Any] = {
    "title": "servotune.CanFrameBatch",
    "type": "object",
    "properties": {
        "count": {"type": "integer"},
        "frames": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "timestamp": {"type": "number", "description": "s, python-can timestamp"},
                    "arbitration_id": {"type": "integer"},
                    "is_extended_id": {"type": "boolean"},
                    "dlc": {"type": "integer"},
                    "data": {"type": "string", "description": "payload, hex"},
                    "direction": {"type": "string", "enum": ["rx", "tx"]},
                    "is_error_frame": {"type": "boolean"},
                    "is_remote_frame": {"type": "boolean"},
                    "is_fd": {"type": "boolean"},
                    "bitrate_switch": {"type": "boolean"},
                    "error_state_indicator": {"type": "boolean"},
                    "channel": {"type": ["string", "integer", "null"]},
                },
                "required": ["timestamp", "arbitration_id", "dlc", "data", "direction"],
            },
        },
    },
    "required": ["count", "frames"],
}

SCHEMA_RESULT: dict[str, Any] = {
    "title": "servotune.Result",
    "type": "object",
    "additionalProperties": True,
}


def capture_schema(name: str, signals: list[str]) -> dict[str, Any]:
    """JSON schema of one capture block: one array per signal plus the block position."""
    properties: dict[str, Any] = {
        "block": {"type": "integer", "description": "block number, from 0"},
        "first_index": {"type": "integer", "description": "sample index of the first entry"},
        "count": {"type": "integer", "description": "samples in this block"},
        "sample_period_s": {"type": "number"},
    }
    for signal in signals:
        properties[signal] = _NUMBER_ARRAY
    return {
        "title": f"servotune.Capture.{name}",
        "type": "object",
        "properties": properties,
        "required": ["block", "first_index", "count", "sample_period_s", *signals],
    }


#: ``message_encoding`` (and schema encoding) of binary capture blocks (layout above).
BLOCK_ENCODING = "servotune.columns.v1"
BLOCK_MAGIC = b"STB1"
#: magic, block, first_index, count, sample_period_s (little-endian, no padding).
BLOCK_HEADER = struct.Struct("<4sIQId")
#: dtype of a signal whose dtype the writer was not told.
DEFAULT_DTYPE = "<f8"


def block_dtype(text: str) -> np.dtype[Any]:
    """The little-endian dtype a signal of dtype ``text`` is stored in.

    Raises
    ------
    InputError
        Not a bool, integer or float dtype.
    """
    try:
        dtype = np.dtype(text)
    except TypeError as exc:
        raise InputError(f"not a numpy dtype: {text!r}") from exc
    if dtype.kind == "b":
        return np.dtype("|b1")
    if dtype.kind not in "iuf":
        raise InputError(f"a capture signal must be bool, integer or float, not {dtype}")
    return dtype.newbyteorder("<")


def block_schema(name: str, signals: list[str], dtypes: Mapping[str, str]) -> dict[str, Any]:
    """The schema record of a binary capture channel: its layout as JSON text."""
    return {
        "title": f"servotune.CaptureColumns.{name}",
        "encoding": BLOCK_ENCODING,
        "byte_order": "little",
        "header": [
            {"name": "magic", "type": "bytes4", "value": BLOCK_MAGIC.decode()},
            {"name": "block", "type": "uint32"},
            {"name": "first_index", "type": "uint64"},
            {"name": "count", "type": "uint32"},
            {"name": "sample_period_s", "type": "float64"},
        ],
        "columns": [{"name": s, "dtype": dtypes[s], "length": "count"} for s in signals],
    }


def encode_block(
    block: int,
    first_index: int,
    sample_period_s: float,
    columns: list[np.ndarray],
    dtypes: list[np.dtype[Any]],
) -> bytes:
    """One binary sample block (layout in the module doc); columns of equal length."""
    count = len(columns[0]) if columns else 0
    parts = [BLOCK_HEADER.pack(BLOCK_MAGIC, block, first_index, count, sample_period_s)]
    for column, dtype in zip(columns, dtypes, strict=True):
        parts.append(np.ascontiguousarray(column, dtype=dtype).tobytes())
    return b"".join(parts)


def decode_block(data: bytes, dtypes: list[np.dtype[Any]]) -> tuple[int, int, list[np.ndarray]]:
    """``(first_index, count, columns)`` of a binary sample block.

    Raises
    ------
    ValueError
        Not a block of this layout, or its length does not match its count.
    """
    if len(data) < BLOCK_HEADER.size:
        raise ValueError(f"sample block of {len(data)} bytes is shorter than its header")
    magic, _block, first_index, count, _period = BLOCK_HEADER.unpack_from(data)
    if magic != BLOCK_MAGIC:
        raise ValueError(f"sample block starts with {magic!r}, not {BLOCK_MAGIC!r}")
    expected = BLOCK_HEADER.size + count * sum(d.itemsize for d in dtypes)
    if len(data) != expected:
        raise ValueError(f"sample block of {count} samples has {len(data)} bytes, not {expected}")
    columns = []
    offset = BLOCK_HEADER.size
    for dtype in dtypes:
        columns.append(np.frombuffer(data, dtype=dtype, count=count, offset=offset))
        offset += count * dtype.itemsize
    return first_index, count, columns


def preview_capture_schema(name: str, signals: list[str]) -> dict[str, Any]:
    """JSON schema of the decimated scalar preview of a capture (one sample per message)."""
    properties: dict[str, Any] = {"index": {"type": "integer", "description": "sample index"}}
    for signal in signals:
        properties[signal] = {"type": ["number", "boolean", "null"]}
    return {
        "title": f"servotune.CapturePreview.{name}",
        "type": "object",
        "properties": properties,
        "required": ["index", *signals],
    }


def schema_bytes(schema: Mapping[str, Any]) -> bytes:
    """The schema as the bytes stored in the MCAP schema record."""
    return json.dumps(schema, separators=(",", ":")).encode()


def clean_name(text: str) -> str:
    """Make ``text`` safe as a topic part or a file-name part (no slashes, no spaces)."""
    cleaned = _NAME_PART.sub("_", text).strip("_")
    return cleaned or "unnamed"


def run_file_stem(command: str, node: int | None, when: datetime) -> str:
    """``YYYYmmddTHHMMSSZ-<command>-node<N>``, the stem of a new run file (UTC)."""
    stamp = when.astimezone(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    node_part = f"-node{node}" if node is not None else ""
    return f"{stamp}-{clean_name(command)}{node_part}"


def iso_utc(time_ns: int) -> str:
    """ISO 8601 UTC text with milliseconds for a time in ns since the epoch."""
    when = datetime.fromtimestamp(time_ns / 1e9, tz=timezone.utc)
    return when.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def to_jsonable(value: Any) -> Any:
    """Turn numpy values, dataclasses, paths and non-finite floats into plain JSON.

    NaN and infinities become ``null`` (strict JSON has no NaN, and Foxglove
    rejects it).
    """
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (str, int, bool)) or value is None:
        return value
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        return to_jsonable(value.item())
    if isinstance(value, complex):
        return {"re": to_jsonable(value.real), "im": to_jsonable(value.imag)}
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [to_jsonable(v) for v in value]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_jsonable(dataclasses.asdict(value))
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot store a {type(value).__name__} in a run file")


def array_to_json(values: np.ndarray) -> list[Any]:
    """A 1-D array as a JSON list; the fast path skips the walk when all is finite."""
    if values.dtype.kind == "f" and not np.all(np.isfinite(values)):
        return [float(v) if math.isfinite(v) else None for v in values.tolist()]
    result: list[Any] = values.tolist()
    return result


def encode(obj: Any) -> bytes:
    """Compact strict JSON bytes of an already JSON-able object."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def create_exclusive(candidates: Iterable[Path], what: str) -> tuple[Path, BinaryIO]:
    """Open the first of ``candidates`` that does not exist yet (exclusive create).

    Run files and recovered copies are never overwritten. ``what`` names the file
    in the errors (:class:`~tuner.errors.ArchiveError`).
    """
    last: Path | None = None
    for path in candidates:
        last = path
        try:
            return path, open(path, "xb")
        except FileExistsError:
            continue
        except OSError as exc:
            raise ArchiveError(f"cannot create {what} {path}: {exc}") from exc
    raise ArchiveError(f"too many files like {last}: clean up the archive")
