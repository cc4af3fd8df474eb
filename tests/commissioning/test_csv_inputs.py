"""Issue 10: recorded data as loggers write them, and ``--band`` as a promise.

One virtual-drive identification is exported with ``runs export --samples`` and read
back: with no flags (the export's comment line carries the loop), and as a logger
would write it (semicolons, a position column instead of speed, the controller on the
command line). Each must give the result of ``--from-run``.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from tests.commissioning.conftest import CliRunner


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """An identify --sim run, its export and its --from-run result."""
    from tuner.cli import run

    archive = tmp_path_factory.mktemp("runs")
    out = tmp_path_factory.mktemp("csv") / "identify.csv"
    assert run(["identify", "--sim", "--json", "--archive", str(archive)]) == 0
    runs = sorted(archive.glob("*.mcap"))
    name = runs[-1].stem
    code = run(
        [
            *("runs", "export", name, "--samples", str(out), "--capture", "identify"),
            *("--archive", str(archive)),
        ]
    )
    assert code == 0
    return {"archive": archive, "run": name, "csv": out}


def _json(cli: CliRunner, *args: str) -> dict:
    result = cli("identify", *args, "--json")
    assert result.code == 0, result.err
    return result.json()


def test_the_exported_csv_reads_back_with_no_flags_as_from_run(
    recorded: dict, cli: CliRunner
) -> None:
    archive = str(recorded["archive"])
    from_run = cli(
        "identify",
        "--from-run",
        recorded["run"],
        "--json",
        "--archive",
        archive,
        with_archive=False,
    )
    assert from_run.code == 0, from_run.err
    from_csv = cli(
        "identify",
        "--from-csv",
        str(recorded["csv"]),
        "--json",
        "--archive",
        archive,
        with_archive=False,
    )
    assert from_csv.code == 0, from_csv.err
    a, b = from_run.json(), from_csv.json()
    assert b["closed_loop"] is True
    assert b["resonance_hz"] == pytest.approx(a["resonance_hz"], rel=1e-6)
    assert b["resonance_ci_hz"] == pytest.approx(a["resonance_ci_hz"], rel=1e-3)
    assert b["damping"] == pytest.approx(a["damping"], rel=1e-3)
    # The paper plant: 157.6 Hz (omega_p = 990.5 rad/s, plants/paper.toml).
    assert a["resonance_hz"] == pytest.approx(990.5 / (2 * np.pi), rel=0.005)


def _logger_file(recorded: dict, path: Path) -> dict[str, float]:
    """The capture as a logger writes it: ';', position not speed, no loop description."""
    from tuner.archive.reader import read_run, resolve_run

    run = read_run(resolve_run(recorded["archive"], recorded["run"]))
    cap = run.captures["identify"]
    skip = int(cap.meta["settle_samples"])
    dt = cap.sample_period_s
    speed = np.asarray(cap.signals["speed_rad_s"], dtype=float)[skip:]
    torque = np.asarray(cap.signals["torque_demand_nm"], dtype=float)[skip:]
    offset = np.asarray(cap.signals["torque_offset_nm"], dtype=float)[skip:]
    # Integrated so that the backward difference gives the logged speed back.
    position = np.cumsum(speed) * dt
    with path.open("w", newline="") as f:
        writer = csv.writer(f, delimiter=";")
        writer.writerow(["time_s", "pos_rad", "tq", "inj"])
        for k in range(speed.size):
            writer.writerow(
                [repr(k * dt), *(repr(float(x[k])) for x in (position, torque, offset))]
            )
    gains = cap.meta["gains"]
    return {
        "kp": gains["kp"],
        "ki": gains["ki"],
        "control_period_s": cap.meta["loop"]["control_period_s"],
        "pole": cap.meta["loop"]["current_loop_pole_rad_s"],
    }


def test_a_logger_file_with_position_and_gains_gives_the_from_run_result(
    recorded: dict, cli: CliRunner, tmp_path: Path
) -> None:
    path = tmp_path / "logger.csv"
    loop = _logger_file(recorded, path)
    archive = str(recorded["archive"])
    common = ["--from-csv", str(path), "--delimiter", ";", "--position-column", "pos_rad"]
    common += ["--torque-column", "tq", "--injected-column", "inj"]
    with_gains = cli(
        "identify",
        *common,
        "--kp",
        repr(loop["kp"]),
        "--ki",
        repr(loop["ki"]),
        "--control-period",
        repr(loop["control_period_s"]),
        "--current-loop-pole",
        repr(loop["pole"]),
        "--json",
        "--archive",
        archive,
        with_archive=False,
    )
    assert with_gains.code == 0, with_gains.err
    from_run = cli(
        "identify",
        "--from-run",
        recorded["run"],
        "--json",
        "--archive",
        archive,
        with_archive=False,
    ).json()
    got = with_gains.json()
    assert got["closed_loop"] is True
    # The same samples less the first (the difference has no predecessor for it).
    assert got["resonance_hz"] == pytest.approx(from_run["resonance_hz"], rel=0.002)
    via_run = cli(
        "identify",
        *common,
        "--loop-from-run",
        recorded["run"],
        "--json",
        "--archive",
        archive,
        with_archive=False,
    )
    assert via_run.code == 0, via_run.err
    assert via_run.json()["resonance_hz"] == pytest.approx(from_run["resonance_hz"], rel=0.002)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--kp", "0.5"], "error: --kp needs --control-period"),
        (["--ki", "2"], "error: --ki needs --kp"),
        (["--kp", "0.5", "--control-period", "125e-6"], "needs the injected torque"),
        (["--delimiter", ";;"], "error: --delimiter must be one character"),
    ],
)
def test_csv_loop_options_refuse_what_cannot_work_with_exit_2(
    recorded: dict, cli: CliRunner, extra: list[str], message: str
) -> None:
    result = cli("identify", "--from-csv", str(recorded["csv"]), *extra)
    assert result.code == 2
    assert result.err.startswith(message) or message in result.err
    assert len(result.err.strip().splitlines()) == 1


def test_band_is_a_promise_inside_or_exit_2(recorded: dict, cli: CliRunner) -> None:
    archive = str(recorded["archive"])
    inside = cli(
        "identify",
        "--from-run",
        recorded["run"],
        "--band",
        "100:300",
        "--json",
        "--archive",
        archive,
        with_archive=False,
    )
    assert inside.code == 0, inside.err
    assert 100.0 <= inside.json()["resonance_hz"] <= 300.0
    outside = cli(
        "identify",
        "--from-run",
        recorded["run"],
        "--band",
        "20:120",
        "--archive",
        archive,
        with_archive=False,
    )
    assert outside.code == 2
    assert outside.err.startswith("error: no resonance between 20 and 120 Hz")
    assert "--amplitude" not in outside.err and "--duration" not in outside.err
    assert len(outside.err.strip().splitlines()) == 1
