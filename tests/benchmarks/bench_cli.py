"""Start-up of the command line: ``servotune --version`` / ``--help`` and a TAB
completion (of a command, of a run name) against a bare ``python -c pass`` measured in
the same run (the baseline of issue 14).

Run: ``pytest tests/benchmarks/bench_cli.py -o python_files='bench_*.py' -s``
(prints its figures; a few seconds).
"""

from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPEATS = 7


def _wall_s(argv: list[str], env: dict[str, str] | None = None) -> float:
    times = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        subprocess.run(argv, check=True, capture_output=True, env=env)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _completion_env(words: str, archive: Path) -> dict[str, str]:
    return {
        **os.environ,
        "_SERVOTUNE_COMPLETE": "bash_complete",
        "COMP_WORDS": words,
        "COMP_CWORD": str(len(words.split(" ")) - 1),
        "SERVOTUNE_ARCHIVE": str(archive),
    }


def test_tab_completion(tmp_path: Path) -> None:
    from tuner.archive import RunWriter

    servotune = shutil.which("servotune")
    assert servotune, "servotune is not installed in this environment"
    for _ in range(20):
        with RunWriter.create(tmp_path, "identify", 1, []):
            pass
    bare = _wall_s([sys.executable, "-c", "pass"])
    command = _wall_s([servotune], _completion_env("servotune ru", tmp_path))
    run_name = _wall_s([servotune], _completion_env("servotune runs show 2", tmp_path))
    print(
        f"\nTAB completion, median of {REPEATS}: python -c pass {bare * 1e3:.0f} ms; "
        f"a command {command * 1e3:.0f} ms ({command / bare:.1f}x), a run name of 20 "
        f"{run_name * 1e3:.0f} ms ({run_name / bare:.1f}x; imports the command's options)"
    )
    assert command < 0.3


def test_cli_start_up() -> None:
    servotune = shutil.which("servotune")
    assert servotune, "servotune is not installed in this environment"
    bare = _wall_s([sys.executable, "-c", "pass"])
    version = _wall_s([servotune, "--version"])
    help_ = _wall_s([servotune, "--help"])
    sub_help = _wall_s([servotune, "tune", "--help"])
    print(
        f"\nstart-up, median of {REPEATS}: python -c pass {bare * 1e3:.0f} ms; "
        f"servotune --version {version * 1e3:.0f} ms ({version / bare:.1f}x), "
        f"--help {help_ * 1e3:.0f} ms ({help_ / bare:.1f}x), "
        f"tune --help {sub_help * 1e3:.0f} ms ({sub_help / bare:.1f}x; imports the command)"
    )
    assert version < 0.3 and help_ < 0.3  # issue 14's target
