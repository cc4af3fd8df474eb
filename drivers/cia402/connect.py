"""Opening the link: a bus, a canopen network, the drive node (or the in-process virtual drive)."""

from __future__ import annotations

import contextlib
import logging
import tempfile
import time
import uuid
from collections.abc import Iterator, Sequence
from pathlib import Path

import can
import canopen

from drivers.bus import InProcessBus, open_bus, resolve_bus_config, shutdown_quietly
from drivers.cia402.dictionary import build_object_dictionary
from drivers.cia402.drive import Drive
from drivers.errors import (
    BusError,
    DriveError,
    DriveStateUnknownError,
    NodeNotFoundError,
    ProfileError,
)
from drivers.profile import DEFAULT_PROFILE, Profile, load_profile, match_profile
from drivers.timing import scaled, time_scale

logger = logging.getLogger(__name__)

#: Bus-off bit in an error frame's CAN id (linux/can/error.h CAN_ERR_BUSOFF).
CAN_ERR_BUSOFF = 0x40
#: SDO response timeout on SocketCAN, s (canopen's 0.3 s is short for a busy drive,
#: e.g. the virtual one on vcan under software emulation, rebuilding its PDO maps).
SOCKETCAN_SDO_TIMEOUT_S = 1.0
#: What a drive no shipped profile matches runs without (the one warning line).
GENERIC_WARNING = (
    "no shipped profile matches {identity}: using generic-cia402 (standard objects only): "
    "identify runs open loop in CST unless you give --kp/--ki, and there is no compensator "
    "to apply (give --profile FILE for your drive)"
)


class _BusOffWatch(can.Listener):
    """Notes a bus-off error frame (SocketCAN reports controller errors as frames) and a
    receive thread that failed (the bus itself gone: a dead bus server, an interface down)."""

    def __init__(self) -> None:
        self.bus_off = False
        self.lost: Exception | None = None

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame and msg.arbitration_id & CAN_ERR_BUSOFF:
            self.bus_off = True

    def on_error(self, exc: Exception) -> None:
        # Handled here, python-can's receive thread logs instead of dying with a traceback;
        # it retries at once, so do not let it spin.
        if self.lost is None:
            self.lost = exc
        time.sleep(0.05)


def _build_network(
    bus: can.BusABC,
    listeners: Sequence[can.Listener],
    node_id: int,
    own_echo: bool,
    watch: _BusOffWatch,
) -> canopen.Network:
    network = canopen.Network(bus)
    # The notifier's receive timeout bounds how long disconnecting takes (default 1 s).
    network.NOTIFIER_CYCLE = 0.05
    if listeners and own_echo:
        # The bus returns what the host sent: tell the directions apart by COB-ID. One
        # listener does that, the bus-off watch and canopen's dispatch: a frame costs
        # a third less than through three (the host must keep up with a real bus:
        # in the emulated VM of tests/vm a Python call is some 100 times slower).
        network.listeners = [_DirectionListener(listeners, node_id, watch, network)]  # type: ignore[list-item]
        return network
    # canopen drops error frames: without this a bus-off shows only as a silent node.
    network.listeners.append(watch)  # type: ignore[arg-type]
    if listeners:
        network.listeners.extend(listeners)  # type: ignore[arg-type]
        _tap_sent_frames(bus, listeners)
    return network


class _DirectionListener(can.Listener):
    """Marks the host's own echoed frames ``is_rx=False`` and hands frames on to
    ``listeners``, then to ``network`` (canopen's own listener, which this replaces:
    the same checks); error frames and receive errors also go to the bus-off
    ``watch``."""

    def __init__(
        self,
        listeners: Sequence[can.Listener],
        node_id: int,
        watch: _BusOffWatch,
        network: canopen.Network,
    ) -> None:
        self._listeners = list(listeners)
        self._watch = watch
        self._notify = network.notify
        # What the drive sends: EMCY, TPDO 1-4, SDO response, heartbeat.
        self._from_drive = {0x80 + node_id, 0x580 + node_id, 0x700 + node_id}
        self._from_drive |= {0x180 + 0x100 * i + node_id for i in range(4)}

    def on_message_received(self, msg: can.Message) -> None:
        msg.is_rx = msg.arbitration_id in self._from_drive
        for listener in self._listeners:
            listener.on_message_received(msg)
        if msg.is_error_frame:
            self._watch.on_message_received(msg)
        elif not msg.is_remote_frame:  # canopen's MessageListener drops both kinds
            try:
                self._notify(msg.arbitration_id, msg.data, msg.timestamp)
            except Exception as exc:  # as canopen's: a callback's error must not stop reception
                logger.error("%s", exc)

    def on_error(self, exc: Exception) -> None:
        self._watch.on_error(exc)

    def stop(self) -> None:
        for listener in self._listeners:
            listener.stop()


def _tap_sent_frames(bus: can.BusABC, listeners: Sequence[can.Listener]) -> None:
    """Hand every frame the host sends to ``listeners`` too (buses do not echo own frames)."""
    if isinstance(bus, InProcessBus):
        # It delivers (and the drive answers) inside send(): it records the frame first,
        # under its delivery lock, so that the run file keeps bus order.
        bus.tap(list(listeners))
        return
    original_send = bus.send

    def send(msg: can.Message, timeout: float | None = None) -> None:
        original_send(msg, timeout)
        sent = can.Message(
            timestamp=time.time(),
            arbitration_id=msg.arbitration_id,
            is_extended_id=msg.is_extended_id,
            is_remote_frame=msg.is_remote_frame,
            dlc=msg.dlc,
            data=msg.data,
            is_rx=False,
            channel=msg.channel,
        )
        for listener in listeners:
            listener.on_message_received(sent)

    # Instance attribute: canopen and python-can's thread-based periodic tasks call bus.send.
    bus.send = send  # type: ignore[method-assign]


def node_filters(node: int) -> list[dict[str, int | bool]]:
    """python-can receive filters for the link to ``node``: its frames, NMT, SYNC, host heartbeat.

    Applied in the kernel on SocketCAN, so other nodes' traffic on a busy bus
    never reaches Python (nor the run file). Error frames pass regardless.
    """
    return [
        # EMCY, TPDOs, RPDOs, SDO both ways, heartbeat of this node: the node id is the low 7 bits
        {"can_id": node, "can_mask": 0x07F, "extended": False},
        {"can_id": 0x000, "can_mask": 0x7FF, "extended": False},  # NMT
        {"can_id": 0x080, "can_mask": 0x7FF, "extended": False},  # SYNC
        # the host's own heartbeat (host id 127, or 126 next to a node 127), echoed back
        {"can_id": 0x77E, "can_mask": 0x7FE, "extended": False},
    ]


def _read_identity(
    network: canopen.Network,
    node: int,
    timeout_s: float,
    sdo_timeout_s: float | None,
    label: str,
) -> tuple[int, int, int] | None:
    """(vendor id, product code, device type) over SDO, ``None`` if the node refuses them.

    Waits for the node like :class:`Drive` does.

    Raises
    ------
    NodeNotFoundError
        The node did not answer within ``timeout_s``.
    """
    probe = canopen.RemoteNode(node, canopen.ObjectDictionary())  # raw SDO: no dictionary
    if sdo_timeout_s is not None:
        probe.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
    else:  # canopen's default, with the machine's slack
        probe.sdo.RESPONSE_TIMEOUT *= time_scale()
    network.add_node(probe)
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                device_type = int.from_bytes(probe.sdo.upload(0x1000, 0)[:4], "little")
                break
            except canopen.SdoAbortedError:
                return None
            except (canopen.SdoCommunicationError, can.CanError, OSError):
                if time.monotonic() >= deadline:
                    raise NodeNotFoundError(
                        f"no response from node {node} on {label} within {timeout_s:g} s"
                    ) from None
                time.sleep(0.05)
        try:
            vendor = int.from_bytes(probe.sdo.upload(0x1018, 1)[:4], "little")
            product = int.from_bytes(probe.sdo.upload(0x1018, 2)[:4], "little")
        except (canopen.SdoAbortedError, canopen.SdoCommunicationError, can.CanError, OSError):
            return None
        return vendor, product, device_type
    finally:
        # The Drive's own node (the profile's dictionary) takes its place.
        with contextlib.suppress(KeyError):
            del network[node]  # unsubscribes the probe's SDO channel


def pick_profile(
    network: canopen.Network,
    node: int,
    timeout_s: float,
    sdo_timeout_s: float | None = None,
    label: str = "the bus",
) -> tuple[Profile, str | None]:
    """The shipped profile of the drive ``node`` by its identity (0x1018:01/02, 0x1000).

    Raises
    ------
    NodeNotFoundError
        The node did not answer.

    Returns
    -------
    profile : Profile
        The matching shipped profile, else ``generic-cia402``.
    warning : str or None
        One line saying what the generic profile cannot do (``None`` when one matched).
    """
    identity = _read_identity(network, node, timeout_s, sdo_timeout_s, label)
    if identity is None:
        return load_profile(DEFAULT_PROFILE), None  # refused: the Drive says what it is
    vendor, product, device_type = identity
    name = match_profile(vendor, product, device_type)
    if name is not None:
        return load_profile(name), None
    text = f"node {node} (vendor id 0x{vendor:08X}, product code 0x{product:08X})"
    return load_profile(DEFAULT_PROFILE), GENERIC_WARNING.format(identity=text)


@contextlib.contextmanager
def connect_drive(
    bus: can.BusABC,
    *,
    node: int = 1,
    profile: Profile | str | Path | None = None,
    listeners: Sequence[can.Listener] = (),
    timeout_s: float = 2.0,
    lockstep: bool = False,
    channel_label: str | None = None,
    request_heartbeat: bool = True,
    own_echo: bool = False,
    sdo_timeout_s: float | None = None,
) -> Iterator[Drive]:
    """Connect to the drive ``node`` on an open bus and yield a :class:`Drive`.

    The bus is not shut down on exit (the caller opened it). See :func:`open_drive`;
    ``request_heartbeat=False`` leaves a drive that sends no heartbeat (0x1017 = 0) so.
    ``own_echo=True`` says the bus returns the host's own frames (opened with
    ``receive_own_messages=True``): experiments then count SYNCs. A drive error
    after a bus-off error frame is raised as :class:`BusError` naming the bus-off.
    ``sdo_timeout_s`` replaces canopen's SDO response timeout (0.3 s), s.
    ``profile=None`` picks the shipped profile from the drive's identity
    (:func:`pick_profile`); the drive's :attr:`Drive.profile_warning` then says
    when none matched.
    """
    label = channel_label or f"{bus.channel_info}"
    watch = _BusOffWatch()
    network = _build_network(bus, listeners, node, own_echo, watch)
    network.connect()
    if isinstance(bus, InProcessBus):
        # The drive in this process answers in our thread: frames skip the notifier.
        assert network.notifier is not None
        bus.attach(network.notifier)
    drive: Drive | None = None
    try:
        warning: str | None = None
        if isinstance(profile, Profile):
            prof = profile
        elif profile is None:
            prof, warning = pick_profile(network, node, timeout_s, sdo_timeout_s, label)
        else:
            prof = load_profile(profile)
        remote = canopen.RemoteNode(node, build_object_dictionary(prof))
        if sdo_timeout_s is not None:
            remote.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
        else:  # canopen's default, with the machine's slack
            remote.sdo.RESPONSE_TIMEOUT *= time_scale()
        network.add_node(remote)
        drive = Drive(
            network,
            remote,
            prof,
            channel_label=label,
            lockstep=lockstep,
            timeout_s=timeout_s,
            request_heartbeat=request_heartbeat,
            sync_echo=own_echo,
        )
        drive.profile_warning = warning
        drive.start_heartbeat()
        yield drive
    except DriveError as exc:
        if watch.bus_off and not isinstance(exc, (BusError, ProfileError)):
            raise BusError(f"the CAN controller went bus-off on {label}: {exc}") from exc
        if watch.lost is not None and not isinstance(exc, ProfileError):
            lost = " ".join(str(watch.lost).split()) or type(watch.lost).__name__
            kind = DriveStateUnknownError if isinstance(exc, DriveStateUnknownError) else BusError
            raise kind(f"lost the CAN bus on {label} ({lost}): {exc}") from exc
        raise
    finally:
        if drive is not None:
            drive.close()
        network.bus = None  # the caller owns the bus: keep disconnect() from shutting it down
        with contextlib.suppress(Exception):
            network.disconnect()


@contextlib.contextmanager
def open_drive(
    *,
    interface: str | None = None,
    channel: str | None = None,
    bitrate: int | None = None,
    node: int = 1,
    profile: Profile | str | Path | None = None,
    sim: bool = False,
    sim_plant: str | Path | None = None,
    sim_state_file: str | Path | None = None,
    sim_emulate: str | None = None,
    listeners: Sequence[can.Listener] = (),
    timeout_s: float = 2.0,
) -> Iterator[Drive]:
    """Open the bus, connect to the drive and yield a :class:`Drive`.

    Parameters
    ----------
    interface, channel, bitrate
        python-can bus (``None`` defers to python-can's configuration).
    node : int
        Node id of the drive.
    profile : Profile, str, pathlib.Path or None
        Profile object, shipped name or TOML path; default ``virtual`` with
        ``sim``, else the shipped profile matching the drive's identity
        (``generic-cia402`` with a :attr:`Drive.profile_warning` if none does).
    sim : bool
        Start the virtual drive in this process on a private in-process link
        (:class:`drivers.bus.InProcessBus`: frames handled in the sender's thread).
    sim_plant : path, optional
        Plant TOML of the virtual drive (default plant otherwise).
    sim_state_file : path, optional
        Where the virtual drive keeps stored parameters (default: a temporary
        directory removed on exit).
    sim_emulate : str, optional
        Drive family the virtual drive emulates (``servotune sim --emulate``); the
        profile is then picked from its identity unless given.
    listeners : sequence of can.Listener
        Receive every frame sent and received (for the archive).
    timeout_s : float
        How long to wait for the node to answer, s.

    Raises
    ------
    BusError, NodeNotFoundError, NotADriveError, ProfileError
    """
    if sim:
        with (
            _sim_drive(node, sim_plant, sim_state_file, sim_emulate) as bus,
            connect_drive(
                bus,
                node=node,
                profile=profile if profile is not None or sim_emulate else "virtual",
                listeners=listeners,
                timeout_s=timeout_s,
                lockstep=True,
                channel_label="the in-process virtual bus",
            ) as drive,
        ):
            yield drive
        return
    config = resolve_bus_config(interface, channel, bitrate)
    # python-can-remote runs periodic SYNC in its server, SocketCAN in the kernel
    # (BCM): only an echo of our own frames tells the host when each SYNC went out.
    # On SocketCAN the BCM's SYNCs come back to the host's socket anyway, and every
    # frame sent on this machine is flagged local (is_rx False): with our own frames
    # echoed too, every frame is recorded once, kernel-stamped, its direction by COB-ID.
    own_echo = config["interface"] in ("remote", "socketcan")
    extra: dict[str, object] = {"receive_own_messages": True} if own_echo else {}
    if config["interface"] == "socketcan":
        extra["can_filters"] = node_filters(node)
    bus = open_bus(interface, channel, bitrate, **extra)
    label = f"{config['interface']} channel {config.get('channel')}"
    try:
        with connect_drive(
            bus,
            node=node,
            profile=profile,
            listeners=listeners,
            timeout_s=timeout_s,
            lockstep=False,
            channel_label=label,
            # python-can-remote 0.3.0 breaks a node's heartbeat producer when its
            # data changes (CyclicSendTask.modify_data calls super(self)), so over
            # a remote bus the drive is not asked for a heartbeat.
            request_heartbeat=config["interface"] != "remote",
            own_echo=own_echo,
            sdo_timeout_s=(
                scaled(SOCKETCAN_SDO_TIMEOUT_S) if config["interface"] == "socketcan" else None
            ),
        ) as drive:
            yield drive
    finally:
        shutdown_quietly(bus)


@contextlib.contextmanager
def _sim_drive(
    node: int,
    plant_path: str | Path | None,
    state_file: str | Path | None,
    emulate: str | None = None,
) -> Iterator[can.BusABC]:
    """Start the virtual drive on a private channel; yield the host's bus on it."""
    from drivers.virtual.node import VirtualDrive  # imported late: only --sim needs it
    from drivers.virtual.plant import default_plant, load_plant

    channel = f"servotune-sim-{uuid.uuid4().hex}"
    plant = load_plant(plant_path) if plant_path is not None else default_plant()
    with contextlib.ExitStack() as stack:
        if state_file is None:
            tmp = stack.enter_context(tempfile.TemporaryDirectory(prefix="servotune-sim-"))
            state_file = Path(tmp) / "virtual-drive-state.json"
        # Host and drive share this thread: a frame is handled where it is sent
        # (lockstep needs no real-time path, and thread hand-offs cost most of a cycle).
        node_bus, host_bus = InProcessBus.pair(channel)
        stack.callback(node_bus.shutdown)
        virtual = VirtualDrive(
            node_bus, node_id=node, plant=plant, state_file=Path(state_file), emulate=emulate
        )
        virtual.start()
        stack.callback(virtual.stop)
        stack.callback(host_bus.shutdown)
        yield host_bus
