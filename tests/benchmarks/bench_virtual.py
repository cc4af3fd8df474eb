"""Benchmarks of the virtual drive (run: pytest tests/benchmarks -o python_files='bench_*.py' -s).

* lockstep: simulated seconds per wall second at 1 kHz SYNC with two TPDOs per
  cycle, the host waiting for both TPDOs before the next SYNC (in-process): on
  python-can's ``virtual`` bus (a notifier thread hand-off per frame) and on
  :class:`drivers.bus.InProcessBus` (the ``--sim`` link: the drive answers in the
  host's thread), the ratio of the two printed.
* real time: SYNC every 1 ms by the wall clock; the share of cycles whose two
  TPDOs arrived before the next SYNC (in-process, and across processes over
  python-can-remote on 127.0.0.1).
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator

import can
import canopen
import pytest

from drivers.bus import InProcessBus
from drivers.virtual.firmware import Firmware
from drivers.virtual.node import EDS_PATH, VirtualDrive
from drivers.virtual.plant import load_plant
from tests.processes import free_port, stop, wait_port

NODE_ID = 1
TPDOS = (0x180 + NODE_ID, 0x280 + NODE_ID)
SYNC = can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)
LOCKSTEP_CYCLES = 5000
REALTIME_CYCLES = 3000
CYCLE_S = 1e-3


def prepare(network: canopen.Network) -> None:
    """Operational, CSV with the FIR compensator in, enabled, a speed setpoint."""
    node = network.add_node(NODE_ID, str(EDS_PATH))
    sdo = node.sdo
    sdo[0x2101][1].raw = math.pi / 990.5
    sdo[0x2100].raw = 1
    sdo[0x6060].raw = 9
    for word in (0x06, 0x07, 0x0F):
        sdo[0x6040].raw = word
    sdo[0x60FF].raw = 5000
    node.nmt.send_command(0x01)
    sdo[0x1000].raw  # noqa: B018 - round trip: the NMT command has been handled


def answered(raw: can.BusABC, deadline: float) -> bool:
    seen: set[int] = set()
    while len(seen) < len(TPDOS):
        msg = raw.recv(max(0.0, deadline - time.perf_counter()))
        if msg is None:
            return False
        if msg.arbitration_id in TPDOS:
            seen.add(msg.arbitration_id)
    return True


@pytest.fixture
def in_process() -> Iterator[tuple[can.BusABC, canopen.Network]]:
    channel = f"bench-{uuid.uuid4().hex}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    drive = VirtualDrive(node_bus, NODE_ID).start()
    raw = can.Bus(interface="virtual", channel=channel)
    network = canopen.Network(can.Bus(interface="virtual", channel=channel))
    network.NOTIFIER_CYCLE = 0.05
    network.connect()
    prepare(network)
    yield raw, network
    network.disconnect()
    raw.shutdown()
    drive.stop()
    node_bus.shutdown()


def test_lockstep_speed(in_process: tuple[can.BusABC, canopen.Network]) -> None:
    raw, _ = in_process
    start = time.perf_counter()
    for _ in range(LOCKSTEP_CYCLES):
        raw.send(SYNC)
        assert answered(raw, time.perf_counter() + 2.0)
    wall_s = time.perf_counter() - start
    ratio = LOCKSTEP_CYCLES * CYCLE_S / wall_s
    print(
        f"\nlockstep, in-process, 1 kHz SYNC, 2 TPDOs/cycle: {ratio:.1f}x real time "
        f"({wall_s / LOCKSTEP_CYCLES * 1e6:.0f} us per cycle)"
    )
    assert ratio >= 5.0


def lockstep_in_sender_thread(cycles: int) -> tuple[float, float]:
    """Wall and CPU seconds for ``cycles`` SYNCs on the --sim link, each answered by 2 TPDOs.

    Both run in this thread, so the CPU time is what an idle machine's wall time would be.
    """
    node_bus, host_bus = InProcessBus.pair("bench")
    drive = VirtualDrive(node_bus, NODE_ID).start()
    network = canopen.Network(host_bus)
    network.NOTIFIER_CYCLE = 0.05
    network.connect()
    assert network.notifier is not None
    host_bus.attach(network.notifier)
    seen: list[int] = []
    try:
        prepare(network)
        for cob_id in TPDOS:
            network.subscribe(cob_id, lambda can_id, data, ts: seen.append(can_id))
        start, cpu = time.perf_counter(), time.thread_time()
        for _ in range(cycles):
            n = len(seen)
            network.send_message(0x80, b"")
            assert len(seen) == n + len(TPDOS)  # answered before send returned
        return time.perf_counter() - start, time.thread_time() - cpu
    finally:
        network.disconnect()
        drive.stop()
        host_bus.shutdown()
        node_bus.shutdown()


def test_lockstep_speed_in_sender_thread(in_process: tuple[can.BusABC, canopen.Network]) -> None:
    raw, _ = in_process
    start = time.perf_counter()
    for _ in range(LOCKSTEP_CYCLES // 5):
        raw.send(SYNC)
        assert answered(raw, time.perf_counter() + 2.0)
    handoff_s = (time.perf_counter() - start) / (LOCKSTEP_CYCLES // 5)
    wall_s, cpu_s = lockstep_in_sender_thread(LOCKSTEP_CYCLES)
    ratio = LOCKSTEP_CYCLES * CYCLE_S / wall_s
    per_cycle_s = wall_s / LOCKSTEP_CYCLES
    print(
        f"\nlockstep on the --sim link (drive answers in the sender's thread), 1 kHz SYNC, "
        f"2 TPDOs/cycle: {ratio:.1f}x real time ({per_cycle_s * 1e6:.0f} us per cycle; "
        f"{LOCKSTEP_CYCLES * CYCLE_S / cpu_s:.1f}x on CPU time, i.e. an idle core; "
        f"{handoff_s / per_cycle_s:.1f}x faster than the virtual bus's "
        f"{handoff_s * 1e6:.0f} us measured now)"
    )
    assert LOCKSTEP_CYCLES * CYCLE_S / cpu_s >= 20.0


def realtime_share(raw: can.BusABC, send: can.BusABC, cycles: int) -> float:
    on_time = 0
    t_next = time.perf_counter() + CYCLE_S
    for _ in range(cycles):
        while time.perf_counter() < t_next:
            pass
        send.send(SYNC)
        t_next += CYCLE_S
        if answered(raw, t_next):
            on_time += 1
        else:
            while raw.recv(0.0) is not None:  # late answers belong to the missed cycle
                pass
    return on_time / cycles


def test_realtime_in_process(in_process: tuple[can.BusABC, canopen.Network]) -> None:
    raw, _ = in_process
    share = realtime_share(raw, raw, REALTIME_CYCLES)
    print(f"\nreal time, in-process, 1 kHz SYNC: {100 * share:.2f} % of cycles answered in time")


def test_realtime_across_processes() -> None:
    port = free_port()
    url = f"ws://127.0.0.1:{port}/"
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "can_remote",
            "-i",
            "virtual",
            "-c",
            "0",
            "-H",
            "127.0.0.1",
            "-p",
            str(port),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    sim = None
    raw = network = None
    try:
        wait_port(port)
        sim = subprocess.Popen(
            [sys.executable, "-m", "tuner", "sim", "-i", "remote", "-c", url, "-n", str(NODE_ID)],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        assert sim.stdout is not None
        sim.stdout.readline()
        raw = can.Bus(interface="remote", channel=url)
        network = canopen.Network(can.Bus(interface="remote", channel=url))
        network.NOTIFIER_CYCLE = 0.1
        network.connect()
        prepare(network)
        cycles = REALTIME_CYCLES // 3
        share = realtime_share(raw, raw, cycles)
        print(
            f"\nreal time, across processes over python-can-remote, 1 kHz SYNC: "
            f"{100 * share:.2f} % of {cycles} cycles answered in time"
        )
    finally:
        if network is not None:
            network.disconnect()
        if raw is not None:
            raw.shutdown()
        if sim is not None:
            stop(sim)
        stop(server)


def _cycle_cost_s(plant_path: str, periods: int, fused: bool, cycles: int = 2000) -> float:
    """CPU seconds a SYNC of the enabled firmware costs (speed loop at 2 rad/s)."""
    fw = Firmware(load_plant(plant_path))
    fw.set_operation(1)
    fw.target_velocity_rad_s = 2.0
    start = time.process_time()
    for _ in range(cycles):
        fw.begin_cycle()
        if fused:
            fw.finish_cycle(periods)
        else:  # the period-by-period path finish_cycle takes without the fused loop
            fw._apply()
            for _ in range(periods - 1):
                fw._control()
                fw._apply()
    return (time.process_time() - start) / cycles


@pytest.mark.parametrize(
    ("plant_path", "periods"),
    [("tests/vm/belt-1ms.toml", 6), ("drivers/virtual/plants/belt.toml", 32)],
    ids=["belt-1ms-6ms-sync", "belt-4ms-sync"],
)
def test_firmware_cycle_cost(plant_path: str, periods: int) -> None:
    # The best of 7 each, alternated: a loaded machine's noise is all on the slow side.
    general = min(_cycle_cost_s(plant_path, periods, fused=False) for _ in range(7))
    fused = min(_cycle_cost_s(plant_path, periods, fused=True) for _ in range(7))
    print(
        f"\nfirmware, {plant_path}, {periods} control periods a SYNC: {fused * 1e6:.0f} us "
        f"CPU a SYNC fused, {general * 1e6:.0f} us period by period ({general / fused:.2f}x)"
    )
    assert fused < general
