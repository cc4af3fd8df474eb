"""Several axes on one bus: ``sim --node 1,2,3`` in one process, the host in another,
over python-can-remote on 127.0.0.1: scan, tune three axes, params save/load."""

from __future__ import annotations

import itertools
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import canopen
import pytest

from drivers.virtual.node import EDS_PATH
from tests.commissioning.conftest import CliRunner
from tests.processes import free_port, start_remote_server, stop
from tuner.archive.reader import list_runs, read_run

NODES = (1, 2, 3)


def start_sims(url: str, nodes: tuple[int, ...], state_file: Path) -> subprocess.Popen[str]:
    """One ``servotune sim --node 1,2,3`` process hosting every node."""
    ids = ",".join(str(n) for n in nodes)
    argv = [sys.executable, "-m", "tuner", "sim", "-i", "remote", "-c", url, "-n", ids]
    proc = subprocess.Popen(
        [*argv, "--state-file", str(state_file)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert f"servotune sim: nodes {', '.join(str(n) for n in nodes)} on" in line, line
    return proc


@pytest.fixture
def bus_url(tmp_path: Path) -> Iterator[str]:
    port = free_port()
    server = start_remote_server(port)
    url = f"ws://127.0.0.1:{port}/"
    sims = start_sims(url, NODES, tmp_path / "flash.json")
    try:
        yield url
    finally:
        stop(sims)
        stop(server)


class Probe:
    """An SDO client of its own on the bus: reads what the drive holds, independently."""

    def __init__(self, url: str, node: int) -> None:
        self.bus = can.Bus(interface="remote", channel=url)
        self.network = canopen.Network(self.bus)
        self.network.connect()
        self.node = canopen.RemoteNode(node, str(EDS_PATH))
        self.network.add_node(self.node)

    def real32(self, index: int, sub: int) -> float:
        return float(struct.unpack("<f", self.node.sdo.upload(index, sub))[0])

    def u8(self, index: int, sub: int) -> int:
        return int(self.node.sdo.upload(index, sub)[0])

    def write_real32(self, index: int, sub: int, value: float) -> None:
        self.node.sdo.download(index, sub, struct.pack("<f", value))

    def close(self) -> None:
        self.network.disconnect()


def remote(url: str, *nodes: int) -> list[str]:
    return ["-i", "remote", "-c", url, "-n", ",".join(str(n) for n in nodes), "-p", "virtual"]


def test_scan_finds_the_three_drives_in_well_under_a_few_seconds(
    bus_url: str, cli: CliRunner
) -> None:
    start = time.monotonic()
    found = cli("scan", "-i", "remote", "-c", bus_url, "--json", with_archive=False)
    elapsed_s = time.monotonic() - start
    assert found.code == 0, found.err
    nodes = found.json()
    assert [n["node"] for n in nodes] == list(NODES)
    for n in nodes:
        assert n["vendor_id"] == 0 and n["product_code"] == 0x5354
        assert n["device_type"] == 0x00020192 and n["revision"] == 0x00010000
        assert n["profile"] == "virtual"
        assert "nmt_state" in n
    assert elapsed_s < 3.0
    table = cli("scan", "-i", "remote", "-c", bus_url, with_archive=False)
    assert table.code == 0 and "3 node(s)" in table.out and "virtual" in table.out


def test_tune_three_axes_one_after_another_then_params_round_trip(
    bus_url: str, cli: CliRunner, archive: Path, tmp_path: Path
) -> None:
    tuned = cli("tune", *remote(bus_url, *NODES), "--duration", "2", "--yes", "--json")
    assert tuned.code in (0, 1), tuned.err
    results = tuned.json()
    assert [r["node"] for r in results] == list(NODES)
    for r in results:
        assert r["identify"]["resonance_hz"] == pytest.approx(157.65, rel=0.01)
        assert r["verify"]["passed"] is (tuned.code == 0) or tuned.code == 1
    runs = list_runs(archive)
    assert sorted(s.node for s in runs) == list(NODES)  # one run file per axis
    spans = []
    for summary in runs:
        frames = read_run(summary.path, frames=True).frames
        spans.append((frames[0].timestamp, frames[-1].timestamp, summary.node))
        # The axes before it were left silent (NMT pre-operational): no TPDO of another
        # node is on the bus during this axis's run.
        others = {
            f.arbitration_id
            for f in frames
            if 0x181 <= f.arbitration_id <= 0x4FF and f.arbitration_id & 0x7F != summary.node
        }
        assert others == set(), (summary.node, sorted(map(hex, others)))
    spans.sort()
    assert [node for _, _, node in spans] == list(NODES)  # in the order given
    for (_, end, _), (start, _, _) in itertools.pairwise(spans):
        assert start >= end  # one axis after the other, never two at once

    saved = tmp_path / "node2.toml"
    out = cli("params", "save", str(saved), *remote(bus_url, 2), "--json")
    assert out.code == 0, out.err
    values = out.json()["parameters"]
    probe = Probe(bus_url, 2)
    try:
        assert probe.real32(0x2000, 1) == pytest.approx(values["speed_kp"], rel=1e-6)
        probe.write_real32(0x2000, 1, 0.05)  # someone changes the drive meanwhile
        probe.write_real32(0x2000, 2, 0.5)
        loaded = cli("params", "load", str(saved), *remote(bus_url, 2), "--json")
        assert loaded.code == 0, loaded.err
        assert probe.real32(0x2000, 1) == pytest.approx(values["speed_kp"], rel=1e-6)
        assert probe.real32(0x2000, 2) == pytest.approx(values["speed_ki"], rel=1e-6)
        assert probe.u8(0x2100, 0) == round(values["compensator_type"])
        assert probe.real32(0x2101, 1) == pytest.approx(values["fir_delay_s"], rel=1e-6)
    finally:
        probe.close()
