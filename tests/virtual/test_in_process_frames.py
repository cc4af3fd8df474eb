"""What the --sim link hands to each side is the frame that was sent, field for field."""

from __future__ import annotations

import can
import pytest

from drivers.bus import InProcessBus

FRAMES = [
    can.Message(
        arbitration_id=0x181, data=b"\x01\x02\x03\x04\x05\x06\x07\x08", is_extended_id=False
    ),
    can.Message(arbitration_id=0x80, data=b"", is_extended_id=False),
    can.Message(arbitration_id=0x601, is_remote_frame=True, dlc=8, is_extended_id=False),
    can.Message(arbitration_id=0x1ABCDEF, data=b"\xff", is_extended_id=True),
    can.Message(arbitration_id=0x0, is_error_frame=True, data=b"\x00" * 8, is_extended_id=False),
]


@pytest.mark.parametrize("sent", FRAMES, ids=lambda m: f"0x{m.arbitration_id:X}")
def test_both_directions_get_the_sent_frame(sent: can.Message) -> None:
    first, second = InProcessBus.pair("frames")
    heard: list[can.Message] = []
    tapped: list[can.Message] = []
    second._receivers = [heard.append]
    first.tap([_Collect(tapped)])
    try:
        first.send(sent)
    finally:
        first.shutdown()
        second.shutdown()
    (rx,), (tx,) = heard, tapped
    for frame, is_rx in ((rx, True), (tx, False)):
        assert frame is not sent
        assert frame.is_rx is is_rx
        assert frame.channel == "frames"
        assert frame.timestamp > 0.0
        assert frame.equals(sent, timestamp_delta=None, check_channel=False, check_direction=False)
        assert isinstance(frame.data, bytearray)
        assert (frame.is_fd, frame.bitrate_switch, frame.error_state_indicator) == (
            False,
            False,
            False,
        )
    assert rx.timestamp == tx.timestamp
    assert rx.data is not tx.data


def test_a_received_frame_keeps_its_bytes_when_the_sender_reuses_its_buffer() -> None:
    first, second = InProcessBus.pair("frames")
    heard: list[can.Message] = []
    second._receivers = [heard.append]
    msg = can.Message(arbitration_id=0x201, data=bytearray(b"\x10\x20"), is_extended_id=False)
    try:
        first.send(msg)
        msg.data[0] = 0x99
        first.send(msg)
    finally:
        first.shutdown()
        second.shutdown()
    assert [bytes(m.data) for m in heard] == [b"\x10\x20", b"\x99\x20"]


class _Collect(can.Listener):
    def __init__(self, into: list[can.Message]) -> None:
        self._into = into

    def on_message_received(self, msg: can.Message) -> None:
        self._into.append(msg)
