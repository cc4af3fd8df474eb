"""The CLI frame: version, help, shared bus options and the error-to-exit-code map."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import click
import pytest

from drivers.errors import DriveError, NodeNotFoundError, ProfileError
from identification.errors import NoResonanceError
from tuner import __version__
from tuner.cli import run
from tuner.cli.options import bus_options, json_option
from tuner.commissioning.options import BusOptions
from tuner.errors import VerificationFailedError


def test_version_and_help_through_the_console_script() -> None:
    version = subprocess.run(
        [sys.executable, "-m", "tuner", "--version"], capture_output=True, text=True, check=True
    )
    assert __version__ in version.stdout
    helptext = subprocess.run(
        [sys.executable, "-m", "tuner", "--help"], capture_output=True, text=True, check=True
    )
    assert "Usage: servotune" in helptext.stdout


def make_group(exc: BaseException | None, seen: list[BusOptions] | None = None) -> click.Group:
    @click.group()
    @click.option("--debug", is_flag=True)
    def group(debug: bool) -> None:
        pass

    @group.command()
    @bus_options
    @json_option
    def probe(bus: BusOptions, as_json: bool) -> int:
        if seen is not None:
            seen.append(bus)
        if exc is not None:
            raise exc
        return 0

    return group


@pytest.mark.parametrize(
    ("exc", "code", "text"),
    [
        (
            VerificationFailedError("gain margin 3.1 dB < 8.0 dB"),
            1,
            "error: gain margin 3.1 dB < 8.0 dB",
        ),
        (ProfileError("profile x.toml: unknown key 'foo'"), 2, "unknown key 'foo'"),
        (NoResonanceError("no resonance between 20 and 400 Hz"), 2, "no resonance between"),
        (NodeNotFoundError("no response from node 5 on vcan0 within 2 s"), 3, "no response"),
        (DriveError("bus off"), 3, "error: bus off"),
        (KeyboardInterrupt(), 130, "error: interrupted"),
        (ZeroDivisionError("division by zero"), 70, "internal error (ZeroDivisionError)"),
    ],
)
def test_errors_become_one_line_and_the_documented_exit_code(
    exc: BaseException, code: int, text: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert run(["probe", "--sim"], make_group(exc)) == code
    err = capsys.readouterr().err
    assert text in err
    assert len(err.strip().splitlines()) == 1
    assert "Traceback" not in err


def test_debug_shows_the_traceback(capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["--debug", "probe", "--sim"], make_group(DriveError("bus off"))) == 3
    assert "Traceback" in capsys.readouterr().err


def test_bus_options_are_collected_into_one_object() -> None:
    seen: list[BusOptions] = []
    argv = [
        "probe",
        "--interface",
        "socketcan",
        "--channel",
        "vcan0",
        "--bitrate",
        "500000",
        "--node",
        "7",
        "--profile",
        "generic-cia402",
    ]
    assert run(argv, make_group(None, seen)) == 0
    # One object per axis: ``--node 7`` is one axis, ``--node 7,3`` two, in that order.
    assert seen == [[BusOptions("socketcan", "vcan0", 500000, 7, "generic-cia402", False, None)]]
    assert run([*argv[:-3], "7,3", *argv[-2:]], make_group(None, seen)) == 0
    assert [b.node for b in seen[-1]] == [7, 3]


@pytest.mark.parametrize(
    "argv",
    [
        ["probe", "--node", "0"],
        ["probe", "--node", "128"],
        ["probe", "--sim-plant", str(Path(__file__).parents[1] / "pyproject.toml")],
        ["probe", "--sim", "--interface", "socketcan"],
        ["probe", "--bogus"],
    ],
)
def test_bad_bus_options_are_usage_errors(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert run(argv, make_group(None)) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ")
    assert len(err.strip().splitlines()) == 1


def test_the_lazy_command_table_matches_the_commands() -> None:
    # servotune --help lists the commands without importing them: the listing must
    # be each command's own one-line help, and every command module must be listed.
    import importlib

    from tuner.cli import COMMANDS

    modules = {
        p.stem
        for p in (Path(__file__).resolve().parents[1] / "tuner" / "cli").glob("*.py")
        if p.stem not in ("__init__", "options", "formatting", "progress", "axes")
    }
    assert modules == set(COMMANDS)
    for name, short_help in COMMANDS.items():
        command = getattr(importlib.import_module(f"tuner.cli.{name}"), name)
        assert command.get_short_help_str(limit=300) == short_help, name


def test_version_does_not_import_the_commands() -> None:
    import subprocess
    import sys

    probe = (
        "import sys; from tuner.cli import run; code = run(['--version']); "
        "print(sorted(m for m in sys.modules if m.startswith(('scipy', 'tuner.cli.'))))"
    )
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "[]"
