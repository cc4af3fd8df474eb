"""Hostile profiles are refused naming the key (issue 16); a wrong speed scale is caught."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from drivers.errors import ExperimentError, ProfileError
from drivers.profile import load_profile
from tuner.errors import EXIT_USAGE, exit_code_for

from .conftest import owned_sim

PARAM = '[parameters.gain]\nindex = 0x2010\ntype = "REAL32"\n'


@pytest.mark.parametrize(
    ("text", "key", "problem"),
    [
        (PARAM + "min = nan\n", "parameters.gain.min", "must be finite, got nan"),
        (PARAM + "max = inf\n", "parameters.gain.max", "must be finite, got inf"),
        (PARAM + "min = -inf\n", "parameters.gain.min", "must be finite"),
        (PARAM + "scale = nan\n", "parameters.gain.scale", "outside the accepted magnitude"),
        (PARAM + "scale = inf\n", "parameters.gain.scale", "outside the accepted magnitude"),
        (PARAM + "scale = 1e-12\n", "parameters.gain.scale", "1e-09..1e+09"),
        (PARAM + "scale = -1e10\n", "parameters.gain.scale", "1e-09..1e+09"),
        ("[loop]\ncontrol_period_s = 0.0\n", "loop.control_period_s", "1e-05..0.01 s"),
        ("[loop]\ncontrol_period_s = -1e-4\n", "loop.control_period_s", "non-negative"),
        ("[loop]\ncontrol_period_s = 1e-12\n", "loop.control_period_s", "1e-05..0.01 s"),
        ("[loop]\ncontrol_period_s = nan\n", "loop.control_period_s", "accepted range"),
        ("[loop]\ncurrent_loop_pole_rad_s = 1e300\n", "loop.current_loop_pole_rad_s", "1..1e+06"),
        ("[loop]\ncomputation_delay_samples = 1e9\n", "loop.computation_delay_samples", "0..255"),
        (
            '[parameters.speed_rad_s]\nscale = 1e-6\ntype = "I16"\n',
            "parameters.speed_rad_s.scale",
            "reaches only 0.0328 rad/s",
        ),
        (
            # Two parameters on one object: apply would write the FIR delay into the gain.
            '[parameters.speed_kp]\nindex = 0x2000\nsubindex = 1\ntype = "REAL32"\n'
            '[parameters.fir_delay_s]\nindex = 0x2000\nsubindex = 1\ntype = "REAL32"\n',
            "parameters.",
            "maps object 0x2000:01, which parameters.",
        ),
        (
            '[parameters.fir_delay_s]\nindex = 0x6040\ntype = "U16"\n',  # onto the controlword
            "parameters.",
            "maps object 0x6040:00",
        ),
    ],
)
def test_non_physical_profiles_name_the_key(
    tmp_path: Path, text: str, key: str, problem: str
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ProfileError) as info:
        load_profile(path)
    message = str(info.value)
    assert message.startswith(str(path)) and key in message and problem in message
    assert exit_code_for(info.value) == EXIT_USAGE


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        (b'[profile]\nname = "caf\xe9"\n', "not UTF-8 text (byte"),
        (b"x = " + b"[" * 5000 + b"]" * 5000 + b"\n", "nested too deeply"),
        (b"# " + b"x" * (2 << 20) + b"\n", "larger than"),
    ],
)
def test_malformed_profile_files(tmp_path: Path, content: bytes, problem: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_bytes(content)
    with pytest.raises(ProfileError, match=re.escape(problem)):
        load_profile(path)


def test_a_speed_scale_that_disagrees_with_the_position_is_refused(tmp_path: Path) -> None:
    # 1e-6 rad/s per unit is a plausible I32 scale, but not this drive's (0.001 rad/s):
    # only the drive's own position tells.
    path = tmp_path / "wrong-speed-unit.toml"
    shipped = Path(load_profile("virtual").path or "")
    path.write_text(
        shipped.read_text() + '\n[parameters.speed_rad_s]\nscale = 1e-6\nunit = "rad/s"\n'
    )
    with owned_sim(tmp_path, node=2) as (drive, _):
        drive.profile = load_profile(path)
        with (
            pytest.raises(ExperimentError, match=r"disagree: .* parameters.speed_rad_s.scale"),
            drive.experiment("velocity") as ex,
        ):
            ex.run(target_velocity_rad_s=5.0, n_cycles=400)  # 2 rad
        assert drive.cia402_state == "SWITCH ON DISABLED"
