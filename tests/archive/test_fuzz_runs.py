"""Hostile run files: random truncations and corruptions of a real run file.

Whatever the damage, ``runs show``, ``runs recover``, ``runs export`` and ``report``
end with exit 0 or a one-line ``error:`` (exit 2), never a traceback or exit 70; and a
recovered copy always reads back.
"""

from __future__ import annotations

import io
import shutil
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.archive.factory import write_tune_run
from tuner.archive import read_run
from tuner.cli import run as cli_run


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    return write_tune_run(tmp_path_factory.mktemp("pristine")).read_bytes()


def _cli(*args: str) -> tuple[int, str]:
    err = io.StringIO()
    with redirect_stdout(io.StringIO()), redirect_stderr(err):
        code = cli_run(list(args))
    return code, err.getvalue()


def _assert_clean(code: int, err: str, what: str) -> None:
    assert code in (0, 2), f"{what}: exit {code}: {err}"
    assert "Traceback" not in err and "internal error" not in err, f"{what}: {err}"
    if code:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), f"{what}: {err}"


damage = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0.0, 1.0), st.just(0)),
    st.tuples(st.just("flip"), st.floats(0.0, 1.0), st.integers(0, 7)),
    st.tuples(st.just("zero"), st.floats(0.0, 1.0), st.integers(1, 4096)),
)


@settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(cuts=st.lists(damage, min_size=1, max_size=3))
def test_damaged_run_files_never_crash_the_tools(
    pristine: bytes, tmp_path: Path, cuts: list[tuple[str, float, int]]
) -> None:
    data = bytearray(pristine)
    for kind, where, amount in cuts:
        if not data:
            break
        at = min(int(where * len(data)), len(data) - 1)
        if kind == "truncate":
            del data[at:]
        elif kind == "flip":
            data[at] ^= 1 << amount
        else:
            data[at : at + amount] = bytes(min(amount, len(data) - at))
    work = tmp_path / f"case-{abs(hash(bytes(data))) % 10**9}"
    shutil.rmtree(work, ignore_errors=True)
    archive = work / "runs"
    archive.mkdir(parents=True)
    path = archive / "20260101T000000Z-tune-node1.mcap"
    path.write_bytes(bytes(data))
    opts = ["--archive", str(archive)]
    _assert_clean(*_cli("runs", "list", *opts), "runs list")
    shown = _cli("runs", "show", str(path), *opts)
    _assert_clean(*shown, "runs show")
    _assert_clean(
        *_cli("runs", "export", str(path), "--samples", str(work / "s.csv"), *opts), "runs export"
    )
    _assert_clean(*_cli("report", str(path), "--out", str(work / "r.html"), *opts), "report")
    recovered = _cli("runs", "recover", str(path), "--out", str(work / "copy.mcap"), *opts)
    _assert_clean(*recovered, "runs recover")
    if recovered[0] == 0:
        read_run(work / "copy.mcap")  # the copy always reads back
