"""``params save FILE`` / ``params load FILE`` against the virtual drive (``--sim``)."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

from tests.commissioning.conftest import CliRunner
from tuner.archive.reader import list_runs, read_run

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def status(cli: CliRunner) -> dict:
    out = cli("status", "--sim", "--json")
    assert out.code == 0, out.err
    return out.json()


def edit(path: Path, **values: float) -> None:
    text = path.read_text(encoding="utf-8")
    for name, value in values.items():
        text, count = re.subn(rf"^{name} = .*$", f"{name} = {value!r}", text, flags=re.M)
        assert count == 1, name
    path.write_text(text, encoding="utf-8")


def test_save_writes_identity_and_tuning_objects_that_read_back(
    cli: CliRunner, tmp_path: Path
) -> None:
    saved = tmp_path / "drive.toml"
    out = cli("params", "save", str(saved), "--sim", "--json")
    assert out.code == 0, out.err
    data = tomllib.loads(saved.read_text(encoding="utf-8"))
    assert data["identity"]["profile"] == "virtual"
    assert data["identity"]["vendor_id"] == 0 and data["identity"]["product_code"] == 0x5354
    params = data["parameters"]
    # Gains and every compensator object; no standard object and no experiment signal.
    assert {"speed_kp", "speed_ki", "compensator_type", "fir_delay_s", "notch_k5"} <= set(params)
    assert "controlword" not in params and "load_torque_nm" not in params
    assert "max_torque_nm" not in params
    drive = status(cli)
    assert params["speed_kp"] == pytest.approx(drive["settings"]["speed_kp"], rel=1e-7)
    assert out.json()["parameters"] == params


def test_load_writes_in_the_safe_order_reads_back_and_stores(
    cli: CliRunner, tmp_path: Path, archive: Path
) -> None:
    saved = tmp_path / "drive.toml"
    assert cli("params", "save", str(saved), "--sim").code == 0
    edit(saved, speed_kp=0.7, speed_ki=7.0, fir_delay_s=0.003, compensator_type=1)
    out = cli("params", "load", str(saved), "--sim", "--store", "--json")
    assert out.code == 0, out.err
    result = out.json()
    assert result["stored"] is True
    order = result["order"]
    assert order[:2] == ["speed_kp", "speed_ki"]  # raising: Kp first
    assert order[-1] == "compensator_type"  # the stage switched on last
    assert order.index("fir_delay_s") < order.index("compensator_type")
    drive = status(cli)  # a new start of the virtual drive: only stored values survive
    assert drive["settings"]["speed_kp"] == pytest.approx(0.7, rel=1e-6)
    assert drive["settings"]["speed_ki"] == pytest.approx(7.0, rel=1e-6)
    assert drive["compensator"]["compensator_type"] == 1
    assert drive["compensator"]["fir_delay_s"] == pytest.approx(0.003, rel=1e-6)
    (summary,) = [s for s in list_runs(archive) if s.command == "params-load"]
    run = read_run(summary.path)
    assert run.parameters["backup"]["speed_kp"] == pytest.approx(0.5, rel=1e-6)
    assert run.results["params_load"]["parameters"]["speed_kp"] == pytest.approx(0.7, rel=1e-6)


def test_a_file_of_another_drive_family_is_refused_before_any_write(
    cli: CliRunner, tmp_path: Path
) -> None:
    saved = tmp_path / "drive.toml"
    assert cli("params", "save", str(saved), "--sim").code == 0
    edit(saved, speed_kp=0.9)
    other = tmp_path / "other.toml"
    text = saved.read_text(encoding="utf-8")
    other.write_text(text.replace("product_code = 0x00005354", "product_code = 0x00000042"))
    out = cli("params", "load", str(other), "--sim", "--store")
    assert out.code == 2
    assert "saved from another drive family" in out.err and out.err.count("\n") == 1
    assert status(cli)["settings"]["speed_kp"] == pytest.approx(0.5, rel=1e-6)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"speed_kp": 50.0}, "outside the allowed range"),
        ({"notch_k1": 9.0}, "outside the allowed range"),
    ],
)
def test_values_out_of_range_are_refused_before_any_write(
    cli: CliRunner, tmp_path: Path, change: dict[str, float], message: str
) -> None:
    saved = tmp_path / "drive.toml"
    assert cli("params", "save", str(saved), "--sim").code == 0
    edit(saved, speed_ki=9.0, **change)  # speed_ki first in the order: would be written
    out = cli("params", "load", str(saved), "--sim", "--store")
    assert out.code == 2 and message in out.err and "nothing written" in out.err
    assert status(cli)["settings"]["speed_ki"] == pytest.approx(5.0, rel=1e-6)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("not toml [", "not valid TOML"),
        ("[servotune]\nformat = 7\n", "not a servotune parameter file"),
        (
            "[servotune]\nformat = 1\n[identity]\nprofile = 'virtual'\nvendor_id = 0\n"
            "product_code = 0x5354\n[parameters]\ncontrolword = 6.0\n",
            "not tuning objects: controlword",
        ),
        (
            "[servotune]\nformat = 1\n[identity]\nprofile = 'virtual'\nvendor_id = 0\n"
            "product_code = 0x5354\n[parameters]\nwarp_factor = 9.0\n",
            "unknown to profile 'virtual': warp_factor",
        ),
        (
            "[servotune]\nformat = 1\n[identity]\nprofile = 'virtual'\nvendor_id = 0\n"
            "product_code = 0x5354\n[parameters]\nspeed_kp = nan\n",
            "must be finite",
        ),
    ],
)
def test_bad_parameter_files_are_one_line_input_errors(
    cli: CliRunner, tmp_path: Path, text: str, message: str
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    out = cli("params", "load", str(path), "--sim")
    assert out.code == 2, out.err
    assert message in out.err and out.err.count("\n") == 1 and "Traceback" not in out.err
