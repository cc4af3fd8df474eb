"""Drive-link performance: SDO reads/s, lockstep cycles/s, fastest clean SYNC rate.

Run: ``pytest tests/benchmarks/bench_drivelink.py -o python_files='bench_*.py' -s``
(prints its figures; about 40 s on 2 cores).
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest

from drivers.cia402 import open_drive
from drivers.errors import DriveError
from tests.processes import free_port, start_remote_server, start_sim, stop

NODE = 1
SDO_READS = 2000
LOCKSTEP_CYCLES = 10000
FIXED_DURATION_S = 2.0
#: SYNC periods tried over the remote bus, slowest first (multiples of the 125 us control period).
FIXED_PERIODS_S = (4e-3, 2e-3, 1e-3, 5e-4, 2.5e-4, 1.25e-4)
CLEAN_LOST_FRACTION = 0.001


@pytest.fixture(scope="module")
def remote_url() -> Iterator[str]:
    port = free_port()
    server = start_remote_server(port)
    node = None
    try:
        node = start_sim(f"ws://127.0.0.1:{port}/", NODE)
        yield f"ws://127.0.0.1:{port}/"
    finally:
        stop(node)
        stop(server)


def _sdo_rate(drive_kwargs: dict[str, object]) -> float:
    with open_drive(node=NODE, profile="virtual", **drive_kwargs) as drive:  # type: ignore[arg-type]
        drive.read("speed_kp")
        start = time.perf_counter()
        for _ in range(SDO_READS):
            drive.read("speed_kp")
        return SDO_READS / (time.perf_counter() - start)


def test_sdo_reads_per_second(remote_url: str) -> None:
    in_process = _sdo_rate({"sim": True})
    remote = _sdo_rate({"interface": "remote", "channel": remote_url})
    print(f"\nSDO reads/s: {in_process:.0f} in-process virtual bus, {remote:.0f} over remote")
    assert in_process > 100 and remote > 100


def test_lockstep_cycles_per_second() -> None:
    offset = np.random.default_rng(0).normal(0.0, 0.2, LOCKSTEP_CYCLES)
    with open_drive(sim=True, node=NODE) as drive, drive.experiment("velocity") as ex:
        start = time.perf_counter()
        cap = ex.run(target_velocity_rad_s=2.0, torque_offset_nm=offset)
        rate = LOCKSTEP_CYCLES / (time.perf_counter() - start)
    print(f"\nlockstep: {rate:.0f} cycles/s ({LOCKSTEP_CYCLES} cycles, {cap.lost_count} lost)")
    assert cap.lost_count == 0


def test_highest_fixed_sync_rate_over_remote(remote_url: str) -> None:
    results: list[tuple[float, float]] = []
    with open_drive(interface="remote", channel=remote_url, node=NODE, profile="virtual") as drive:
        for period_s in FIXED_PERIODS_S:
            drive.write("cycle_period_s", period_s)
            n_cycles = round(FIXED_DURATION_S / period_s)
            try:
                with drive.experiment("velocity", max_lost_fraction=1.0) as ex:
                    cap = ex.run(target_velocity_rad_s=2.0, n_cycles=n_cycles)
            except DriveError as exc:  # the node fell so far behind that it stopped answering
                print(f"\nSYNC {1 / period_s:6.0f} Hz: failed ({exc})", end="")
                break
            results.append((period_s, cap.lost_fraction))
            print(
                f"\nSYNC {1 / period_s:6.0f} Hz: {cap.lost_count:5d} of {len(cap)} lost "
                f"({100 * cap.lost_fraction:.2f}%)",
                end="",
            )
            if cap.lost_fraction >= CLEAN_LOST_FRACTION:
                break
    clean = [p for p, lost in results if lost < CLEAN_LOST_FRACTION]
    best = f"{1 / min(clean):.0f} Hz" if clean else f"below {1 / FIXED_PERIODS_S[0]:.0f} Hz"
    print(
        f"\nhighest fixed SYNC rate with < {100 * CLEAN_LOST_FRACTION:g}% lost over remote: {best}"
    )
    assert results
