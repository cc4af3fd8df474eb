"""CSV captures: good files read, malformed ones refused with the line number."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from identification.csvdata import read_capture_csv
from identification.errors import DataFileError

COLUMNS = {"torque_column": "torque_nm", "speed_column": "speed_rad_s"}


def write(tmp_path: Path, rows: list[str], header: str = "t_s,torque_nm,speed_rad_s") -> Path:
    path = tmp_path / "capture.csv"
    path.write_text("# exported capture\n" + header + "\n" + "\n".join(rows) + "\n")
    return path


def good_rows(n: int = 20) -> list[str]:
    return [f"{k * 0.001:.3f},{0.1 * (-1) ** k},{10 + 0.01 * k}" for k in range(n)]


def test_reads_time_torque_and_speed(tmp_path: Path) -> None:
    cap = read_capture_csv(write(tmp_path, good_rows()), time_column="t_s", **COLUMNS)
    assert cap.sample_period_s == pytest.approx(1e-3)
    assert cap.torque_nm.size == 20 and cap.speed_rad_s[1] == pytest.approx(10.01)
    assert cap.load_speed_rad_s is None and cap.injected_nm is None


def test_reads_optional_columns_with_a_sample_rate(tmp_path: Path) -> None:
    rows = [f"{r},{k},{-k}" for k, r in enumerate(good_rows())]
    path = write(tmp_path, rows, "t_s,torque_nm,speed_rad_s,load,injected")
    cap = read_capture_csv(
        path, sample_rate_hz=500.0, load_speed_column="load", injected_column="injected", **COLUMNS
    )
    assert cap.sample_period_s == pytest.approx(2e-3)
    np.testing.assert_allclose(cap.injected_nm, -np.arange(20.0))
    assert cap.time_s[-1] == pytest.approx(19 * 2e-3)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda rows: rows.__setitem__(4, "0.004,abc,10"), r"line 7: torque_nm value 'abc'"),
        (lambda rows: rows.__setitem__(5, "0.005,0.1"), r"line 8: expected 3 fields, got 2"),
        (lambda rows: rows.__setitem__(6, "0.0065,0.1,10"), r"line 9: time step"),
        (lambda rows: rows.__setitem__(3, "0.003,nan,10"), r"line 6: .* not finite"),
        (lambda rows: rows.__delitem__(slice(5, None)), r"5 data rows"),
    ],
)
def test_malformed_files_name_the_line(tmp_path: Path, edit, message: str) -> None:
    rows = good_rows()
    edit(rows)
    with pytest.raises(DataFileError, match=message):
        read_capture_csv(write(tmp_path, rows), time_column="t_s", **COLUMNS)


def test_missing_column_and_options_are_errors(tmp_path: Path) -> None:
    path = write(tmp_path, good_rows())
    with pytest.raises(DataFileError, match=r"line 2: no speed column 'omega'"):
        read_capture_csv(path, time_column="t_s", torque_column="torque_nm", speed_column="omega")
    with pytest.raises(DataFileError, match="exactly one"):
        read_capture_csv(path, **COLUMNS)
    with pytest.raises(DataFileError, match="cannot read"):
        read_capture_csv(tmp_path / "missing.csv", sample_rate_hz=1000.0, **COLUMNS)
