"""Several virtual nodes on one bus connection (``servotune sim --node 1,2,3``).

Each :class:`~drivers.virtual.node.VirtualDrive` runs its own canopen network and
so its own reader of the bus. Over python-can-remote, one connection per node
means every frame is received and decoded once per node in one Python process,
which at a 1 kHz SYNC falls behind; the hub reads the bus once and hands every
frame to each node's :class:`HubTap`, and the taps send through the one bus.
A frame one node sends is not handed to the other nodes (virtual drives never
listen to each other).
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Any

import can

#: Receive timeout of the hub's reader, s (bounds how long stopping takes).
READ_TIMEOUT_S = 0.05


class HubTap(can.BusABC):
    """One node's view of the hub's bus: every received frame, sends go to the bus."""

    def __init__(self, hub: BusHub) -> None:
        self._hub = hub
        self._queue: queue.SimpleQueue[can.Message | Exception] = queue.SimpleQueue()
        self.channel_info = f"{hub.bus.channel_info} (shared)"
        super().__init__(channel=str(hub.bus.channel_info))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            item = self._queue.get(timeout=timeout)
        except queue.Empty:
            return None, False
        if isinstance(item, Exception):
            raise can.CanOperationError(f"the shared bus failed: {item}") from item
        return item, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._hub.send(msg, timeout)

    def put(self, item: can.Message | Exception) -> None:
        """Hand a received frame (or the reader's failure) to this node."""
        self._queue.put(item)


class BusHub:
    """Reads one open bus in a thread and hands each frame to every tap.

    Parameters
    ----------
    bus : can.BusABC
        The bus (owned by the caller: :meth:`stop` does not shut it down).
    """

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self._taps: list[HubTap] = []
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def tap(self) -> HubTap:
        """A new node's bus (add every tap before :meth:`start`)."""
        tap = HubTap(self)
        self._taps.append(tap)
        return tap

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send on the bus (one sender at a time: a websocket is not thread safe)."""
        with self._send_lock:
            self.bus.send(msg, timeout)

    def start(self) -> BusHub:
        """Start reading the bus."""
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._read, name="virtual-bus-hub", daemon=True)
            self._thread.start()
        return self

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=READ_TIMEOUT_S)
            except Exception as exc:  # the bus itself is gone: every node must know
                for tap in self._taps:
                    tap.put(exc)
                time.sleep(READ_TIMEOUT_S)  # it fails again at once: do not spin
                continue
            if msg is not None:
                for tap in self._taps:
                    tap.put(msg)

    def stop(self) -> None:
        """Stop reading (the bus stays open)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None

    def __enter__(self) -> BusHub:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()
