"""Start-up of the command line: ``servotune --version`` / ``--help`` against a bare
``python -c pass`` measured in the same run (the baseline of issue 14).

Run: ``pytest tests/benchmarks/bench_cli.py -o python_files='bench_*.py' -s``
(prints its figures; a few seconds).
"""

from __future__ import annotations

import shutil
import statistics
import subprocess
import sys
import time

REPEATS = 7


def _wall_s(argv: list[str]) -> float:
    times = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        subprocess.run(argv, check=True, capture_output=True)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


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
