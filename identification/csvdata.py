"""Offline input: a capture stored as CSV.

API
---
``read_capture_csv(path, *, torque_column, speed_column, time_column=None,
sample_rate_hz=None, load_speed_column=None, injected_column=None,
delimiter=",") -> CsvCapture``
``read_capture_meta(path) -> dict | None``
    The description a ``# servotune-capture: {json}`` comment line carries (the
    file ``servotune runs export --samples`` writes), else ``None``.

The file (UTF-8, a byte order mark is fine) has one header line of column
names, then one row per sample (blank lines and lines starting with ``#`` are
skipped). numpy parses it in one pass; only a file it refuses is read again line
by line, to name the line at fault. Give either ``time_column``
(seconds, uniformly spaced) or ``sample_rate_hz``. Malformed files raise
:class:`~identification.errors.DataFileError` naming the line.
"""

from __future__ import annotations

import csv
import json
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from identification.errors import DataFileError

FloatArray = NDArray[np.float64]

#: Relative deviation of a time step from the median step that is still uniform.
TIME_TOLERANCE = 0.01
#: Accepted sample period, s: 1 us (1 MHz) .. 1 s.
PERIOD_RANGE_S = (1e-6, 1.0)
MIN_ROWS = 16


@dataclass(frozen=True, eq=False)
class CsvCapture:
    """Samples read from a CSV file.

    Attributes
    ----------
    sample_period_s : float
        Sample period, s.
    torque_nm : ndarray, shape (n,)
        Torque demand, N m.
    speed_rad_s : ndarray, shape (n,)
        Measured speed, rad/s.
    time_s : ndarray, shape (n,)
        Sample instants, s (from the time column, else k / sample rate).
    load_speed_rad_s : ndarray, shape (n,), or None
        Load-side speed, rad/s.
    injected_nm : ndarray, shape (n,), or None
        Injected torque offset, N m.
    """

    sample_period_s: float
    torque_nm: FloatArray
    speed_rad_s: FloatArray
    time_s: FloatArray
    load_speed_rad_s: FloatArray | None = None
    injected_nm: FloatArray | None = None


def read_capture_csv(
    path: str | Path,
    *,
    torque_column: str,
    speed_column: str,
    time_column: str | None = None,
    sample_rate_hz: float | None = None,
    load_speed_column: str | None = None,
    injected_column: str | None = None,
    delimiter: str = ",",
) -> CsvCapture:
    """Read a capture from CSV.

    Parameters
    ----------
    path : str or Path
        File to read.
    torque_column, speed_column : str
        Names of the torque demand (N m) and speed (rad/s) columns.
    time_column : str, optional
        Name of the time column, s; the steps must be uniform.
    sample_rate_hz : float, optional
        Sample rate, Hz, when there is no time column.
    load_speed_column, injected_column : str, optional
        Load speed (rad/s) and injected torque offset (N m) columns.
    delimiter : str
        Field separator.

    Returns
    -------
    CsvCapture

    Raises
    ------
    DataFileError
        Missing file or column, wrong field count, non-numeric or non-finite
        value, non-uniform or non-increasing time, too few rows (with the line).
    """
    path = Path(path)
    if (time_column is None) == (sample_rate_hz is None):
        raise DataFileError("give exactly one of time_column and sample_rate_hz")
    if sample_rate_hz is not None:
        low_hz, high_hz = 1.0 / PERIOD_RANGE_S[1], 1.0 / PERIOD_RANGE_S[0]
        if not (math.isfinite(sample_rate_hz) and low_hz <= sample_rate_hz <= high_hz):
            raise DataFileError(
                f"sample rate {sample_rate_hz!r} Hz is outside the accepted range "
                f"{low_hz:g}..{high_hz:g} Hz"
            )
    wanted = {
        "time": time_column,
        "torque": torque_column,
        "speed": speed_column,
        "load speed": load_speed_column,
        "injected torque": injected_column,
    }
    header_line, header = _read_header(path, delimiter)
    index: dict[str, int] = {}
    for role, column in wanted.items():
        if column is None:
            continue
        if column not in header:
            raise DataFileError(
                f"{path}: line {header_line}: no {role} column {column!r}; "
                f"columns are {', '.join(header)}"
            )
        index[role] = header.index(column)
    table = _fast_table(path, header_line, len(header), delimiter)
    if table is None:  # something numpy could not read: find and name it line by line
        table = _slow_table(path, header, index, delimiter)
    arrays = {role: np.ascontiguousarray(table[:, i]) for role, i in index.items()}
    n = table.shape[0]
    if n < MIN_ROWS:
        raise DataFileError(f"{path}: {n} data rows; at least {MIN_ROWS} are needed")
    for role, values in arrays.items():
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            k = int(bad[0])
            raise DataFileError(
                f"{path}: line {_line_of(path, k)}: {header[index[role]]} value "
                f"{float(values[k])!r} is not finite"
            )
    if time_column is not None:
        time = arrays["time"]
        steps = np.diff(time)
        back = np.flatnonzero(steps <= 0.0)
        if back.size:
            k = int(back[0]) + 1
            raise DataFileError(
                f"{path}: line {_line_of(path, k)}: {time_column} {time[k]:.9g} s is not after "
                f"the previous {time[k - 1]:.9g} s (time must increase)"
            )
        period = float(np.median(steps))
        low_s, high_s = PERIOD_RANGE_S
        if not low_s <= period <= high_s:
            raise DataFileError(
                f"{path}: {time_column}: sample period {period:.6g} s is outside the accepted "
                f"range {low_s:g}..{high_s:g} s (is the time in seconds?)"
            )
        bad = np.flatnonzero(np.abs(steps - period) > TIME_TOLERANCE * period)
        if bad.size:
            k = int(bad[0]) + 1
            raise DataFileError(
                f"{path}: line {_line_of(path, k)}: time step {steps[k - 1]:.6g} s differs from "
                f"the sample period {period:.6g} s (non-uniform or missing samples)"
            )
    else:
        assert sample_rate_hz is not None
        period = 1.0 / sample_rate_hz
        time = np.arange(n, dtype=np.float64) * period
    return CsvCapture(
        sample_period_s=period,
        torque_nm=arrays["torque"],
        speed_rad_s=arrays["speed"],
        time_s=time,
        load_speed_rad_s=arrays.get("load speed"),
        injected_nm=arrays.get("injected torque"),
    )


#: Start of the comment line that describes an exported capture (JSON follows).
META_PREFIX = "# servotune-capture:"


def read_capture_meta(path: str | Path) -> dict[str, Any] | None:
    """The capture description of an exported CSV file, or ``None`` when it has none.

    Only the comment lines before the header are looked at.

    Raises
    ------
    DataFileError
        The description is there but is not a JSON object.
    """
    path = Path(path)
    try:
        with _open_text(path) as file:
            for number, line in enumerate(file, start=1):
                if line.startswith(META_PREFIX):
                    try:
                        meta = json.loads(line[len(META_PREFIX) :])
                    except ValueError as exc:
                        raise DataFileError(
                            f"{path}: line {number}: capture description is not JSON ({exc})"
                        ) from None
                    if not isinstance(meta, dict):
                        raise DataFileError(
                            f"{path}: line {number}: capture description is not a JSON object"
                        )
                    return meta
                if _is_record(line):
                    return None
    except UnicodeDecodeError as exc:
        raise DataFileError(f"{path}: not a UTF-8 text file ({exc.reason})") from None
    return None


def _is_record(line: str) -> bool:
    stripped = line.strip()
    return bool(stripped) and not stripped.startswith("#")


def _open_text(path: Path) -> TextIO:
    try:
        # utf-8-sig: spreadsheet exports start with a byte order mark.
        return path.open(encoding="utf-8-sig", newline="")
    except OSError as exc:
        raise DataFileError(f"{path}: cannot read: {exc.strerror or exc}") from None


def _read_header(path: Path, delimiter: str) -> tuple[int, list[str]]:
    """Line number and column names of the first record."""
    try:
        with _open_text(path) as file:
            for number, line in enumerate(file, start=1):
                if _is_record(line):
                    row = next(csv.reader([line], delimiter=delimiter))
                    return number, [name.strip() for name in row]
    except UnicodeDecodeError as exc:
        raise DataFileError(f"{path}: not a UTF-8 text file ({exc.reason})") from None
    except csv.Error as exc:
        raise DataFileError(f"{path}: {exc}") from None
    except OSError as exc:
        raise DataFileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    raise DataFileError(f"{path}: the file is empty")


def _fast_table(path: Path, header_line: int, n_columns: int, delimiter: str) -> FloatArray | None:
    """Every data row as floats, parsed by numpy in C; ``None`` if anything is unusual."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data": MIN_ROWS says it better
            table = np.loadtxt(
                path,
                dtype=np.float64,
                delimiter=delimiter,
                comments="#",
                skiprows=header_line,
                ndmin=2,
                encoding="utf-8-sig",
            )
    except (ValueError, UnicodeDecodeError, OSError):
        return None
    if table.shape[0] and table.shape[1] != n_columns:
        return None
    return table.reshape(-1, n_columns) if table.size == 0 else table


def _slow_table(path: Path, header: list[str], index: dict[str, int], delimiter: str) -> FloatArray:
    """Row by row with the line of each problem (only for files numpy refused)."""
    columns: dict[str, list[float]] = {role: [] for role in index}
    n_columns = max(len(header), 1)
    try:
        with _open_text(path) as file:
            records = ((n, line) for n, line in enumerate(file, start=1) if _is_record(line))
            next(records)  # the header
            for line_number, line in records:
                row = next(csv.reader([line], delimiter=delimiter))
                if len(row) != len(header):
                    raise DataFileError(
                        f"{path}: line {line_number}: expected {len(header)} fields, got {len(row)}"
                    )
                for role, i in index.items():
                    field = row[i].strip()
                    try:
                        value = float(field)
                    except ValueError:
                        raise DataFileError(
                            f"{path}: line {line_number}: {header[i]} value {field!r} "
                            "is not a number"
                        ) from None
                    if not math.isfinite(value):
                        raise DataFileError(
                            f"{path}: line {line_number}: {header[i]} value {field!r} is not finite"
                        )
                    columns[role].append(value)
    except UnicodeDecodeError as exc:
        raise DataFileError(f"{path}: not a UTF-8 text file ({exc.reason})") from None
    except csv.Error as exc:
        raise DataFileError(f"{path}: {exc}") from None
    table = np.zeros((len(next(iter(columns.values()), [])), n_columns))
    for role, i in index.items():
        table[:, i] = columns[role]
    return table


def _line_of(path: Path, k: int) -> int:
    """Line number in the file of data row ``k`` (0-based, after the header)."""
    with _open_text(path) as file:
        seen = -2  # the header is record -1
        for number, line in enumerate(file, start=1):
            if _is_record(line):
                seen += 1
                if seen == k:
                    return number
    return -1
