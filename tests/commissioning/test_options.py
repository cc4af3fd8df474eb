"""Options arrive as checked, typed objects: NaN and out-of-range numbers never get through."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest

from drivers.cia402.experiment import SafetyLimits
from tests.commissioning.conftest import CliRunner
from tests.commissioning.test_bad_input import one_line_error
from tuner.commissioning.options import (
    BusOptions,
    DesignOptions,
    IdentifyOptions,
    VerifyOptions,
    safety_limits,
)
from tuner.errors import InputError

NAN = math.nan


@pytest.mark.parametrize(
    ("build", "option"),
    [
        (lambda: IdentifyOptions(limits=safety_limits(None, NAN, None)), "--max-speed"),
        (lambda: IdentifyOptions(limits=safety_limits(None, 60.0, NAN)), "--max-travel"),
        (lambda: IdentifyOptions(limits=safety_limits(NAN, 60.0, None)), "--max-torque"),
        (lambda: IdentifyOptions(limits=safety_limits(-1.0, 60.0, None)), "--max-torque"),
        (lambda: IdentifyOptions(speed_rad_s=NAN), "--speed"),
        (lambda: IdentifyOptions(speed_rad_s=-60.0), "--speed"),
        (lambda: IdentifyOptions(amplitude_nm=math.inf), "--amplitude"),
        (lambda: IdentifyOptions(duration_s=NAN), "--duration"),
        (lambda: IdentifyOptions(band_hz=(NAN, 300.0)), "--band"),
        (lambda: IdentifyOptions(band_hz=(300.0, 100.0)), "--band"),
        (lambda: IdentifyOptions(loop_gain=0.0), "--loop-gain"),
        (lambda: VerifyOptions(step_rad_s=NAN), "--step"),
        (lambda: VerifyOptions(step_rad_s=0.0), "--step"),
        (lambda: VerifyOptions(min_gm_db=NAN), "--min-gm"),
        (lambda: VerifyOptions(min_pm_deg=200.0), "--min-pm"),
        (lambda: VerifyOptions(max_residual=NAN), "--max-residual"),
        (lambda: DesignOptions(notch_damping=NAN), "--notch-damping"),
        (lambda: DesignOptions(allowance=0.5), "--allowance"),
        (lambda: DesignOptions(compensator="bogus"), "--compensator"),  # type: ignore[arg-type]
        (lambda: BusOptions(node=0), "--node"),
        (lambda: BusOptions(sim_plant=Path("x.toml")), "--sim-plant"),
    ],
)
def test_bad_values_raise_input_error_naming_the_option(build, option: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(InputError) as err:
        build()
    message = str(err.value)
    assert option in message and "\n" not in message


def test_defaults_are_valid_and_the_step_window_is_checked() -> None:
    iopts = IdentifyOptions()
    VerifyOptions().check_window(iopts)
    with pytest.raises(InputError, match="--step 1e\\+06"):
        VerifyOptions(step_rad_s=1e6).check_window(iopts)
    # The window is the experiment's: a wider --max-speed lets a larger step through.
    wide = replace(iopts, limits=SafetyLimits(speed_rad_s=100.0))
    VerifyOptions(step_rad_s=60.0).check_window(wide)
    assert DesignOptions(exact_fir=True).robust_fir is False


@pytest.mark.parametrize(
    ("args", "option"),
    [
        (["identify", "--sim", "--max-speed", "nan"], "--max-speed"),
        (["identify", "--sim", "--max-travel", "nan"], "--max-travel"),
        (["identify", "--sim", "--max-torque", "nan"], "--max-torque"),
        (["identify", "--sim", "--speed", "nan"], "--speed"),
        (["identify", "--sim", "--amplitude", "nan"], "--amplitude"),
        (["verify", "--sim", "--step", "1e6"], "--step"),
        (["verify", "--sim", "--min-gm", "nan"], "--min-gm"),
        (["tune", "--sim", "--step", "nan"], "--step"),
        (["tune", "--sim", "--allowance", "nan"], "--allowance"),
        (["apply", "--sim", "--notch-damping", "nan"], "--notch-damping"),
    ],
)
def test_nan_and_out_of_window_options_are_usage_errors(
    cli: CliRunner, archive: Path, args: list[str], option: str
) -> None:
    result = cli(*args)
    assert result.code == 2
    assert option in one_line_error(result.err)
    assert not list(archive.glob("*.mcap"))  # refused before any run was started


def test_apply_takes_allowance_and_exact_fir(cli: CliRunner) -> None:
    assert cli("identify", "--sim").code == 0
    default = cli("apply", "--sim", "--json", "--dry-run", "--compensator", "fir")
    assert default.code == 0, default.err
    exact = cli(
        "apply",
        "--sim",
        "--json",
        "--dry-run",
        "--compensator",
        "fir",
        "--exact-fir",
        "--allowance",
        "0.1",
    )
    assert exact.code == 0, exact.err
    d, e = default.json(), exact.json()
    assert d["robust_fir"] is True and e["robust_fir"] is False
    f = (d["design_interval_hz"][0] + d["design_interval_hz"][1]) / 2
    width_default = d["design_interval_hz"][1] - d["design_interval_hz"][0]
    width_exact = e["design_interval_hz"][1] - e["design_interval_hz"][0]
    # +-5 % by default, +-10 % asked for.
    assert width_default == pytest.approx(0.10 * f, rel=0.05)
    assert width_exact == pytest.approx(0.20 * f, rel=0.05)
    # The paper's delay is T_osc/2 exactly; the robust one is biased away from it.
    assert e["fir_delay_s"] != d["fir_delay_s"]


def test_tune_takes_allowance_and_exact_fir(cli: CliRunner) -> None:
    # --model-only: the exact FIR's gain margin crosses above the 1 ms capture's band
    # (verify refuses it otherwise, before moving); this test is about the design.
    result = cli(
        "tune", "--sim", "--json", "--exact-fir", "--allowance", "0.03", "--model-only"
    )  # fmt: skip
    assert result.code in (0, 1), result.err
    applied = result.json()["apply"]
    assert applied["robust_fir"] is False
    lo, hi = applied["design_interval_hz"]
    assert hi / lo == pytest.approx(1.03 / 0.97, rel=0.01)


def test_safety_limits_themselves_refuse_non_physical_values() -> None:
    # The drive link's own guard, below the options: exit 2 as well.
    from drivers.errors import LimitsError
    from tuner.errors import exit_code_for

    with pytest.raises(LimitsError) as info:
        SafetyLimits(speed_rad_s=NAN)
    assert exit_code_for(info.value) == 2
