"""Host and virtual drive in two processes over python-can-remote on 127.0.0.1.

The node runs in ``servotune sim``; the host is this test (and, for the
interrupt tests, a subprocess). Timing is real: a fixed 1 ms SYNC period.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from drivers.cia402 import SafetyLimits, connect_drive, experiment, open_drive
from drivers.errors import ExperimentError
from tests.processes import free_port, start_remote_server, start_sim, stop

from .conftest import Recorder, drop_frames

NODE = 2


@pytest.fixture(scope="module")
def remote_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A can_remote server and ``servotune sim`` on it; yields the channel URL."""
    port = free_port()
    server = start_remote_server(port)
    node = None
    try:
        url = f"ws://127.0.0.1:{port}/"
        state = tmp_path_factory.mktemp("remote") / "drive.json"
        node = start_sim(url, NODE, state)
        yield url
    finally:
        stop(node)
        stop(server)


def test_connect_and_parameter_access(remote_url: str) -> None:
    recorder = Recorder()
    with open_drive(
        interface="remote", channel=remote_url, node=NODE, profile="virtual", listeners=[recorder]
    ) as drive:
        assert drive.identity.device_type & 0xFFFF == 402
        assert drive.cia402_state in ("SWITCH ON DISABLED", "FAULT")
        before = drive.read("speed_ki")
        drive.write("speed_ki", 7.5)
        assert drive.read("speed_ki") == pytest.approx(7.5)
        drive.write("speed_ki", before)
        assert drive.channel_label == f"remote channel {remote_url}"
    # The server echoes the host's frames: the archive still gets each once, with its direction.
    requests, responses = recorder.sent(0x600 + NODE), recorder.received(0x580 + NODE)
    assert requests and len(requests) == len(responses)
    assert not recorder.received(0x600 + NODE) and recorder.sent(0x77F)


class _SlowHost(can.Listener):
    """Takes ``sleep_s`` over each of the first ``frames`` frames it is given once armed:
    a host too slow for the bus for a while (as the emulated one of tests/vm)."""

    def __init__(self, frames: int, sleep_s: float) -> None:
        self.left = 0
        self.frames, self.sleep_s = frames, sleep_s

    def arm(self) -> None:
        self.left = self.frames

    def on_message_received(self, msg: can.Message) -> None:
        if self.left > 0:
            self.left -= 1
            time.sleep(self.sleep_s)


def test_a_host_that_falls_behind_the_bus_stops_the_run(
    remote_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Its safety checks would be as late as its reading: the run stops with the advice, and
    # the stop (its SDO answers behind the unread frames) still ends with the drive disabled.
    monkeypatch.setattr(experiment, "HOST_BEHIND_S", 0.2)
    slow = _SlowHost(frames=300, sleep_s=0.002)
    bus = can.Bus(interface="remote", channel=remote_url, receive_own_messages=True)
    try:
        with connect_drive(
            bus,
            node=NODE,
            profile="virtual",
            request_heartbeat=False,
            own_echo=True,
            listeners=[slow],
        ) as drive:
            if drive.cia402_state == "FAULT":
                drive.fault_reset()
            with (
                pytest.raises(ExperimentError, match=r"cannot keep up with a SYNC every 1 ms"),
                drive.experiment("velocity", max_lost_fraction=0.5) as ex,
            ):
                slow.arm()
                ex.run(target_velocity_rad_s=1.0, n_cycles=5000)
            assert drive.cia402_state == "SWITCH ON DISABLED"
    finally:
        bus.shutdown()


@pytest.mark.parametrize("own_echo", [True, False], ids=["sync-echo", "tpdo-timing"])
def test_fixed_period_experiment_reports_lost_cycles(remote_url: str, own_echo: bool) -> None:
    dropped: list[int] = []
    statusword_cob = 0x180 + NODE

    def keep(msg: can.Message) -> bool:
        # Every 100th cycle's first TPDO is lost on the host side.
        if msg.arbitration_id == statusword_cob:
            dropped.append(1)
            return len(dropped) % 100 != 50
        return True

    bus = can.Bus(interface="remote", channel=remote_url, receive_own_messages=own_echo)
    drop_frames(bus, keep)
    offset = np.random.default_rng(3).normal(0.0, 0.2, 1000)
    try:
        with connect_drive(
            bus, node=NODE, profile="virtual", request_heartbeat=False, own_echo=own_echo
        ) as drive:
            if drive.cia402_state == "FAULT":
                drive.fault_reset()
            with drive.experiment(
                "velocity", SafetyLimits(torque_nm=0.57), max_lost_fraction=0.2
            ) as ex:
                cap = ex.run(target_velocity_rad_s=3.0, torque_offset_nm=offset)
            with (
                pytest.raises(
                    ExperimentError, match=r"at least \d+ of 300 cycles lost .*limit 0.1%"
                ),
                drive.experiment("velocity", max_lost_fraction=0.001) as ex,
            ):
                ex.run(target_velocity_rad_s=3.0, n_cycles=300)
            assert drive.cia402_state == "SWITCH ON DISABLED"
    finally:
        bus.shutdown()
    assert len(cap) == 1000 and cap.inputs_echoed
    if own_echo:  # SYNCs counted: exactly the dropped cycles are lost
        assert cap.lost_count == 10
        assert list(np.flatnonzero(cap.lost) % 100) == [49] * 10
    else:  # estimated from TPDO timing: a late SYNC counts as lost too
        assert 10 <= cap.lost_count < 200
    assert np.all(np.isnan(cap.speed_rad_s[cap.lost]))
    ok = ~cap.lost
    assert not np.any(np.isnan(cap.speed_rad_s[ok]))
    # The applied offsets are the drive's echo: what the host sent, clamped to the
    # experiment's 0.57 N m (10 % of rated torque) and quantised to 1 per mille.
    quantum = 5.7e-3
    sent = np.round(np.clip(offset, -0.57, 0.57) / quantum) * quantum
    applied = cap.torque_offset_nm[ok]
    assert np.all(np.min(np.abs(applied[:, None] - sent[None, :]), axis=1) < 1e-6)
    assert np.mean(cap.speed_rad_s[ok][500:]) == pytest.approx(3.0, abs=0.3)


HOST_SCRIPT = textwrap.dedent(
    """
    import sys
    from drivers.cia402 import open_drive

    shown = []
    def progress(done, total):
        if done > 200 and not shown:
            shown.append(done)
            print("running", flush=True)

    with open_drive(interface="remote", channel=sys.argv[1], node=int(sys.argv[2]),
                    profile="virtual") as drive:
        if drive.cia402_state == "FAULT":
            drive.fault_reset()
        with drive.experiment("velocity") as ex:
            ex.run(target_velocity_rad_s=5.0, n_cycles=60000, progress=progress)
    """
)


def _start_host(url: str, tmp_path: Path) -> subprocess.Popen[str]:
    script = tmp_path / "host.py"
    script.write_text(HOST_SCRIPT)
    host = subprocess.Popen(
        [sys.executable, str(script), url, str(NODE)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert host.stdout is not None
    assert host.stdout.readline().strip() == "running", host.stderr.read() if host.stderr else ""
    return host


def test_sigint_to_the_host_mid_experiment_leaves_the_drive_disabled(
    remote_url: str, tmp_path: Path
) -> None:
    host = _start_host(remote_url, tmp_path)
    host.send_signal(signal.SIGINT)
    _, err = host.communicate(timeout=10)
    assert "KeyboardInterrupt" in err
    with open_drive(interface="remote", channel=remote_url, node=NODE, profile="virtual") as drive:
        assert drive.cia402_state == "SWITCH ON DISABLED"
        assert abs(drive.read("speed_rad_s")) < 2.5  # quick stop braked from 5 rad/s


def test_a_killed_host_makes_the_drive_disable_itself(remote_url: str, tmp_path: Path) -> None:
    host = _start_host(remote_url, tmp_path)
    host.kill()  # no clean-up at all: only the drive's heartbeat consumer can act
    host.wait(5)
    time.sleep(1.0)
    with open_drive(interface="remote", channel=remote_url, node=NODE, profile="virtual") as drive:
        assert drive.cia402_state == "FAULT"
        assert drive.fault_text().startswith("0x8130")
        drive.fault_reset()
