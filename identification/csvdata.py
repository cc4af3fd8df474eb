"""Offline input: a capture stored as CSV.

API
---
``read_capture_csv(path, *, torque_column, speed_column, time_column=None,
sample_rate_hz=None, load_speed_column=None, injected_column=None,
delimiter=",") -> CsvCapture``

The file has one header line of column names, then one row per sample (blank
lines and lines starting with ``#`` are skipped). Give either ``time_column``
(seconds, uniformly spaced) or ``sample_rate_hz``. Malformed files raise
:class:`~identification.errors.DataFileError` naming the line.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from identification.errors import DataFileError

FloatArray = NDArray[np.float64]

#: Relative deviation of a time step from the median step that is still uniform.
TIME_TOLERANCE = 0.01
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
    if sample_rate_hz is not None and not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
        raise DataFileError(f"sample rate must be positive, got {sample_rate_hz!r} Hz")
    wanted = {
        "time": time_column,
        "torque": torque_column,
        "speed": speed_column,
        "load speed": load_speed_column,
        "injected torque": injected_column,
    }
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise DataFileError(f"{path}: cannot read: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise DataFileError(f"{path}: not a UTF-8 text file ({exc.reason})") from exc
    # Keep each record's line number in the file (comments and blanks are skipped).
    numbered = [
        (number, line)
        for number, line in enumerate(text.splitlines(), start=1)
        if line.strip() and not line.lstrip().startswith("#")
    ]
    if not numbered:
        raise DataFileError(f"{path}: the file is empty")
    try:
        rows = list(csv.reader([line for _, line in numbered], delimiter=delimiter))
    except csv.Error as exc:
        raise DataFileError(f"{path}: {exc}") from exc
    header_line, header = numbered[0][0], [name.strip() for name in rows[0]]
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
    columns: dict[str, list[float]] = {role: [] for role in index}
    lines: list[int] = []
    for (line, _), row in zip(numbered[1:], rows[1:], strict=True):
        if len(row) != len(header):
            raise DataFileError(
                f"{path}: line {line}: expected {len(header)} fields, got {len(row)}"
            )
        for role, i in index.items():
            field = row[i].strip()
            try:
                value = float(field)
            except ValueError:
                raise DataFileError(
                    f"{path}: line {line}: {header[i]} value {field!r} is not a number"
                ) from None
            if not math.isfinite(value):
                raise DataFileError(
                    f"{path}: line {line}: {header[i]} value {field!r} is not finite"
                )
            columns[role].append(value)
        lines.append(line)
    if len(lines) < MIN_ROWS:
        raise DataFileError(f"{path}: {len(lines)} data rows; at least {MIN_ROWS} are needed")
    arrays = {role: np.asarray(values, dtype=np.float64) for role, values in columns.items()}
    if time_column is not None:
        time = arrays["time"]
        steps = np.diff(time)
        period = float(np.median(steps))
        if period <= 0.0:
            raise DataFileError(f"{path}: time column {time_column!r} does not increase")
        bad = np.flatnonzero(np.abs(steps - period) > TIME_TOLERANCE * period)
        if bad.size:
            k = int(bad[0]) + 1
            raise DataFileError(
                f"{path}: line {lines[k]}: time step {steps[k - 1]:.6g} s differs from the "
                f"sample period {period:.6g} s (non-uniform or missing samples)"
            )
    else:
        assert sample_rate_hz is not None
        period = 1.0 / sample_rate_hz
        time = np.arange(len(lines), dtype=np.float64) * period
    return CsvCapture(
        sample_period_s=period,
        torque_nm=arrays["torque"],
        speed_rad_s=arrays["speed"],
        time_s=time,
        load_speed_rad_s=arrays.get("load speed"),
        injected_nm=arrays.get("injected torque"),
    )
