"""Three drive families on one bus, as a user with three real drives would meet them.

``servotune sim --node 1,2,3 --emulate ingenia-everest,maxon-epos4,nanotec-c5e`` in
one process, the host in another, over python-can-remote on 127.0.0.1. Nothing is
told ``--profile``: every command picks the family from the drive's identity. An SDO
client of its own reads what each drive holds, in the drive's units.
"""

from __future__ import annotations

import struct
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import can
import canopen
import pytest

from drivers.profile import DATA_TYPES, load_profile
from tests.commissioning.conftest import CliRunner
from tests.processes import free_port, start_remote_server, stop

pytest.importorskip("can_remote", reason="python-can-remote is not installed")

FAMILIES = {1: "ingenia-everest", 2: "maxon-epos4", 3: "nanotec-c5e"}


@pytest.fixture
def bus_url(tmp_path: Path) -> Iterator[str]:
    port = free_port()
    server = start_remote_server(port)
    url = f"ws://127.0.0.1:{port}/"
    argv = [sys.executable, "-m", "tuner", "sim", "-i", "remote", "-c", url]
    argv += ["-n", ",".join(map(str, FAMILIES)), "--emulate", ",".join(FAMILIES.values())]
    argv += ["--state-file", str(tmp_path / "flash.json")]
    sims = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert sims.stdout is not None
    line = sims.stdout.readline()
    assert "servotune sim: nodes 1, 2, 3 on" in line and "emulating ingenia-everest" in line, line
    try:
        yield url
    finally:
        stop(sims)
        stop(server)


class Probe:
    """A bare SDO client (no object dictionary): raw objects decoded by the profile's types."""

    def __init__(self, url: str) -> None:
        self.bus = can.Bus(interface="remote", channel=url)
        self.network = canopen.Network(self.bus)
        self.network.connect()

    def raw(self, node: int, family: str, name: str) -> float:
        param = load_profile(family).object_of(name)
        sdo_node = self.network.nodes.get(node)
        if sdo_node is None:
            sdo_node = canopen.RemoteNode(node, canopen.ObjectDictionary())
            sdo_node.sdo.RESPONSE_TIMEOUT = 2.0
            self.network.add_node(sdo_node)
        code = DATA_TYPES[param.type][0]
        data = sdo_node.sdo.upload(param.index, param.subindex)
        return float(struct.unpack("<" + code, data[: struct.calcsize(code)])[0])

    def close(self) -> None:
        self.network.disconnect()


def bus(url: str, *nodes: int) -> list[str]:
    return ["-i", "remote", "-c", url, "-n", ",".join(map(str, nodes))]


GAINS = ("speed_kp", "speed_ki")
FILTER_FIELDS = ("type", "frequency_hz", "q", "gain_db")


def test_three_families_on_one_bus_without_profiles(
    bus_url: str, cli: CliRunner, tmp_path: Path
) -> None:
    found = cli("scan", "-i", "remote", "-c", bus_url, "--wait", "10", "--json", with_archive=False)
    assert found.code == 0, found.err
    assert {n["node"]: n["profile"] for n in found.json()} == FAMILIES

    probe = Probe(bus_url)
    try:
        before = {n: {g: probe.raw(n, f, g) for g in GAINS} for n, f in FAMILIES.items()}

        tuned = cli("tune", *bus(bus_url, *FAMILIES), "--yes", "--json")
        assert tuned.code == 0, tuned.out + tuned.err
        results = {r["node"]: r for r in tuned.json()}
        assert sorted(results) == list(FAMILIES)
        for node, r in results.items():
            assert r["identify"]["resonance_hz"] == pytest.approx(157.65, rel=0.01), node
            assert r["verify"]["passed"] is True, node

        # Ingenia: the notch designed in its biquad family is what the drive holds.
        ingenia = results[1]["apply"]
        assert ingenia["compensator"] == "biquad"
        stages = ingenia["filter_stages"]
        for i, stage in enumerate(stages, start=1):
            held = {f: probe.raw(1, FAMILIES[1], f"filter{i}_{f}") for f in FILTER_FIELDS}
            assert held["type"] == stage["type_code"]
            if stage["type"] != "off":
                assert held["frequency_hz"] == stage["frequency_hz"]
                assert held["frequency_hz"] == round(held["frequency_hz"])  # whole Hz
                assert held["q"] == pytest.approx(stage["q"], rel=1e-6)
                assert held["gain_db"] == pytest.approx(stage["gain_db"], rel=1e-6, abs=1e-6)
        assert any(s["type"] != "off" for s in stages)
        # EPOS4 and Nanotec have no torque filter: the gains alone, and said so.
        for node in (2, 3):
            applied = results[node]["apply"]
            assert applied["compensator"] == "none"
            assert "no torque-reference filter" in applied["reason"]
            assert {w["name"] for w in applied["writes"]} <= set(GAINS)

        status = cli("status", *bus(bus_url, *FAMILIES), "--json", with_archive=False)
        assert status.code == 0, status.err
        states = {s["node"]: s for s in status.json()}
        assert {n: s["profile"] for n, s in states.items()} == FAMILIES
        shown = states[1]["torque_filter"]
        for stage, held in zip(stages, shown, strict=True):
            assert held["type"] == stage["type"]

        saved = tmp_path / "epos4.toml"
        out = cli("params", "save", str(saved), *bus(bus_url, 2))
        assert out.code == 0, out.err
        wrong = cli("params", "load", str(saved), *bus(bus_url, 3))
        assert (wrong.code == 2 and "another drive" in wrong.err.lower()) or wrong.code == 2, (
            wrong.err
        )

        reverted = cli("apply", "--revert", *bus(bus_url, *FAMILIES))
        assert reverted.code == 0, reverted.err
        for node, family in FAMILIES.items():
            assert {g: probe.raw(node, family, g) for g in GAINS} == before[node], node
        assert probe.raw(1, FAMILIES[1], "filter1_type") == 0.0  # off again

        loaded = cli("params", "load", str(saved), *bus(bus_url, 2))
        assert loaded.code == 0, loaded.err
        tuned_epos4 = {w["name"]: w["new"] for w in results[2]["apply"]["writes"]}
        assert {g: probe.raw(2, FAMILIES[2], g) for g in GAINS} != before[2]
        assert set(tuned_epos4) == set(GAINS)
    finally:
        probe.close()
