"""Shell completion of run names (click's _SERVOTUNE_COMPLETE protocol), as bash asks."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from tuner.archive import RunWriter

ROOT = Path(__file__).resolve().parents[2]


def _complete(words: str, archive: Path | None, cwd: Path) -> list[str]:
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "_SERVOTUNE_COMPLETE": "bash_complete",
        "COMP_WORDS": words,
        "COMP_CWORD": str(len(words.split(" ")) - 1),
    }
    env.pop("SERVOTUNE_ARCHIVE", None)
    if archive is not None:
        env["SERVOTUNE_ARCHIVE"] = str(archive)
    proc = subprocess.run(
        [sys.executable, "-m", "tuner"], capture_output=True, text=True, env=env, cwd=cwd
    )
    assert proc.returncode == 0, proc.stderr
    return [line.split(",", 1)[1] for line in proc.stdout.splitlines()]


def test_run_arguments_complete_the_archives_run_names(tmp_path: Path) -> None:
    archive = tmp_path / "runs"
    names = []
    for command in ("identify", "tune"):
        with RunWriter.create(archive, command, 1, []) as run:
            names.append(run.name)
    newest_first = sorted(names, reverse=True)
    assert _complete("servotune runs show ", archive, tmp_path) == ["latest", *newest_first]
    tune = [n for n in names if "-tune-" in n]
    prefix = tune[0][: tune[0].index("-tune-") + 3]
    assert _complete(f"servotune report {prefix}", archive, tmp_path) == tune
    assert _complete("servotune runs export la", archive, tmp_path) == ["latest"]
    # --archive given before the argument wins over the environment.
    words = f"servotune runs show --archive {archive} 2"
    assert _complete(words, tmp_path / "elsewhere", tmp_path) == newest_first
    # No archive yet: only "latest", no error.
    assert _complete("servotune runs show ", tmp_path / "none", tmp_path) == ["latest"]


def test_command_names_complete_from_the_table(tmp_path: Path) -> None:
    assert _complete("servotune ru", None, tmp_path) == ["runs"]
    assert _complete("servotune re", None, tmp_path) == ["report", "reset"]
    assert "--version" in _complete("servotune --", None, tmp_path)


_PROBE = """
import sys
from tuner.cli import run
try:
    run([])
finally:
    heavy = ("can", "canopen", "mcap", "scipy", "tuner.archive.reader", "drivers.cia402")
    print("loaded:" + ",".join(m for m in heavy if m in sys.modules), file=sys.stderr)
"""


def test_a_run_name_completes_without_the_drive_layer_or_the_reader(tmp_path: Path) -> None:
    # Issue 14: a TAB must answer at once; python-can, canopen, mcap and scipy took most
    # of its 0.37 s. The answer is still right (the names in the archive).
    archive = tmp_path / "runs"
    with RunWriter.create(archive, "identify", 1, []) as written:
        pass
    for words in ("servotune runs show 2", "servotune report 2", "servotune runs export 2"):
        env = {
            **os.environ,
            "PYTHONPATH": str(ROOT),
            "_SERVOTUNE_COMPLETE": "bash_complete",
            "COMP_WORDS": words,
            "COMP_CWORD": str(len(words.split(" ")) - 1),
            "SERVOTUNE_ARCHIVE": str(archive),
        }
        proc = subprocess.run(
            [sys.executable, "-c", _PROBE], capture_output=True, text=True, env=env, cwd=tmp_path
        )
        assert proc.stdout.splitlines() == [f"plain,{written.name}"], proc.stderr
        assert "loaded:\n" in proc.stderr or proc.stderr.endswith("loaded:"), proc.stderr
