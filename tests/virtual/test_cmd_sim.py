"""``servotune sim`` in its own process, reached over python-can-remote on 127.0.0.1."""

from __future__ import annotations

import signal
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import canopen
import click
import pytest

from drivers.virtual.node import EDS_PATH
from tests.processes import free_port, start_remote_server
from tuner.cli import run
from tuner.cli.sim import sim

NODE_ID = 3


def stop(proc: subprocess.Popen[str] | subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture
def remote_url() -> Iterator[str]:
    port = free_port()
    server = start_remote_server(port)
    try:
        yield f"ws://127.0.0.1:{port}/"
    finally:
        stop(server)


def test_sim_serves_a_host_in_another_process(remote_url: str, tmp_path: Path) -> None:
    host_bus = can.Bus(interface="remote", channel=remote_url)
    network = canopen.Network(host_bus)
    network.NOTIFIER_CYCLE = 0.1
    boot: list[can.Message] = []
    network.listeners.append(_Collect(boot))  # type: ignore[arg-type]
    network.connect()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tuner",
            "sim",
            "--interface",
            "remote",
            "--channel",
            remote_url,
            "--node",
            str(NODE_ID),
            "--state-file",
            str(tmp_path / "state.json"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        banner = proc.stdout.readline()
        assert f"node {NODE_ID}" in banner and remote_url.rstrip("/") in banner
        node = network.add_node(NODE_ID, str(EDS_PATH))
        assert node.sdo[0x1000].raw == 0x00020192
        node.nmt.send_command(0x01)
        node.sdo[0x2000][1].raw = 0.9
        node.sdo[0x1010][1].raw = 0x65766173
        got: list[can.Message] = []
        for _ in range(20):
            network.send_message(0x80, b"")
            time.sleep(0.01)
        deadline = time.monotonic() + 5.0
        while len(got) < 10 and time.monotonic() < deadline:
            time.sleep(0.05)
            got = [m for m in boot if m.arbitration_id == 0x180 + NODE_ID]
        assert len(got) >= 10
        assert struct.unpack("<Hi", bytes(got[0].data))[0] & 0x4F == 0x40
        assert any(m.arbitration_id == 0x700 + NODE_ID and m.data[0] == 0 for m in boot)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 130, err
        assert "stopped" in out
        assert (tmp_path / "state.json").exists()
    finally:
        stop(proc)
        network.disconnect()


class _Collect(can.Listener):
    def __init__(self, into: list[can.Message]) -> None:
        self.into = into

    def on_message_received(self, msg: can.Message) -> None:
        self.into.append(msg)


def test_sim_rejects_a_bad_plant_file_with_exit_code_2(tmp_path: Path) -> None:
    bad = tmp_path / "plant.toml"
    bad.write_text("[plant]\njm = -1.0\njl = 1.0\nks = 1.0\nkv = 0.0\n", encoding="utf-8")
    group = click.Group(commands={"sim": sim})
    assert run(["sim", "--interface", "virtual", "--plant", str(bad)], group=group) == 2
