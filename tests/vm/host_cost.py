"""CPU time a received frame costs the host on vcan0, in the VM (not a pytest module).

    tests/vm/run-vcan.sh python tests/vm/host_cost.py [FRAMES]

A burst of FRAMES frames (SYNC and TPDO-like data frames) is queued in the host's
socket while it does not read, then read as fast as it can: by python-can's
SocketCAN bus alone, by servotune's (drivers/interfaces/socketcan.py) alone, and
by each with what a run does with each frame (the host's listeners as
``drivers.cia402.connect`` sets them up: canopen's dispatch to a subscriber, the
directions, the bus-off watch, the run file's record). The CPU time per frame
against the bus's frame rate (tests/vm/vcan-e2e.sh: 7 frames a SYNC every 6 ms,
1.2 per ms) says whether the host keeps up.
"""

from __future__ import annotations

import sys
import tempfile
import threading
import time

import can

from drivers.bus import grow_receive_buffer
from drivers.cia402.connect import _build_network, _BusOffWatch
from drivers.interfaces.socketcan import SocketcanBus
from tuner.archive import RunWriter
from tuner.commissioning.run import FrameBuffer

CHANNEL = "vcan0"
COB_IDS = (0x080, 0x181, 0x281, 0x381, 0x481, 0x201, 0x301)


def _burst(n: int) -> None:
    with can.Bus(interface="socketcan", channel=CHANNEL) as tx:
        for i in range(n):
            cob = COB_IDS[i % len(COB_IDS)]
            data = b"" if cob == 0x080 else (i & 0xFFFFFFFF).to_bytes(8, "little")
            while True:
                try:
                    tx.send(can.Message(arbitration_id=cob, is_extended_id=False, data=data))
                    break
                except can.CanOperationError:
                    time.sleep(0.001)  # the interface's queue is full: let it drain


def _open(kind: str) -> can.BusABC:
    if kind == "python-can":
        bus: can.BusABC = can.Bus(interface="socketcan", channel=CHANNEL, receive_own_messages=True)
    else:
        bus = SocketcanBus(channel=CHANNEL, receive_own_messages=True)
    grow_receive_buffer(bus)
    return bus


def _read_all(bus: can.BusABC, n: int) -> float:
    start = time.thread_time()
    got = 0
    while got < n:
        if bus.recv(1.0) is None:
            break
        got += 1
    return (time.thread_time() - start) / max(got, 1)


def _with_run(kind: str, n: int, archive: str) -> float:
    bus = _open(kind)
    _burst(n)
    run = RunWriter.create(archive, "cost", 1, [])
    frames = FrameBuffer()
    network = _build_network(bus, [frames], 1, True, _BusOffWatch())
    frames.attach(run)
    seen = [0]
    done = threading.Event()
    spent = [0.0]
    first = [0.0]

    def on_frame(can_id: int, data: bytearray, timestamp: float) -> None:
        if seen[0] == 0:
            first[0] = time.thread_time()
        seen[0] += 1
        if seen[0] >= n:
            spent[0] = time.thread_time() - first[0]
            done.set()

    for cob in COB_IDS:
        network.subscribe(cob, on_frame)
    network.connect()
    done.wait(300)
    network.disconnect()
    run.close()
    return spent[0] / max(seen[0] - 1, 1)


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 20000
    for kind in ("python-can", "servotune"):
        bus = _open(kind)
        _burst(n)
        per = _read_all(bus, n)
        bus.shutdown()
        print(f"{kind} bus, recv() alone: {per * 1e6:.0f} us CPU a frame", flush=True)
    for kind in ("python-can", "servotune"):
        with tempfile.TemporaryDirectory() as archive:
            per = _with_run(kind, n, archive)
        print(
            f"{kind} bus + the host's listeners and run file: {per * 1e6:.0f} us CPU a frame "
            f"(vcan-e2e's bus: 7 frames every 6 ms, {6e3 / 7:.0f} us a frame)",
            flush=True,
        )


if __name__ == "__main__":
    main()
