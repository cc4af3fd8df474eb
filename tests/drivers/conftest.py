"""Shared helpers: a frame recorder and a virtual drive on a bus the test owns."""

from __future__ import annotations

import contextlib
import threading
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest

from drivers.cia402 import Drive, connect_drive
from drivers.virtual.node import VirtualDrive


class Recorder(can.Listener):
    """Keeps every frame handed to it (sent ones have ``is_rx`` False)."""

    def __init__(self) -> None:
        self.frames: list[can.Message] = []
        self._lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            self.frames.append(msg)

    def sent(self, can_id: int) -> list[can.Message]:
        with self._lock:
            return [m for m in self.frames if not m.is_rx and m.arbitration_id == can_id]

    def received(self, can_id: int) -> list[can.Message]:
        with self._lock:
            return [m for m in self.frames if m.is_rx and m.arbitration_id == can_id]


@pytest.fixture
def recorder() -> Recorder:
    return Recorder()


def drop_frames(bus: can.BusABC, keep: Callable[[can.Message], bool]) -> None:
    """Make ``bus`` lose every received frame for which ``keep(msg)`` is False."""
    original = bus.recv

    def recv(timeout: float | None = None) -> can.Message | None:
        msg = original(timeout)
        while msg is not None and not keep(msg):
            msg = original(0.0)
        return msg

    bus.recv = recv  # type: ignore[method-assign]


@contextlib.contextmanager
def owned_sim(
    tmp_path: Path,
    *,
    node: int = 1,
    host_recv_filter: Callable[[can.Message], bool] | None = None,
    listeners: tuple[can.Listener, ...] = (),
    own_echo: bool = False,
) -> Iterator[tuple[Drive, VirtualDrive]]:
    """A virtual drive and a host drive link on a private channel the test controls.

    ``host_recv_filter(msg)`` returning False drops that frame before the host sees it.
    ``own_echo``: the host's bus returns its own frames, as SocketCAN's and
    python-can-remote's do (the host then tells the directions apart itself).
    """
    channel = f"test-{uuid.uuid4().hex}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    host_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=own_echo)
    if host_recv_filter is not None:
        drop_frames(host_bus, host_recv_filter)
    virtual = VirtualDrive(node_bus, node_id=node, state_file=tmp_path / "state.json")
    virtual.start()
    try:
        with connect_drive(
            host_bus,
            node=node,
            profile="virtual",
            lockstep=True,
            listeners=listeners,
            own_echo=own_echo,
        ) as drive:
            yield drive, virtual
    finally:
        virtual.stop()
        host_bus.shutdown()
        node_bus.shutdown()
