"""CPU time a SYNC costs the virtual drive on vcan0, in the VM (not a pytest module).

    tests/vm/run-vcan.sh python tests/vm/drive_cost.py [PLANT]

The drive alone on vcan0, operational and enabled at a speed setpoint, SYNC from
can-utils' ``cangen`` (C, every 10 ms) for 15 s per plant-step count: the SYNCs it
handled, its process CPU time per SYNC and the part of it in the SYNC handler. The
fixed part (receiving, two TPDOs) against the plant steps decides how short a SYNC
period the emulated drive keeps (tests/vm/vcan-e2e.sh).
"""

from __future__ import annotations

import subprocess
import sys
import time

from drivers.bus import open_bus
from drivers.virtual.node import VirtualDrive
from drivers.virtual.plant import load_plant

SYNC_GAP_MS = 10
WINDOW_S = 15.0


def main() -> None:
    plant = load_plant(sys.argv[1] if len(sys.argv) > 1 else "tests/vm/belt-slow-drive.toml")
    bus = open_bus("socketcan", "vcan0", None)
    drive = VirtualDrive(bus, 1, plant=plant).start()
    drive.local.nmt._state = 5  # operational: the TPDOs go out as with a host
    for word in (0x06, 0x07, 0x0F):
        drive._controlword(word)
    drive.fw.target_velocity_rad_s = 2.0
    in_handler_s = [0.0]
    handler = drive._on_sync

    def timed() -> None:
        start = time.thread_time()
        handler()
        in_handler_s[0] += time.thread_time() - start

    drive._on_sync = timed  # type: ignore[method-assign]
    for periods in (1, 4, 10):
        drive._cycle_periods = periods
        gen = subprocess.Popen(["cangen", "vcan0", "-I", "080", "-L", "0", "-g", str(SYNC_GAP_MS)])
        time.sleep(2.0)
        n0, cpu0, h0, t0 = drive.sync_count, time.process_time(), in_handler_s[0], time.monotonic()
        time.sleep(WINDOW_S)
        n1, cpu1, h1, t1 = drive.sync_count, time.process_time(), in_handler_s[0], time.monotonic()
        gen.terminate()
        gen.wait()
        time.sleep(3.0)  # the backlog worked off before the next count
        n = max(1, n1 - n0)
        print(
            f"{periods} plant steps a SYNC: {n} SYNCs handled in {t1 - t0:.1f} s "
            f"(sent: {1000 // SYNC_GAP_MS}/s); CPU {(cpu1 - cpu0) / n * 1e3:.2f} ms a SYNC, "
            f"{(h1 - h0) / n * 1e3:.2f} ms of it in the SYNC handler",
            flush=True,
        )
    drive.stop()
    bus.shutdown()


if __name__ == "__main__":
    main()
