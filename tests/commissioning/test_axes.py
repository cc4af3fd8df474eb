"""``--node 1,2,3``: several axes one after another, a summary, a JSON list, the worst exit code."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.commissioning.conftest import CliRunner
from tests.processes import free_port
from tuner.archive.reader import list_runs


def test_status_of_two_axes_is_a_json_list_one_object_per_node(cli: CliRunner) -> None:
    out = cli("status", "--sim", "--node", "4,2", "--json")
    assert out.code == 0, out.err
    objects = out.json()
    assert [o["node"] for o in objects] == [4, 2]  # in the order given
    single = cli("status", "--sim", "--node", "4", "--json").json()
    assert isinstance(single, dict)
    assert set(objects[0]) == set(single)  # the same object a single-node run prints


def test_identify_two_axes_writes_one_run_file_each_and_a_summary(
    cli: CliRunner, archive: Path
) -> None:
    out = cli("identify", "--sim", "--node", "1,2", "--duration", "1")
    assert out.code == 0, out.err
    assert "== node 1 ==" in out.out and "== node 2 ==" in out.out
    summary = out.out[out.out.index("summary") :]
    runs = list_runs(archive)
    assert sorted((s.node, s.command) for s in runs) == [(1, "identify"), (2, "identify")]
    for s in runs:
        assert s.result == "ok"
        assert s.run in summary


def test_a_failing_axis_does_not_stop_the_others_and_sets_the_exit_code(
    cli: CliRunner, archive: Path
) -> None:
    assert cli("identify", "--sim", "--node", "3", "--duration", "1").code == 0
    # Node 5 has no identification run: its verify is an input error (2); node 3 runs.
    out = cli("verify", "--sim", "--node", "5,3", "--duration", "1", "--allow-none", "--json")
    objects = out.json()
    assert [o["node"] for o in objects] == [5, 3]
    assert objects[0]["exit_code"] == 2 and "identif" in objects[0]["error"]
    assert "passed" in objects[1]  # node 3 was verified after node 5 failed
    assert out.code == max(2, 0 if objects[1]["passed"] else 1)
    assert "error: node 5:" in out.err and "Traceback" not in out.err
    assert [s.node for s in list_runs(archive) if s.command == "verify"] == [3]


def test_a_bus_failure_stops_the_remaining_axes(cli: CliRunner) -> None:
    port = free_port()  # nothing listens there
    url = f"ws://127.0.0.1:{port}/"
    out = cli("status", "-i", "remote", "-c", url, "--node", "1,2,3", "--json")
    assert out.code == 3
    objects = out.json()
    assert [o["node"] for o in objects] == [1, 2, 3]
    assert objects[0]["exit_code"] == 3 and "cannot open CAN bus" in objects[0]["error"]
    assert objects[1]["error"] == objects[2]["error"] == "not run (the bus failed)"
    assert out.err.count("error:") == 1


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("1,1", "node 1 is given twice"),
        ("0", "node id 0 is not in 1..127"),
        ("2,x", "expected node ids"),
        ("128", "not in 1..127"),
    ],
)
def test_bad_node_lists_are_one_line_usage_errors(cli: CliRunner, value: str, message: str) -> None:
    out = cli("status", "--sim", "--node", value)
    assert out.code == 2
    assert message in out.err and out.err.count("\n") == 1


def test_commands_that_take_one_node_say_so(cli: CliRunner, tmp_path: Path) -> None:
    out = cli("reset", "--sim", "--node", "1,2")
    assert out.code == 2 and "reset takes one --node, got 1, 2" in out.err
    out = cli("params", "save", str(tmp_path / "p.toml"), "--sim", "--node", "1,2")
    assert out.code == 2 and "params save takes one --node" in out.err
    assert not (tmp_path / "p.toml").exists()
