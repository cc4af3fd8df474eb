"""Open a python-can bus from the shared options, python-can's configuration filling gaps."""

from __future__ import annotations

import contextlib
import json
import logging
import shutil
import socket
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import can

from drivers.errors import BusError

logger = logging.getLogger(__name__)

_new_message = can.Message.__new__

NO_BUS_MESSAGE = (
    "no CAN bus given: pass --interface and --channel (or set CAN_INTERFACE/CAN_CHANNEL "
    "or ~/.canrc), or use --sim for the virtual drive"
)


def resolve_bus_config(
    interface: str | None, channel: str | None, bitrate: int | None
) -> dict[str, Any]:
    """Merge the given values with python-can's configuration (env, ~/.canrc).

    Raises
    ------
    BusError
        Nothing configured, or an interface python-can does not know.
    """
    given: dict[str, Any] = {}
    if interface:
        given["interface"] = interface
    if channel:
        given["channel"] = channel
    if bitrate:
        given["bitrate"] = bitrate
    try:
        config = dict(can.util.load_config(config=given))
    except (can.CanInterfaceNotImplementedError, ValueError) as exc:
        if not interface:
            raise BusError(NO_BUS_MESSAGE) from None
        raise BusError(f"cannot use CAN interface {interface!r}: {exc}") from None
    if not config.get("interface"):
        raise BusError(NO_BUS_MESSAGE)
    if config.get("channel") is None and config["interface"] not in ("virtual",):
        raise BusError(
            f"no CAN channel for interface {config['interface']!r}: pass --channel "
            "(e.g. vcan0, PCAN_USBBUS1, ws://127.0.0.1:54701/)"
        )
    return config


#: Receive buffer asked for on a SocketCAN socket, bytes: the kernel's default
#: (rmem_default, about 200 kB, some 300 frames) overflows within a fraction of a
#: second when Python is busy, and the lost frames are lost cycles.
SOCKETCAN_RCVBUF_BYTES = 8 * 1024 * 1024
#: SO_RCVBUFFORCE (asm-generic/socket.h): past net.core.rmem_max, for root.
SO_RCVBUFFORCE = 33

#: ``flags`` bit of a network interface that is up (linux/if.h).
IFF_UP = 0x1
SYSFS_NET = Path("/sys/class/net")


def socketcan_link(channel: str) -> tuple[int | None, str | None]:
    """Bit rate (bit/s) and controller state of a SocketCAN interface, from iproute2.

    ``(None, None)`` for a virtual interface (vcan has neither) or when ``ip``
    cannot tell (not installed).
    """
    ip = shutil.which("ip") or next(
        (p for p in ("/usr/sbin/ip", "/sbin/ip") if Path(p).exists()), None
    )
    if ip is None:
        return None, None
    try:
        out = subprocess.run(
            [ip, "-details", "-json", "link", "show", "dev", channel],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout
        return parse_ip_link(out)
    except (OSError, subprocess.SubprocessError, ValueError):
        return None, None


def parse_ip_link(ip_json: str) -> tuple[int | None, str | None]:
    """Bit rate (bit/s) and state (``ERROR-ACTIVE``, ``BUS-OFF``, ...) in ``ip -details
    -json link show`` output; ``None`` for what a (virtual) interface does not have.

    Raises
    ------
    ValueError
        Not the JSON ``ip`` prints.
    """
    links = json.loads(ip_json)
    if not isinstance(links, list) or not links or not isinstance(links[0], dict):
        raise ValueError("no link in ip's output")
    info = links[0].get("linkinfo", {})
    if info.get("info_kind") != "can":
        return None, None
    data = info.get("info_data", {})
    rate = data.get("bittiming", {}).get("bitrate")
    state = data.get("state")
    return (int(rate) if rate else None), (str(state) if state else None)


def check_socketcan(channel: str, bitrate: int | None, sysfs: Path = SYSFS_NET) -> None:
    """Refuse a SocketCAN interface that cannot work as asked.

    python-can opens a socket on an interface that is down (every send then fails
    with "Network is down") and ignores ``bitrate`` on SocketCAN, which is set
    outside python-can with iproute2: say so before any frame is sent.

    Raises
    ------
    BusError
        No such interface, not a CAN interface, down, bus-off, or at another bit rate.
    """
    dev = sysfs / channel
    if not dev.exists():
        raise BusError(
            f"no SocketCAN interface {channel!r} (ip link shows the interfaces; a virtual "
            f"one: ip link add dev {channel} type vcan && ip link set {channel} up)"
        )
    try:
        # ARPHRD_CAN (linux/if_arp.h)
        if int((dev / "type").read_text()) != 280:
            raise BusError(f"network interface {channel!r} is not a CAN interface")
        up = int((dev / "flags").read_text(), 16) & IFF_UP
    except (OSError, ValueError):
        return  # sysfs unreadable: leave it to the socket
    set_hint = f"ip link set {channel} up"
    if bitrate:
        set_hint = f"ip link set {channel} type can bitrate {bitrate} && {set_hint}"
    if not up:
        raise BusError(f"SocketCAN interface {channel} is down: {set_hint}")
    actual, state = socketcan_link(channel)
    if state == "BUS-OFF":
        raise BusError(
            f"SocketCAN interface {channel} is bus-off (check wiring, termination and bit "
            f"rate; restart: ip link set {channel} type can restart)"
        )
    if bitrate and actual is not None and actual != bitrate:
        raise BusError(
            f"SocketCAN interface {channel} runs at {actual} bit/s, not {bitrate}: "
            f"the bit rate is set outside python-can (ip link set {channel} down && "
            f"{set_hint})"
        )


def describe(config: dict[str, Any]) -> str:
    """``interface=... channel=...`` for messages."""
    text = f"interface={config.get('interface')} channel={config.get('channel')}"
    if config.get("bitrate"):
        text += f" bitrate={config['bitrate']}"
    return text


def open_bus(
    interface: str | None, channel: str | None, bitrate: int | None, **extra: Any
) -> can.BusABC:
    """Open a CAN bus.

    Parameters
    ----------
    interface, channel : str or None
        python-can interface and channel; ``None`` defers to python-can's configuration.
    bitrate : int or None
        Bit rate in bit/s.
    **extra
        Further keyword arguments for :class:`can.Bus`.

    Raises
    ------
    BusError
        Nothing configured, an unknown interface, or the bus could not be opened
        (the message names what was tried).
    """
    config = resolve_bus_config(interface, channel, bitrate)
    config.update(extra)
    if config["interface"] == "socketcan":
        check_socketcan(str(config["channel"]), config.get("bitrate"))
    try:
        if config["interface"] == "socketcan":
            # python-can's bus, reading queued frames without a select() each
            from drivers.interfaces.socketcan import SocketcanBus

            bus: can.BusABC = SocketcanBus(**{k: v for k, v in config.items() if k != "interface"})
        else:
            bus = can.Bus(**config)
    except Exception as exc:  # interfaces raise anything from CanError to OSError
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise BusError(f"cannot open CAN bus ({describe(config)}): {reason}") from None
    if config["interface"] == "socketcan":
        grow_receive_buffer(bus)
    return bus


def grow_receive_buffer(bus: can.BusABC, size_bytes: int = SOCKETCAN_RCVBUF_BYTES) -> int:
    """Enlarge a SocketCAN bus's socket receive buffer; return the size the kernel granted.

    Root may go past ``net.core.rmem_max`` (SO_RCVBUFFORCE); others get at most that.
    A bus without a socket is left as it is (returns 0).
    """
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return 0
    for option in (SO_RCVBUFFORCE, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, size_bytes)
            break
        except OSError:
            continue  # not permitted: the capped option next
    return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))


def shutdown_quietly(bus: can.BusABC) -> None:
    """Shut a bus down; a bus whose connection is already gone is let go without noise.

    A failed ``shutdown()`` (a python-can-remote server that died) would be retried,
    and warned about, when the object is collected; mark it shut so it is not.
    """
    try:
        bus.shutdown()
    except Exception:  # whatever the interface raises: it is gone either way
        with contextlib.suppress(AttributeError):
            bus._is_shutdown = True  # python-can's own flag, checked in __del__


class InProcessBus(can.BusABC):
    """One end of a CAN link inside one process, delivering in the sender's thread.

    A frame sent on one end is handed, as a new :class:`can.Message` (``is_rx``
    true, stamped with the send time), to the receivers of the other end before
    ``send()`` returns: no queue, no notifier thread hand-off. A host and the
    virtual drive in one process (``--sim``) then run a SYNC cycle, the drive's
    TPDOs included, in the host's thread, which a notifier hand-off per frame made
    several times slower. Real and remote buses keep python-can's notifier.

    Make the two ends with :meth:`pair`; after ``canopen.Network.connect()`` give
    each end its network's notifier (:meth:`attach`) so that its receivers are the
    notifier's listeners. Deliveries on a pair are serialised by one re-entrant
    lock, as frames on a bus are: a receiver may send (an SDO server answering, a
    node's TPDOs on SYNC), and other threads (heartbeat producers) wait their turn.
    ``recv()`` never returns a frame (the notifier's thread just idles in it).
    """

    def __init__(self, channel: str = "in-process", **kwargs: Any) -> None:
        self.channel_info = f"in-process channel {channel}"
        self._channel_name = channel
        self._receivers: list[Any] = []
        self._taps: list[can.Listener] = []
        self._peer: InProcessBus | None = None
        self._lock: threading.RLock = threading.RLock()
        self._closed = threading.Event()
        super().__init__(channel=channel, **kwargs)

    @classmethod
    def pair(cls, channel: str = "in-process") -> tuple[InProcessBus, InProcessBus]:
        """Two connected ends (the node's and the host's) sharing one delivery lock."""
        first, second = cls(channel), cls(channel)
        first._peer, second._peer = second, first
        second._lock = first._lock
        return first, second

    def attach(self, notifier: can.Notifier) -> None:
        """Deliver the other end's frames to ``notifier``'s listeners (its live list)."""
        self._receivers = notifier.listeners

    def tap(self, listeners: list[can.Listener]) -> None:
        """Hand every frame sent on this end to ``listeners`` too (``is_rx`` false).

        Under the delivery lock and before the other end hears it, so that a record
        of both directions keeps bus order even with several sending threads.
        """
        self._taps = list(listeners)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Hand ``msg`` to the other end's receivers now, in this thread.

        Raises
        ------
        can.CanOperationError
            This end is shut down.
        """
        remote = msg.is_remote_frame
        data = b"" if remote else msg.data
        self._deliver(
            msg.arbitration_id, msg.is_extended_id, remote, msg.is_error_frame, msg.dlc, data
        )

    def send_data(self, can_id: int, data: bytes) -> None:
        """Send the data frame ``can_id`` / ``data``: what ``canopen.Network.send_message``
        sends through this end, without the :class:`can.Message` it builds to be copied.

        The lockstep's frames (setpoints, SYNC, the drive's TPDOs: six a cycle) take
        this path; canopen's send lock and notifier check have nothing to guard here
        (this end serialises deliveries itself, and no notifier thread receives).

        Raises
        ------
        can.CanOperationError
            This end is shut down.
        """
        self._deliver(can_id, can_id > 0x7FF, False, False, len(data), data)

    def _deliver(
        self, can_id: int, extended: bool, remote: bool, error: bool, dlc: int, data: Any
    ) -> None:
        if self._closed.is_set():
            raise can.CanOperationError(f"{self.channel_info} is shut down")
        peer = self._peer
        with self._lock:
            now = time.time()
            if self._taps:
                sent = self._frame(can_id, extended, remote, error, dlc, data, now, False)
                for listener in self._taps:
                    listener.on_message_received(sent)
            if peer is None or peer._closed.is_set():
                return  # nobody on the bus: the frame goes unheard, as on a real one
            frame = self._frame(can_id, extended, remote, error, dlc, data, now, True)
            for receiver in list(peer._receivers):
                try:
                    receiver(frame)
                except Exception:  # as a notifier would: one receiver must not stop the rest
                    logger.exception("in-process bus: a receiver failed on a frame")

    def _frame(
        self,
        can_id: int,
        extended: bool,
        remote: bool,
        error: bool,
        dlc: int,
        data: Any,
        timestamp: float,
        is_rx: bool,
    ) -> can.Message:
        """A new frame with the fields ``can.Message(..., check=False)`` would give it.

        Filled in slot by slot: ``Message.__init__``'s argument handling cost several
        times the copy itself, twice per frame on a --sim run.
        """
        frame: can.Message = _new_message(can.Message)
        frame.timestamp = timestamp
        frame.arbitration_id = can_id
        frame.is_extended_id = extended
        frame.is_remote_frame = remote
        frame.is_error_frame = error
        frame.channel = self._channel_name
        frame.is_fd = False
        frame.is_rx = is_rx
        frame.bitrate_switch = False
        frame.error_state_indicator = False
        frame.data = bytearray(data)
        frame.dlc = dlc
        return frame

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        # Frames arrive through send(); the notifier's thread waits here until shutdown.
        self._closed.wait(timeout if timeout is not None else 1.0)
        return None, False

    def shutdown(self) -> None:
        """Close this end: its receivers are dropped, its sends refused."""
        self._closed.set()
        self._receivers = []
        super().shutdown()
