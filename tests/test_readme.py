"""README.md runs as written: every shell line of its ``sh`` blocks, and every command of
its command table, against the virtual drive, in a temporary directory laid out like a
clone (the repository's top-level entries linked in, outputs kept out of the repository).

* ``pip install`` is not re-run (CI's `.ci/run` has just installed exactly that); the test
  checks that what it names exists (the package, its extras) and runs the rest of the line.
* ``pytest`` alone is this test suite: checked to be what `.ci/run` runs, not re-run.
* The benchmark command runs with ``--collect-only`` (the benchmarks take minutes; this
  checks the command and that it finds them).
* A block that starts background jobs (``&``) runs as one job-controlled script; its
  background jobs are ended when the block is done.
* The VM lines (``bash tests/vm/...``: apt, then a qemu guest) run only with
  ``SERVOTUNE_TEST_VM=1``; otherwise their scripts are checked to exist and parse.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
LINE_TIMEOUT_S = 180.0


@dataclass(frozen=True)
class Block:
    """One fenced ``sh`` block: its logical lines (continuations joined, comments dropped)."""

    first_line: int
    lines: tuple[str, ...]

    @property
    def background(self) -> bool:
        return any(re.search(r"&\s*$", line) and not line.endswith("&&") for line in self.lines)


def _logical_lines(raw: list[str]) -> list[str]:
    out: list[str] = []
    pending = ""
    for line in raw:
        text = line.rstrip()
        if text.endswith("\\"):
            pending += text[:-1] + " "
            continue
        text = pending + text
        pending = ""
        # Drop comments (a # that starts a word, outside quotes is all the README uses).
        stripped = re.sub(r"(^|\s)#.*$", "", text).strip()
        if stripped:
            out.append(stripped)
    return out


def readme_blocks(text: str) -> list[Block]:
    blocks: list[Block] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        m = re.match(r"^```(\w*)\s*$", lines[i])
        if m:
            lang, start = m.group(1), i + 1
            j = start
            while j < len(lines) and not lines[j].startswith("```"):
                j += 1
            if lang in ("sh", "bash", "shell"):
                blocks.append(Block(start + 1, tuple(_logical_lines(lines[start:j]))))
            i = j + 1
            continue
        i += 1
    return blocks


def table_commands(text: str) -> list[str]:
    """Inline ``servotune ...`` commands in the first column of the command table.

    A command that starts a line of an ``sh`` block (``servotune sim`` ...) runs there.
    """
    in_blocks = [line for block in readme_blocks(text) for line in block.lines]
    commands = []
    lines = text.splitlines()
    start = lines.index("| command | what it does |")
    for line in lines[start:]:
        if not line.strip():
            break
        if not line.startswith("| `servotune"):
            continue
        first_cell = line.split("|")[1]
        for code in re.findall(r"`([^`]+)`", first_cell):
            shown_in_a_block = any(b.startswith(code + " ") for b in in_blocks)
            if code.startswith("servotune") and not shown_in_a_block:
                commands.append(code)
    return commands


def _project() -> dict[str, object]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))


def check_pip_install(command: str) -> None:
    """The package and extras a ``pip install`` names exist in pyproject.toml."""
    project = _project()["project"]
    assert isinstance(project, dict)
    extras = set(project.get("optional-dependencies", {}))
    args = [a for a in shlex.split(command)[2:] if not a.startswith("-")]
    assert args, f"pip install of nothing: {command!r}"
    for spec in args:
        m = re.fullmatch(r"(\.|servotune)(?:\[([\w,]+)\])?", spec)
        assert m, f"README installs {spec!r}: only the project itself (. or servotune)"
        for extra in (m.group(2) or "").split(","):
            assert not extra or extra in extras, f"no extra {extra!r} in pyproject.toml"


def _environment(workdir: Path) -> dict[str, str]:
    env = dict(os.environ)
    env.pop("SERVOTUNE_ARCHIVE", None)
    env["HOME"] = str(workdir / "home")
    (workdir / "home").mkdir(exist_ok=True)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    return env


def _run(command: str, workdir: Path, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["bash", "-c", command],
        cwd=workdir,
        env=env,
        capture_output=True,
        text=True,
        timeout=LINE_TIMEOUT_S,
    )


def run_line(line: str, workdir: Path, env: dict[str, str]) -> str | None:
    """Run one README line; return a failure description or ``None``."""
    parts = [p.strip() for p in line.split("&&")]
    rest = []
    for part in parts:
        if part.startswith("pip install"):
            check_pip_install(part)
        elif part == "pytest":
            assert re.search(r"^\s*pytest\s*$", (ROOT / ".ci" / "run").read_text(), re.M), (
                ".ci/run must run the README's test command `pytest`"
            )
        elif part.startswith("bash tests/vm/") and not os.environ.get("SERVOTUNE_TEST_VM"):
            script = ROOT / shlex.split(part)[1]
            assert script.is_file(), f"README runs {script}, which does not exist"
            syntax = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
            assert syntax.returncode == 0, f"{script}: {syntax.stderr}"
        elif part.startswith("pytest tests/benchmarks"):
            rest.append(part + " --collect-only -q -p no:cacheprovider")
        else:
            rest.append(part)
    if not rest:
        return None
    done = _run(" && ".join(rest), workdir, env)
    if done.returncode != 0:
        tail = (done.stderr or done.stdout).strip().splitlines()[-3:]
        return f"`{line}` exited {done.returncode}: {' | '.join(tail)}"
    return None


def run_background_block(block: Block, workdir: Path, env: dict[str, str]) -> str | None:
    """Run a block with background jobs as one script (job control on, so that
    the background jobs take SIGINT) and end its jobs afterwards."""
    # The trap must not fail itself (set -e): with no job left, kill has nothing to do.
    script = ["set -m", "set -e", "trap 'set +e; kill -INT $(jobs -p) 2>/dev/null; wait' EXIT"]
    for line in block.lines:
        if line.endswith("&") and not line.endswith("&&"):
            script.append(line)
            # Give a server or drive a moment to listen before the next line uses it.
            script.append("sleep 3")
        else:
            script.append(line)
    proc = subprocess.Popen(
        ["bash", "-c", "\n".join(script)],
        cwd=workdir,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        _, err = proc.communicate(timeout=6 * LINE_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate()
        return f"block at README line {block.first_line} timed out: {err[-500:]}"
    if proc.returncode != 0:
        return f"block at README line {block.first_line} exited {proc.returncode}: {err[-800:]}"
    return None


@pytest.fixture
def clone_like(tmp_path: Path) -> Path:
    """A temporary directory with the repository's top-level entries linked in."""
    work = tmp_path / "clone"
    work.mkdir()
    for entry in ROOT.iterdir():
        if entry.name in (".git", "servotune-runs") or entry.name.startswith(".pytest"):
            continue
        (work / entry.name).symlink_to(entry)
    return work


def test_readme_has_the_two_setup_commands() -> None:
    text = README.read_text(encoding="utf-8")
    first = readme_blocks(text)[0].lines
    assert first[0] == "pip install -e . && servotune tune --sim"
    assert first[1].startswith("pip install -e '.[test") and first[1].endswith("&& pytest")


def test_every_readme_shell_line_runs(clone_like: Path) -> None:
    text = README.read_text(encoding="utf-8")
    env = _environment(clone_like)
    failures = []
    for block in readme_blocks(text):
        if block.background:
            failure = run_background_block(block, clone_like, env)
            if failure:
                failures.append(failure)
            continue
        for line in block.lines:
            failure = run_line(line, clone_like, env)
            if failure:
                failures.append(failure)
    assert failures == []


def test_every_command_of_the_table_runs(clone_like: Path) -> None:
    text = README.read_text(encoding="utf-8")
    env = _environment(clone_like)
    commands = table_commands(text)
    assert len(commands) >= 10
    failures = [f for f in (run_line(c, clone_like, env) for c in commands) if f]
    assert failures == []


def test_the_harness_catches_a_failing_line(tmp_path: Path) -> None:
    env = _environment(tmp_path)
    assert run_line("servotune runs show no-such-run", tmp_path, env) is not None
    assert run_line("servotune --version", tmp_path, env) is None
    with pytest.raises(AssertionError):
        check_pip_install("pip install -e '.[nosuchextra]'")
    assert shutil.which("bash")
