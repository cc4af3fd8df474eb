"""Fixtures: a virtual drive and a host on a private python-can ``virtual`` channel.

The host has two connections to the channel: a canopen Network with a
RemoteNode for SDO/NMT, and a raw bus on which it sends SYNC and reads the
TPDOs in lockstep (every SYNC is answered before :meth:`Host.sync` returns).
"""

from __future__ import annotations

import dataclasses
import struct
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import canopen
import numpy as np
import pytest

from drivers.virtual.node import EDS_PATH, VirtualDrive
from drivers.virtual.plant import PlantConfig, default_plant

NODE_ID = 1
TPDO1 = 0x180 + NODE_ID
TPDO2 = 0x280 + NODE_ID
RPDO1 = 0x200 + NODE_ID
RPDO2 = 0x300 + NODE_ID
RPDO3 = 0x400 + NODE_ID
EMCY = 0x80 + NODE_ID


def ideal(plant: PlantConfig) -> PlantConfig:
    """The plant with a perfect sensor (no noise, no quantisation)."""
    return dataclasses.replace(plant, quantum_rad_s=0.0, noise_rad_s=0.0)


class Host:
    """The test's side of the bus."""

    def __init__(self, channel: str, node_id: int = NODE_ID) -> None:
        self.raw = can.Bus(interface="virtual", channel=channel)
        self.network = canopen.Network(can.Bus(interface="virtual", channel=channel))
        self.network.NOTIFIER_CYCLE = 0.05  # quick teardown
        self.network.connect()
        self.node = self.network.add_node(node_id, str(EDS_PATH))
        self.frames: list[can.Message] = []

    def close(self) -> None:
        self.network.disconnect()
        self.raw.shutdown()

    def recv_until(self, done: Callable[[can.Message], bool], timeout_s: float = 2.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self.raw.recv(max(0.0, deadline - time.monotonic()))
            if msg is None:
                raise AssertionError("the drive did not answer in time")
            self.frames.append(msg)
            if done(msg):
                return

    def drain(self) -> None:
        """Read every frame already received (after an SDO round trip)."""
        self.node.sdo.upload(0x1000, 0)
        while (msg := self.raw.recv(0.0)) is not None:
            self.frames.append(msg)

    def sync(self, expect: tuple[int, ...] = (TPDO1, TPDO2)) -> dict[int, bytes]:
        """Send one SYNC and return the TPDOs it produced, by COB-ID."""
        got: dict[int, bytes] = {}
        self.raw.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        if not expect:
            self.drain()
            return got

        def done(msg: can.Message) -> bool:
            if msg.arbitration_id in expect:
                got[msg.arbitration_id] = bytes(msg.data)
            return len(got) == len(expect)

        self.recv_until(done)
        return got

    def run(self, n: int, each: Callable[[int], None] | None = None) -> dict[str, np.ndarray]:
        """n lockstep cycles with the default TPDO mapping, in SI units."""
        status, speed, demand, load = [], [], [], []
        for k in range(n):
            if each is not None:
                each(k)
            frames = self.sync()
            sw, v = struct.unpack("<Hi", frames[TPDO1])
            m, vl = struct.unpack("<ii", frames[TPDO2])
            status.append(sw)
            speed.append(v * 1e-3)
            demand.append(m * 1e-6)
            load.append(vl * 1e-3)
        return {
            "status": np.array(status),
            "speed": np.array(speed),
            "demand": np.array(demand),
            "load_speed": np.array(load),
        }

    def emcy_codes(self) -> list[int]:
        return [
            struct.unpack_from("<H", bytes(m.data))[0]
            for m in self.frames
            if m.arbitration_id == EMCY
        ]

    def enable(self, mode: int = 9) -> None:
        sdo = self.node.sdo
        sdo[0x6060].raw = mode
        for word in (0x06, 0x07, 0x0F):
            sdo[0x6040].raw = word
        assert sdo[0x6041].raw & 0x6F == 0x27

    def map_tpdo(self, number: int, objects: list[tuple[int, int]]) -> None:
        """Remap a TPDO over SDO (canopen's PDO API) and keep it on every SYNC."""
        tpdo = self.node.tpdo
        tpdo.read()
        pdo = tpdo[number]
        pdo.clear()
        for index, subindex in objects:
            pdo.add_variable(index, subindex)
        pdo.trans_type = 1
        pdo.enabled = True
        pdo.save()

    def operational(self) -> None:
        self.node.nmt.send_command(0x01)
        self.drain()


@dataclasses.dataclass
class Bench:
    drive: VirtualDrive
    host: Host
    node_bus: can.BusABC


@pytest.fixture
def make_bench(tmp_path: Path) -> Iterator[Callable[..., Bench]]:
    """Factory: ``make_bench(plant=None, state_file=None)`` -> started drive + host."""
    opened: list[Bench] = []

    def make(plant: PlantConfig | None = None, state_file: Path | None = None) -> Bench:
        channel = f"test-{uuid.uuid4().hex}"
        host = Host(channel)
        node_bus = can.Bus(interface="virtual", channel=channel)
        drive = VirtualDrive(node_bus, NODE_ID, plant=plant, state_file=state_file).start()
        bench = Bench(drive, host, node_bus)
        opened.append(bench)
        return bench

    yield make
    for bench in opened:
        bench.drive.stop()
        bench.node_bus.shutdown()
        bench.host.close()


@pytest.fixture
def bench(make_bench: Callable[..., Bench]) -> Bench:
    """The default plant with an ideal sensor, NMT operational."""
    b = make_bench(ideal(default_plant()))
    b.host.operational()
    return b
