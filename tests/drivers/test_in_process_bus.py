"""The --sim link: frames are real python-can Messages, handled in the sender's thread."""

from __future__ import annotations

import itertools
import threading

import can
import canopen
import pytest

from drivers.bus import InProcessBus
from drivers.cia402 import open_drive
from drivers.virtual.node import EDS_PATH, VirtualDrive

from .conftest import Recorder

NODE = 4


class _Threads(can.Listener):
    """Notes which thread each received frame was handed over in."""

    def __init__(self) -> None:
        self.seen: list[tuple[int, int]] = []
        self.frames: list[can.Message] = []

    def on_message_received(self, msg: can.Message) -> None:
        self.seen.append((msg.arbitration_id, threading.get_ident()))
        self.frames.append(msg)


def test_the_drive_answers_an_sdo_in_the_senders_thread() -> None:
    node_bus, host_bus = InProcessBus.pair("t")
    drive = VirtualDrive(node_bus, NODE).start()
    threads = _Threads()
    network = canopen.Network(host_bus)
    network.listeners.append(threads)  # type: ignore[arg-type]
    network.connect()
    assert network.notifier is not None
    host_bus.attach(network.notifier)
    try:
        node = network.add_node(NODE, str(EDS_PATH))
        assert node.sdo[0x1000].raw & 0xFFFF == 402  # device type: a CiA 402 drive
        answers = [t for can_id, t in threads.seen if can_id == 0x580 + NODE]
        assert answers and set(answers) == {threading.get_ident()}
    finally:
        network.disconnect()
        drive.stop()
        host_bus.shutdown()
        node_bus.shutdown()


def test_a_lockstep_experiment_records_frames_in_bus_order(recorder: Recorder) -> None:
    with open_drive(sim=True, node=NODE, listeners=[recorder]) as drive:
        assert type(drive.network.bus) is InProcessBus
        with drive.experiment("velocity") as ex:
            cap = ex.run(target_velocity_rad_s=1.0, n_cycles=200)
    assert cap.lost_count == 0
    frames = recorder.frames
    assert all(isinstance(f, can.Message) for f in frames)
    stamps = [f.timestamp for f in frames]
    assert stamps == sorted(stamps)  # the host's frame is recorded before the answer to it
    syncs = [i for i, f in enumerate(frames) if f.arbitration_id == 0x80 and not f.is_rx]
    assert len(syncs) >= 200
    tpdo1 = 0x180 + NODE
    # Every SYNC of the experiment is followed by the drive's TPDO 1 before the next SYNC.
    answered = [
        any(f.arbitration_id == tpdo1 and f.is_rx for f in frames[a + 1 : b])
        for a, b in itertools.pairwise(syncs)
    ]
    assert sum(answered) >= 199


def test_a_shut_end_refuses_to_send_and_a_lone_end_goes_unheard() -> None:
    first, second = InProcessBus.pair("t")
    heard: list[can.Message] = []
    first._receivers = [heard.append]  # what attach() gives: the notifier's listeners
    msg = can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False)
    second.send(msg)
    assert [(m.arbitration_id, bytes(m.data), m.is_rx) for m in heard] == [(0x123, b"\x01", True)]
    assert heard[0] is not msg  # a copy, as a bus delivers
    first.shutdown()
    second.send(msg)  # nobody listens any more: the frame is lost, as on a real bus
    assert len(heard) == 1
    with pytest.raises(can.CanOperationError):
        first.send(msg)
    second.shutdown()


def _fields(m: can.Message) -> tuple[object, ...]:
    return (
        m.arbitration_id,
        m.is_extended_id,
        m.is_remote_frame,
        m.is_error_frame,
        m.is_fd,
        m.bitrate_switch,
        m.error_state_indicator,
        m.dlc,
        bytes(m.data),
        m.channel,
        m.is_rx,
    )


@pytest.mark.parametrize(
    ("can_id", "data"), [(0x201, b"\x01\x02\x03\x04"), (0x80, b""), (0x1234, b"\xff")]
)
def test_send_data_delivers_and_taps_what_canopen_would_send(can_id: int, data: bytes) -> None:
    # The lockstep's path (setpoints, SYNC, TPDOs) must put the same frames on the link
    # and in the run file as canopen's send_message(can_id, data) through send().
    first, second = InProcessBus.pair("t")
    heard: list[can.Message] = []
    first._receivers = [heard.append]
    tap = _Threads()  # any listener: the frames it is handed are what the run file records
    second.tap([tap])
    canopen_msg = can.Message(is_extended_id=can_id > 0x7FF, arbitration_id=can_id, data=data)
    second.send(canopen_msg)
    second.send_data(can_id, data)
    tapped = tap.frames
    assert len(heard) == len(tapped) == 2
    assert _fields(heard[1]) == _fields(heard[0])
    assert heard[1].is_rx and not tapped[1].is_rx
    assert _fields(tapped[1]) == _fields(tapped[0])
    first.shutdown()
    with pytest.raises(can.CanOperationError):
        first.send_data(can_id, data)
    second.shutdown()
