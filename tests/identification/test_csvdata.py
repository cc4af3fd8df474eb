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


def test_a_byte_order_mark_is_accepted(tmp_path: Path) -> None:
    path = tmp_path / "excel.csv"
    rows = "\r\n".join(good_rows())
    path.write_bytes("t_s,torque_nm,speed_rad_s\r\n".encode("utf-8-sig") + rows.encode() + b"\r\n")
    cap = read_capture_csv(path, time_column="t_s", **COLUMNS)
    assert cap.sample_period_s == pytest.approx(1e-3) and cap.torque_nm.size == 20


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda rows: rows.__setitem__(3, "0.003,inf,10"), r"line 6: torque_nm value inf .*finite"),
        (lambda rows: rows.__setitem__(9, "0.009,0.1,-inf"), r"line 12: speed_rad_s value -inf"),
        (
            lambda rows: rows.__setitem__(7, "0.005,0.1,10"),
            r"line 10: t_s 0.005 s is not after the previous 0.006 s \(time must increase\)",
        ),
        (
            lambda rows: rows.__setitem__(12, '0.012,"0.1",10'),  # quoted: the csv module reads it
            r"line 8: time step",
        ),
    ],
)
def test_non_finite_and_backward_time_name_the_line(
    tmp_path: Path, edit: object, message: str
) -> None:
    rows = good_rows()
    if "line 8" in message:
        rows[5] = "0.0055,0.1,10"
    edit(rows)  # type: ignore[operator]
    with pytest.raises(DataFileError, match=message):
        read_capture_csv(write(tmp_path, rows), time_column="t_s", **COLUMNS)


def test_non_physical_sample_periods_are_refused(tmp_path: Path) -> None:
    rows = [f"{k * 1e-12:.3e},0.1,10" for k in range(20)]
    with pytest.raises(DataFileError, match=r"sample period 1e-12 s is outside .* 1e-06..1 s"):
        read_capture_csv(write(tmp_path, rows), time_column="t_s", **COLUMNS)
    rows = [f"{k * 10.0},0.1,10" for k in range(20)]
    with pytest.raises(DataFileError, match=r"sample period 10 s is outside"):
        read_capture_csv(write(tmp_path, rows), time_column="t_s", **COLUMNS)
    for rate in (1e12, 0.01, float("nan")):
        with pytest.raises(DataFileError, match=r"sample rate .* outside the accepted range"):
            read_capture_csv(write(tmp_path, good_rows()), sample_rate_hz=rate, **COLUMNS)


def test_a_large_file_reads_into_arrays(tmp_path: Path) -> None:
    n = 50_000
    k = np.arange(n)
    table = np.column_stack([k * 1e-4, np.sin(k * 0.01), np.cos(k * 0.01)])
    path = tmp_path / "big.csv"
    with path.open("w") as file:
        file.write("t_s,torque_nm,speed_rad_s\n")
        np.savetxt(file, table, delimiter=",", fmt="%.9g")
    cap = read_capture_csv(path, time_column="t_s", **COLUMNS)
    assert cap.torque_nm.shape == (n,) and cap.torque_nm.dtype == np.float64
    np.testing.assert_allclose(cap.speed_rad_s, table[:, 2], rtol=1e-8)
    assert cap.sample_period_s == pytest.approx(1e-4)
