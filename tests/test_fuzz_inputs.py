"""Fuzzing the input files: plant files, profiles and CSV captures (issue 16).

Whatever the bytes, a loader either returns something physical or raises its
input error (exit code 2, one line); never another exception (exit 70), never
a traceback from the command line, never exit 0 with a non-physical result.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.errors import PlantFileError, ProfileError
from drivers.profile import SCALE_RANGE, load_profile
from drivers.virtual.plant import PLANT_RANGES, DiscretePlant, load_plant
from identification.csvdata import PERIOD_RANGE_S, read_capture_csv
from identification.errors import DataFileError
from tuner.errors import EXIT_USAGE, exit_code_for, one_line_message

ROOT = Path(__file__).resolve().parents[1]
FUZZ = settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)

# Numbers as TOML writes them, the hostile ones included.
_SPECIAL = ["nan", "inf", "-inf", "+inf", "1e-300", "1e300", "0", "-0.0", "1e-12", "1e308"]
toml_number = st.one_of(
    st.sampled_from(_SPECIAL),
    st.floats(allow_nan=False, allow_infinity=False).map(repr),
    st.integers(min_value=-(2**63), max_value=2**63 - 1).map(str),
)
toml_value = st.one_of(
    toml_number,
    st.sampled_from(['"motor"', '"load"', '"x"', "true", "[]", "[1, [2]]", "{a = 1}"]),
)


def _check_input_error(exc: BaseException) -> None:
    assert exit_code_for(exc) == EXIT_USAGE, repr(exc)
    message = one_line_message(exc)
    assert message.startswith("error: ") and "\n" not in message


def _write(data: bytes) -> Path:
    handle, name = tempfile.mkstemp(suffix=".toml")
    with os.fdopen(handle, "wb") as file:
        file.write(data)
    return Path(name)


# -- plant files ---------------------------------------------------------------------------

_PLANT_KEYS = {
    "plant": ["jm", "jl", "ks", "kv", "extra"],
    "sensor": ["feedback", "quantum_rad_s", "noise_rad_s", "seed"],
    "drive": [
        "control_period_s",
        "current_loop_pole_rad_s",
        "computation_delay_samples",
        "torque_limit_nm",
        "rated_torque_nm",
        "speed_kp",
        "speed_ki",
    ],
}
_BASE = {"jm": "0.00062", "jl": "0.00084", "ks": "350.0", "kv": "0.004"}


@st.composite
def plant_texts(draw: st.DrawFn) -> bytes:
    lines: list[str] = []
    for section, keys in _PLANT_KEYS.items():
        lines.append(f"[{section}]")
        for key in keys:
            if section == "plant" and key in _BASE and draw(st.booleans()):
                lines.append(f"{key} = {_BASE[key]}")
            elif draw(st.integers(0, 3)) == 0:
                lines.append(f"{key} = {draw(toml_value)}")
    text = "\n".join(lines) + "\n"
    if draw(st.integers(0, 9)) == 0:  # raw damage: cut, non-UTF-8 bytes
        data = text.encode()
        cut = draw(st.integers(0, len(data)))
        return data[:cut] + draw(st.binary(max_size=8))
    return text.encode()


def _physical_plant(cfg: Any) -> None:
    for name, (low, high, _) in PLANT_RANGES.items():
        value = getattr(cfg, name)
        assert value is None or (math.isfinite(value) and low <= value <= high), name
    plant = DiscretePlant(cfg)
    assert np.all(np.isfinite(plant.ad)) and np.all(np.isfinite(plant.bd))


@FUZZ
@given(plant_texts())
def test_fuzzed_plant_files_load_physical_or_fail_cleanly(data: bytes) -> None:
    path = _write(data)
    try:
        cfg = load_plant(path)
    except PlantFileError as exc:
        _check_input_error(exc)
    else:
        _physical_plant(cfg)
    finally:
        path.unlink()


# -- profiles ------------------------------------------------------------------------------

_PARAM_NAMES = ["speed_kp", "fir_delay_s", "speed_rad_s", "my_gain", "target_torque_nm"]


@st.composite
def profile_texts(draw: st.DrawFn) -> bytes:
    lines = ['[profile]\nname = "fuzz"\n', "[loop]"]
    for key in ("control_period_s", "current_loop_pole_rad_s", "computation_delay_samples"):
        if draw(st.booleans()):
            lines.append(f"{key} = {draw(toml_value)}")
    for name in draw(st.lists(st.sampled_from(_PARAM_NAMES), max_size=4, unique=True)):
        lines.append(f"[parameters.{name}]")
        lines.append(f"index = {draw(st.sampled_from(['0x2000', '0x606C', '0x6040', '5']))}")
        lines.append(f"subindex = {draw(st.sampled_from(['0', '1', '2']))}")
        lines.append(f'type = "{draw(st.sampled_from(["REAL32", "I16", "I32", "U8", "F"]))}"')
        lines.append('unit = "rad/s"' if draw(st.booleans()) else 'unit = "N m"')
        for key in ("scale", "min", "max"):
            if draw(st.booleans()):
                lines.append(f"{key} = {draw(toml_number)}")
    data = ("\n".join(lines) + "\n").encode()
    if draw(st.integers(0, 9)) == 0:
        data = data[: draw(st.integers(0, len(data)))] + draw(st.binary(max_size=8))
    return data


@FUZZ
@given(profile_texts())
def test_fuzzed_profiles_load_sane_or_fail_cleanly(data: bytes) -> None:
    path = _write(data)
    try:
        prof = load_profile(path)
    except ProfileError as exc:
        _check_input_error(exc)
    else:
        addresses = [(p.index, p.subindex) for p in prof.parameters.values()]
        assert len(addresses) == len(set(addresses))
        for p in prof.parameters.values():
            assert math.isfinite(p.scale) and SCALE_RANGE[0] <= abs(p.scale) <= SCALE_RANGE[1]
            for bound in (p.min, p.max):
                assert bound is None or math.isfinite(bound)
        period = prof.loop.get("control_period_s")
        assert not isinstance(period, float) or 10e-6 <= period <= 10e-3
    finally:
        path.unlink()


# -- CSV captures --------------------------------------------------------------------------

csv_field = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False, width=32).map(lambda v: f"{v:.6g}"),
    st.sampled_from(["nan", "inf", "-inf", "", "x", '"1.0"', "1e400", " 2 "]),
)


@st.composite
def csv_texts(draw: st.DrawFn) -> bytes:
    n = draw(st.integers(0, 40))
    period = draw(st.sampled_from([1e-3, 1e-12, 10.0, 0.0, -1e-3, 1e-4]))
    rows = ["time_s,torque_nm,speed_rad_s"]
    for k in range(n):
        if draw(st.integers(0, 15)) == 0:
            fields = [draw(csv_field) for _ in range(draw(st.integers(1, 4)))]
        else:
            fields = [f"{k * period:.9g}", draw(csv_field), draw(csv_field)]
        rows.append(",".join(fields))
    text = "\n".join(rows) + "\n"
    bom = "\ufeff" if draw(st.booleans()) else ""
    data = (bom + text).encode()
    if draw(st.integers(0, 9)) == 0:
        data = data[: draw(st.integers(0, len(data)))] + draw(st.binary(max_size=8))
    return data


@FUZZ
@given(csv_texts())
def test_fuzzed_csv_reads_physical_or_fails_cleanly(data: bytes) -> None:
    path = _write(data)
    try:
        cap = read_capture_csv(
            path, torque_column="torque_nm", speed_column="speed_rad_s", time_column="time_s"
        )
    except DataFileError as exc:
        _check_input_error(exc)
    else:
        assert PERIOD_RANGE_S[0] <= cap.sample_period_s <= PERIOD_RANGE_S[1]
        assert np.all(np.isfinite(cap.torque_nm)) and np.all(np.isfinite(cap.speed_rad_s))
        assert np.all(np.diff(cap.time_s) > 0)
    finally:
        path.unlink()


# -- a handful of command lines ------------------------------------------------------------

_CSV_BAD = [
    b"time_s,torque_nm,speed_rad_s\n" + b"".join(b"%g,0.1,1\n" % (k * 1e-12) for k in range(40)),
    b"time_s,torque_nm,speed_rad_s\n" + b"".join(b"%g,nan,1\n" % (k * 1e-3) for k in range(40)),
    b"\xff\xfe\x00t\x00",
]
_PLANT_BAD = [b"[plant]\njm = 1e-300\njl = 1\nks = 1\nkv = 0\n", b"x = " + b"[" * 3000]
_PROFILE_BAD = [b'[parameters.speed_kp]\nindex = 0x2000\ntype = "REAL32"\nscale = nan\n']


def _cli(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "SERVOTUNE_ARCHIVE": str(tmp_path / "runs")}
    return subprocess.run(
        [sys.executable, "-m", "tuner", *args],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )


@pytest.mark.parametrize(
    ("kind", "data"),
    [("csv", d) for d in _CSV_BAD]
    + [("plant", d) for d in _PLANT_BAD]
    + [("profile", d) for d in _PROFILE_BAD],
)
def test_hostile_files_on_the_command_line(tmp_path: Path, kind: str, data: bytes) -> None:
    path = tmp_path / f"input.{'csv' if kind == 'csv' else 'toml'}"
    path.write_bytes(data)
    if kind == "csv":
        done = _cli(tmp_path, "identify", "--from-csv", str(path))
    elif kind == "plant":
        done = _cli(tmp_path, "sim", "-i", "virtual", "-c", "fuzz", "--plant", str(path))
    else:
        done = _cli(tmp_path, "status", "--sim", "--profile", str(path))
    assert done.returncode == EXIT_USAGE, (done.stdout, done.stderr)
    assert "Traceback" not in done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(path) in lines[0]
