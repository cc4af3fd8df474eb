"""What a person sees in the terminal: lines that fit 80 and 120 columns, colour only
on a terminal, stages with their remaining time, and the question before a real axis
moves (``--yes`` to skip it, a one-line refusal when nobody can answer)."""

from __future__ import annotations

import io
import os
import pty
import re
import select
import subprocess
import sys
from pathlib import Path

import pytest

from tuner.cli.formatting import table_lines
from tuner.cli.options import NOT_CONFIRMED
from tuner.cli.progress import Progress

ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def servotune(
    *args: str, columns: int = 80, env: dict[str, str] | None = None, stdin: str = ""
) -> subprocess.CompletedProcess[str]:
    """``servotune ARGS`` as a separate process with COLUMNS set, output piped."""
    full_env = {**os.environ, "COLUMNS": str(columns), **(env or {})}
    if env is None or "NO_COLOR" not in env:
        full_env.pop("NO_COLOR", None)
    return subprocess.run(
        [sys.executable, "-m", "tuner", *args],
        capture_output=True,
        text=True,
        env=full_env,
        input=stdin,
        timeout=240,
    )


def on_a_tty(*args: str, answer: str = "", env: dict[str, str] | None = None) -> tuple[int, str]:
    """``servotune ARGS`` with stdin, stdout and stderr on a pseudo-terminal; the screen text."""
    leader, follower = pty.openpty()
    full_env = {**os.environ, "COLUMNS": "100", **(env or {})}
    if env is None or "NO_COLOR" not in env:
        full_env.pop("NO_COLOR", None)
    proc = subprocess.Popen(
        [sys.executable, "-m", "tuner", *args],
        stdin=follower,
        stdout=follower,
        stderr=follower,
        env=full_env,
        close_fds=True,
    )
    os.close(follower)
    screen = b""
    sent = False
    while True:
        ready, _, _ = select.select([leader], [], [], 120)
        if not ready:
            proc.kill()
            break
        try:
            chunk = os.read(leader, 4096)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        screen += chunk
        if answer and not sent and b"Go ahead?" in screen:
            os.write(leader, answer.encode())
            sent = True
    os.close(leader)
    return proc.wait(timeout=60), screen.decode(errors="replace")


@pytest.fixture(scope="module")
def tune_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, str]:
    """One ``tune --sim`` at 80 columns: its archive, its run's name, its output."""
    archive = tmp_path_factory.mktemp("runs")
    done = servotune("tune", "--sim", "--archive", str(archive), columns=80)
    assert done.returncode == 0, done.stderr
    (run_file,) = archive.glob("*.mcap")
    return archive, run_file.stem, done.stdout + done.stderr


def _assert_fits(text: str, columns: int) -> None:
    lines = ANSI.sub("", text).splitlines()
    assert lines
    too_long = [line for line in lines if len(line) > columns]
    assert not too_long, too_long


@pytest.mark.parametrize("columns", [80, 120])
def test_table_rows_wrap_at_word_boundaries_within_the_width(columns: int) -> None:
    value = (
        "max stable gain multiplier by resonance shift: -25%:0.2  -20%:0.22  -15%:0.29 "
        "-10%:0.52  -5%:3.6  0%:3.5  +5%:3.4  +10%:3.3  +15%:3.2  +20%:3.1  +25%:3 " * 2
    )
    lines = table_lines([("detuning", value), ("run", "x")], columns)
    assert all(len(line) <= columns for line in lines)
    assert " ".join(" ".join(lines[:-1]).split()[1:]) == " ".join(value.split())  # no word cut
    assert lines[1].startswith(" " * len("  detuning  "))  # continued under the value


def test_tune_output_fits_80_columns_and_defines_its_gains(
    tune_run: tuple[Path, str, str],
) -> None:
    _, _, text = tune_run
    _assert_fits(text, 80)
    assert "\x1b[" not in text  # piped: no colour
    flat = " ".join(text.split())
    assert "relative speed-loop gain G = Kp / ((Jm + Jl) omega_p)" in flat
    assert "the G at which the loop becomes unstable" in flat
    assert "factor on the present Kp and Ki that reaches max stable G" in flat


@pytest.mark.parametrize("columns", [80, 120])
def test_offline_identify_and_dry_run_fit_the_width(
    tune_run: tuple[Path, str, str], columns: int
) -> None:
    archive, name, _ = tune_run
    ident = servotune("identify", "--from-run", name, "--archive", str(archive), columns=columns)
    assert ident.returncode == 0, ident.stderr
    _assert_fits(ident.stdout + ident.stderr, columns)
    plan = servotune("tune", "--sim", "--dry-run", "--archive", str(archive), columns=columns)
    assert plan.returncode == 0, plan.stderr
    _assert_fits(plan.stdout, columns)
    if columns == 120:  # wide enough: the windows row is not wrapped
        assert re.search(r"windows +torque demand <= .* from the start\n", plan.stdout)


def test_dry_run_reads_the_drive_and_neither_enables_nor_writes(tmp_path: Path) -> None:
    archive = tmp_path / "runs"
    plan = servotune("tune", "--sim", "--dry-run", "--archive", str(archive))
    assert plan.returncode == 0, plan.stderr
    text = " ".join(plan.stdout.split())
    assert "rated torque 5.7 N m" in text and "amplitude 0.285 N m" in text  # read over SDO
    assert "torque demand <= 1.71 N m, speed <= 60 rad/s" in text
    assert "may write compensator_type, fir_delay_s" in text
    assert "dry run: the drive was not enabled and nothing was written" in text
    assert not list(archive.glob("*.mcap"))  # no run: nothing moved
    status = servotune("status", "--sim", "--json", "--archive", str(archive))
    assert status.returncode == 0, status.stderr
    assert '"compensator_type": 0' in status.stdout.replace("0.0", "0")


def test_a_real_bus_without_a_terminal_and_without_yes_refuses_before_connecting(
    tune_run: tuple[Path, str, str], tmp_path: Path
) -> None:
    archive, _, _ = tune_run  # holds an identification of node 1, for verify
    before = sorted(archive.glob("*.mcap"))
    # A python-can virtual bus with no drive on it: the refusal comes before any frame.
    for command in ("identify", "verify", "tune"):
        done = servotune(command, "-i", "virtual", "-c", "no-drive-here", "--archive", str(archive))
        assert done.returncode == 2, (command, done.stderr)
        assert done.stderr == f"error: {NOT_CONFIRMED}\n", command
    assert sorted(archive.glob("*.mcap")) == before  # no run: nothing was enabled
    archive = tmp_path / "runs"
    # --yes goes past the question: to the bus, where no drive answers (exit 3).
    passed = servotune("identify", "-i", "virtual", "-c", "no-drive-here", "--yes",
                       "--archive", str(archive))  # fmt: skip
    assert passed.returncode == 3, passed.stderr
    assert NOT_CONFIRMED not in passed.stderr


def test_on_a_terminal_the_plan_is_shown_and_no_stops_it(tmp_path: Path) -> None:
    code, screen = on_a_tty(
        "identify", "-i", "virtual", "-c", "no-drive-here", "--amplitude", "0.2",
        "--archive", str(tmp_path / "runs"), answer="n\n",
    )  # fmt: skip
    text = " ".join(ANSI.sub("", screen).split())
    assert code == 2, screen
    assert "identify will move the axis of node 1 on virtual no-drive-here:" in text
    assert "mode velocity control at 5 rad/s with prbs torque added" in text
    assert "amplitude 0.2 N m" in text and "duration 4 s of excitation" in text
    assert "windows torque demand <= 30 % of rated, speed <= 60 rad/s" in text
    assert "error: identify not confirmed: the axis did not move" in text


def test_colour_on_a_terminal_only_and_never_with_no_color(
    tune_run: tuple[Path, str, str],
) -> None:
    archive, run_name, _ = tune_run
    code, screen = on_a_tty("identify", "--from-run", run_name, "--archive", str(archive))
    assert code == 0, screen
    assert "\x1b[33" in screen and "warning" in screen  # yellow warnings
    code, plain = on_a_tty(
        "identify", "--from-run", run_name, "--archive", str(archive), env={"NO_COLOR": "1"}
    )
    assert code == 0 and "warning" in plain and "\x1b[33" not in plain


def test_on_a_terminal_the_verdict_is_coloured_and_each_stage_drawn(
    tune_run: tuple[Path, str, str],
) -> None:
    archive, _, _ = tune_run
    code, screen = on_a_tty("verify", "--sim", "--allow-none", "--archive", str(archive))
    assert code in (0, 1), screen
    verdict = "\x1b[32m\x1b[1mPASSED" if code == 0 else "\x1b[31m\x1b[1mFAILED"
    assert verdict in screen
    text = ANSI.sub("", screen)
    for stage in ("connect", "verify: open loop", "verify: speed step"):
        assert re.search(rf"{re.escape(stage)} +done in \d+\.\d s", text), stage
    assert re.search(r"verify: open loop +\[#*-*\] +\d+%  \d+\.\d s left", text)
    assert "00:00:00" not in text


def test_progress_names_the_stage_and_its_real_remaining_time() -> None:
    class Screen(io.StringIO):
        def isatty(self) -> bool:
            return True

    now = [100.0]
    screen = Screen()
    progress = Progress(True, stream=screen, clock=lambda: now[0])
    progress.stage("connect")
    now[0] += 0.5
    progress("identify", 0, 4000)  # 4000 samples at 1 kHz
    now[0] += 1.0
    progress("identify", 1000, 4000)
    assert screen.getvalue().rsplit("\r", 1)[-1].startswith("excitation")
    assert "3.0 s left" in screen.getvalue().rsplit("\r", 1)[-1]
    now[0] += 3.0
    progress("identify", 4000, 4000)
    progress("analysis", 0, 0)
    now[0] += 2.0
    progress.close()
    assert [ANSI.sub("", line).split() for line in progress.lines] == [
        ["connect", "done", "in", "0.5", "s"],
        ["excitation", "done", "in", "4.0", "s"],
        ["analysis", "done", "in", "2.0", "s"],
    ]
    quiet = Progress(True, stream=io.StringIO())  # not a terminal: nothing drawn
    quiet("identify", 10, 100)
    assert quiet.lines == []


def test_report_completes_run_names_without_loading_the_maths(
    tune_run: tuple[Path, str, str],
) -> None:
    archive, name, _ = tune_run
    probe = (
        "import atexit, sys; "
        "atexit.register(lambda: print('scipy loaded' if 'scipy' in sys.modules else "
        "'scipy not loaded', file=sys.stderr)); "
        "from tuner.cli import main; main()"
    )
    env = {
        **os.environ,
        "_SERVOTUNE_COMPLETE": "bash_complete",
        "COMP_WORDS": f"servotune report {name[:8]}",
        "COMP_CWORD": "2",
        "SERVOTUNE_ARCHIVE": str(archive),
    }
    done = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, env=env, timeout=60
    )
    assert f"plain,{name}" in done.stdout.splitlines(), done.stdout + done.stderr
    assert "plain,latest" not in done.stdout  # does not start with the prefix typed
    assert done.stderr.strip() == "scipy not loaded"
