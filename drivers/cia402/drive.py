"""A connected CiA 402 drive seen through canopen: SDO access by name, states, experiments."""

from __future__ import annotations

import collections
import contextlib
import queue
import struct
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass

import can
import canopen
from canopen.emcy import EmcyError
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from drivers.cia402.experiment import (
    REST_SPEED_RAD_S,
    REST_VERDICT_S,
    RING_WINDOW_FRACTION,
    Experiment,
    RestVerdict,
    SafetyLimits,
)
from drivers.cia402.states import (
    CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_QUICK_STOP,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    MODE_NAMES,
    MODES,
    POWERLESS_STATES,
    Fault,
    Identity,
    state_from_statusword,
)
from drivers.codes import emcy_text, sdo_abort_text
from drivers.errors import (
    BusError,
    DriveError,
    DriveFaultError,
    NodeNotFoundError,
    NotADriveError,
    ProfileError,
    SdoError,
    SecondMasterError,
)
from drivers.profile import DATA_TYPES, DriveLoop, Parameter, Profile
from drivers.timing import scaled

CIA402_PROFILE = 402
HOST_HEARTBEAT_PERIOD_S = 0.1
#: Heartbeat period asked of a drive that sends none (to know its NMT state), s.
DRIVE_HEARTBEAT_PERIOD_S = 0.1
#: The drive disables itself when the host's heartbeat is missing this long.
CONSUMER_HEARTBEAT_TIME_S = 0.5
#: After an interrupted SDO transfer, how long its late answer is waited for, s.
SDO_SETTLE_S = 0.2
#: The same for a drive in lockstep with this process (the in-process virtual drive):
#: host and drive die together and its plant waits for each SYNC, so the watchdog only
#: has to tell a stopped host from a starved one on a loaded machine.
LOCKSTEP_CONSUMER_HEARTBEAT_TIME_S = 1.5
_STORE_SIGNATURE = 0x65766173  # "save"


class _HeartbeatProducer:
    """The host's heartbeat (NMT operational), sent from a thread of this process.

    Not ``send_periodic``: a periodic task may live outside the process (a
    python-can-remote server, a SocketCAN BCM) and outlast a crashed host, and
    the drive must notice exactly that.
    """

    def __init__(self, network: canopen.Network, host_id: int, period_s: float) -> None:
        self._network = network
        self._cob_id = 0x700 + host_id
        self._period_s = period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, name=f"servotune-heartbeat-{host_id}", daemon=True
        )
        self._thread.start()

    def beat(self) -> None:
        """Send one heartbeat now."""
        with contextlib.suppress(Exception):  # a bus error shows up in the next SDO
            self._network.send_message(self._cob_id, b"\x05")

    def _run(self) -> None:
        while not self._stop.is_set():
            self.beat()
            self._stop.wait(self._period_s)

    def stop(self) -> None:
        """Stop sending (returns when the thread has ended)."""
        self._stop.set()
        self._thread.join(timeout=1.0)


@dataclass(frozen=True)
class FaultReset:
    """What :meth:`Drive.clear_fault` saw and did.

    Attributes
    ----------
    state_before, state_after : str
        CiA 402 state before and after the reset.
    error_code : int or None
        Error code 0x603F before the reset (``None``: not in the profile or refused).
    error_text : str or None
        Its meaning (``None`` when the code is 0 or unknown).
    faults : list of Fault
        EMCYs with a non-zero code received on this link, oldest first.
    problem : str
        Why the reset did not reach SWITCH ON DISABLED ("" when it did or was not needed).
    """

    state_before: str
    state_after: str
    error_code: int | None
    error_text: str | None
    faults: list[Fault]
    problem: str = ""

    @property
    def cleared(self) -> bool:
        """True when the drive ends in SWITCH ON DISABLED."""
        return self.state_after == "SWITCH ON DISABLED"

    def to_dict(self) -> dict[str, object]:
        """Plain dict for JSON."""
        return {
            "state_before": self.state_before,
            "state_after": self.state_after,
            "error_code": self.error_code,
            "error": self.error_text,
            "faults": [f.to_dict() for f in self.faults],
            "problem": self.problem,
            "cleared": self.cleared,
        }


class _MasterWatch:
    """Frames for the drive that this host did not send: a second SDO client or NMT master.

    A bus hands a host none of its own frames, so any received frame on the
    watched COB-IDs (SDO request 0x600+node, NMT 0x000) is foreign; on a bus
    that echoes them (``own_echo``) each sent frame is counted on its way out
    and its echo cancels one. Heartbeats of another consumer named in the
    drive's 0x1016:1 are foreign too.
    """

    def __init__(self, network: canopen.Network, node_id: int, own_echo: bool) -> None:
        self._lock = threading.Lock()
        self._own: collections.Counter[tuple[int, bytes]] = collections.Counter()
        self.seen: list[str] = []
        self._sdo_cob = 0x600 + node_id
        self._node_id = node_id
        self._network = network
        self._heartbeat_cob: int | None = None
        if own_echo:
            original = network.send_message

            def send_message(can_id: int, data: bytes, remote: bool = False) -> None:
                if can_id in (0, self._sdo_cob):
                    with self._lock:
                        self._own[(can_id, bytes(data))] += 1
                original(can_id, data, remote)

            # Instance attribute: canopen's SDO client and NMT master call it.
            network.send_message = send_message  # type: ignore[method-assign]
        network.subscribe(self._sdo_cob, self._on_frame)
        network.subscribe(0, self._on_frame)

    def watch_heartbeat(self, node_id: int) -> None:
        """Treat heartbeats of ``node_id`` (another master watched by the drive) as foreign."""
        self._heartbeat_cob = 0x700 + node_id
        self._network.subscribe(self._heartbeat_cob, self._on_frame)

    def _on_frame(self, can_id: int, data: bytearray, timestamp: float) -> None:
        key = (can_id, bytes(data))
        with self._lock:
            if self._own[key] > 0:
                self._own[key] -= 1
                return
            if can_id == 0 and len(data) >= 2 and data[1] not in (0, self._node_id):
                return  # an NMT command for another node: none of our business
            if can_id == self._heartbeat_cob:
                what = f"heartbeat of node {can_id - 0x700} (a consumer in 0x1016:1 of the drive)"
            elif can_id == 0:
                what = f"NMT command {bytes(data).hex()} (COB-ID 0x000)"
            else:
                what = f"SDO request {bytes(data).hex()} on COB-ID 0x{can_id:03X}"
            if len(self.seen) < 16:
                self.seen.append(what)


def _emcy_to_fault(emcy: EmcyError) -> Fault:
    text = emcy_text(emcy.code)
    vendor = bytes(emcy.data).rstrip(b"\x00")
    if vendor and all(32 <= b < 127 for b in vendor):
        text += f": {vendor.decode('ascii')}"
    elif vendor:
        text += f" [data {vendor.hex()}]"
    return Fault(emcy.code, emcy.register, text, float(emcy.timestamp or time.time()))


class Drive:
    """A connected CiA 402 drive. Create it with :func:`open_drive` or :func:`connect_drive`.

    Attributes
    ----------
    network : canopen.Network
        The canopen network (its bus, notifier and listeners).
    node : canopen.RemoteNode
        The drive as a canopen node (SDO client, NMT, EMCY consumer).
    node_id : int
        CANopen node id.
    host_id : int
        Node id the host's heartbeat uses.
    profile : Profile
        The drive profile in use.
    identity : Identity
        Identity and device type read on connect.
    channel_label : str
        Bus and channel, for messages.
    lockstep : bool
        True when experiments wait for every cycle's TPDOs before the next
        SYNC (in-process virtual drive); False for a fixed SYNC period.
    sync_echo : bool
        True when the bus hands the host its own frames back (SYNC included),
        so that fixed-period experiments count SYNCs instead of timing TPDOs.
    """

    def __init__(
        self,
        network: canopen.Network,
        node: canopen.RemoteNode,
        profile: Profile,
        *,
        channel_label: str,
        lockstep: bool,
        timeout_s: float,
        request_heartbeat: bool = True,
        sync_echo: bool = False,
    ) -> None:
        self.network = network
        self.node = node
        self.node_id: int = node.id  # type: ignore[assignment]
        self.host_id = 127 if node.id != 127 else 126
        self.profile = profile
        self.channel_label = channel_label
        self.lockstep = lockstep
        self.sync_echo = sync_echo
        self.timeout_s = timeout_s
        self._faults: list[Fault] = []
        self._sdo_interrupted = False
        self._fault_listeners: list[Callable[[Fault], None]] = []
        self._lock = threading.Lock()
        self._heartbeat_task: _HeartbeatProducer | None = None
        self._rated_torque_nm: float | None = None
        self._torque_constant: float | None = None
        #: How the axis moved at zero torque when last braked (``brake_to_rest``); any
        #: other experiment clears it.
        self.rest_verdict: RestVerdict | None = None
        #: Set by connect: why the profile is generic (no shipped profile matched), else None.
        self.profile_warning: str | None = None
        self._producer_ms: int | None = None
        self._request_heartbeat = request_heartbeat
        self._nmt_commanded = False
        self._enabled_here = False
        self._master_watch = _MasterWatch(network, self.node_id, sync_echo)
        self.identity = self._wait_and_identify()
        # Read now so that range checks of torque parameters never need the bus.
        with contextlib.suppress(DriveError):
            self._rated_torque_nm = self.rated_torque_nm
        node.emcy.add_callback(self._on_emcy)

    # -- connection -------------------------------------------------------------------------

    def _wait_and_identify(self) -> Identity:
        deadline = time.monotonic() + self.timeout_s
        while True:
            try:
                device_type = int(self._upload(self.profile.parameter("device_type")))
                break
            except (SdoError, NodeNotFoundError) as exc:
                if isinstance(exc, SdoError) and exc.abort_code is not None:
                    raise
                if time.monotonic() >= deadline:
                    raise NodeNotFoundError(
                        f"no response from node {self.node_id} on {self.channel_label} "
                        f"within {self.timeout_s:g} s"
                    ) from None
                time.sleep(0.05)
        if device_type & 0xFFFF != CIA402_PROFILE:
            raise NotADriveError(
                f"node {self.node_id} on {self.channel_label} is not a CiA 402 drive "
                f"(device type 0x{device_type:08X}, profile {device_type & 0xFFFF})"
            )
        values: list[int | None] = []
        for name in ("vendor_id", "product_code", "revision", "serial_number"):
            try:
                values.append(int(self._upload(self.profile.parameter(name))))
            except SdoError:
                values.append(None)
        return Identity(values[0], values[1], values[2], values[3], device_type)

    def start_heartbeat(self) -> None:
        """Produce the host heartbeat and make the drive watch it (0x1016:1).

        A drive that produces no heartbeat of its own (0x1017 = 0) is asked for
        one, so that :attr:`nmt_state` is what the drive says; both settings
        are undone on :meth:`close` and kept out of :meth:`store_parameters`.
        """
        if self._heartbeat_task is None:
            self._heartbeat_task = _HeartbeatProducer(
                self.network, self.host_id, HOST_HEARTBEAT_PERIOD_S
            )
        watch_s = scaled(
            LOCKSTEP_CONSUMER_HEARTBEAT_TIME_S if self.lockstep else CONSUMER_HEARTBEAT_TIME_S
        )
        consumer = (self.host_id << 16) | round(watch_s * 1000)
        with contextlib.suppress(DriveError):
            before = int(self._upload(self.profile.parameter("consumer_heartbeat")))
            other = (before >> 16) & 0xFF
            if before & 0xFFFF and 1 <= other <= 127 and other != self.host_id:
                # Another master asked the drive to watch it: if it still beats, it is alive.
                self._master_watch.watch_heartbeat(other)
        self._download(self.profile.parameter("consumer_heartbeat"), consumer)
        # Monitoring starts with the first heartbeat after 0x1016 is set (CiA 301): send it now.
        self._heartbeat_task.beat()
        producer = self.profile.parameter("producer_heartbeat_s")
        if self._producer_ms is None:
            self._producer_ms = int(self._upload(producer))
        if self._producer_ms == 0 and self._request_heartbeat:
            self._download(producer, round(DRIVE_HEARTBEAT_PERIOD_S * 1000))
            with contextlib.suppress(Exception):  # the state is then known after one period
                self.node.nmt.wait_for_heartbeat(2 * DRIVE_HEARTBEAT_PERIOD_S)

    def _release_drive(self) -> None:
        """Undo what :meth:`start_heartbeat` set in the drive."""
        self._download(self.profile.parameter("consumer_heartbeat"), 0)
        if self._producer_ms == 0 and self._request_heartbeat:
            self._download(self.profile.parameter("producer_heartbeat_s"), 0)

    def stop_heartbeat(self, *, release_drive: bool = True) -> None:
        """Stop the host heartbeat; with ``release_drive`` first tell the drive not to watch it.

        ``release_drive=False`` is what a crashed host looks like to the drive. A drive
        this link enabled is released only once its statusword shows it without torque:
        one whose disabling could not be confirmed (a drive too slow to answer, a lost
        SDO) keeps watching the host, so the silence that follows disables it.
        """
        if release_drive and self._enabled_here and not self._confirmed_powerless():
            release_drive = False  # the experiment's stop has said it could not confirm
        if release_drive:
            with contextlib.suppress(DriveError):
                self._release_drive()
        if self._heartbeat_task is not None:
            self._heartbeat_task.stop()
            self._heartbeat_task = None

    def _confirmed_powerless(self) -> bool:
        """True when the statusword, read now, shows a state without torque."""
        try:
            return self.cia402_state in POWERLESS_STATES
        except DriveError:
            return False

    def close(self) -> None:
        """Stop the heartbeat (releasing the drive's watch) and leave the bus to the caller."""
        self.stop_heartbeat(release_drive=True)

    # -- EMCY -------------------------------------------------------------------------------

    def _on_emcy(self, emcy: EmcyError) -> None:
        fault = _emcy_to_fault(emcy)
        with self._lock:
            self._faults.append(fault)
            listeners = list(self._fault_listeners)
        for listener in listeners:
            listener(fault)

    def add_fault_listener(self, callback: Callable[[Fault], None]) -> None:
        """Call ``callback(fault)`` from the receive thread on every EMCY."""
        with self._lock:
            self._fault_listeners.append(callback)

    def remove_fault_listener(self, callback: Callable[[Fault], None]) -> None:
        """Undo :meth:`add_fault_listener`."""
        with self._lock, contextlib.suppress(ValueError):
            self._fault_listeners.remove(callback)

    @property
    def faults(self) -> list[Fault]:
        """Every EMCY received since connecting, oldest first."""
        with self._lock:
            return list(self._faults)

    # -- typed parameter access -------------------------------------------------------------

    def has(self, name: str) -> bool:
        """True when the profile maps the logical parameter ``name``."""
        return self.profile.has(name)

    def _sdo_error(self, action: str, param: Parameter, exc: Exception) -> DriveError:
        if isinstance(exc, SdoAbortedError):
            return SdoError(
                f"{action} {param.name} ({param.address}) on node {self.node_id}: "
                f"SDO abort {sdo_abort_text(exc.code)}",
                abort_code=exc.code,
            )
        if isinstance(exc, SdoCommunicationError):
            return NodeNotFoundError(
                f"no response from node {self.node_id} on {self.channel_label} "
                f"({action} {param.name} {param.address}): {exc}"
            )
        return BusError(f"{action} {param.name} on {self.channel_label} failed: {exc}")

    def _settle_sdo(self) -> None:
        """After an interrupted transfer (Ctrl-C mid-request) its answer may still arrive and
        would be taken for the next request's: wait for it and drop it."""
        if self._sdo_interrupted:
            self._sdo_interrupted = False
            time.sleep(scaled(SDO_SETTLE_S))
            self.node.sdo.responses = queue.Queue()

    def _upload(self, param: Parameter) -> float | int:
        fmt = "<" + DATA_TYPES[param.type][0]
        self._settle_sdo()
        try:
            data = self.node.sdo.upload(param.index, param.subindex)
        except (SdoAbortedError, SdoCommunicationError, can.CanError, OSError) as exc:
            raise self._sdo_error("reading", param, exc) from None
        except BaseException:
            self._sdo_interrupted = True
            raise
        size = struct.calcsize(fmt)
        if len(data) < size:
            raise SdoError(
                f"reading {param.name} ({param.address}): {len(data)} bytes, expected {size}"
            )
        value: float | int = struct.unpack(fmt, bytes(data[:size]))[0]
        return value

    def _download(self, param: Parameter, raw: float | int) -> None:
        fmt = "<" + DATA_TYPES[param.type][0]
        data = struct.pack(fmt, raw)
        self._settle_sdo()
        try:
            self.node.sdo.download(param.index, param.subindex, data)
        except (SdoAbortedError, SdoCommunicationError, can.CanError, OSError) as exc:
            raise self._sdo_error("writing", param, exc) from None
        except BaseException:
            self._sdo_interrupted = True
            raise

    @property
    def rated_torque_nm(self) -> float:
        """The base of the per-mille torque objects, N m (read once).

        The rated torque 0x6076, or for a profile with ``[motor] torque_base =
        "rated_current"`` (a drive without 0x6076) the rated current times Kt.
        """
        if self._rated_torque_nm is None:
            if self.profile.torque_base == "rated_current":
                current = self.read("motor_rated_current_a")
                value = current * self.torque_constant_nm_per_a
                what = f"a rated current of {current:g} A"
            else:
                param = self.profile.parameter("rated_torque_nm")
                value = param.from_raw(self._upload(param))
                what = f"a rated torque of {value} N m"
            if value <= 0.0:
                raise DriveError(f"node {self.node_id} reports {what}")
            self._rated_torque_nm = value
        return self._rated_torque_nm

    @property
    def torque_constant_nm_per_a(self) -> float:
        """Motor torque constant as the profile's ``[motor]`` states it, N m/A (read once).

        Raises
        ------
        ProfileError
            The profile states none.
        DriveError
            The drive's objects give no positive value (e.g. a torque constant not set yet).
        """
        if self._torque_constant is None:
            source = self.profile.torque_constant
            if source is None:
                raise ProfileError(
                    f"profile {self.profile.name!r} states no motor torque constant "
                    "([motor] torque_constant_nm_per_a)"
                )
            if isinstance(source, tuple):
                torque, current = (self.read(n) for n in source)
                value = torque / current if current > 0.0 else 0.0
                what = f"{source[0]} / {source[1]} = {torque:g} N m / {current:g} A"
            elif isinstance(source, str):
                value = self.read(source)
                what = f"{source} = {value:g} N m/A"
            else:
                value, what = float(source), f"[motor] {source:g} N m/A"
            if not value > 0.0:
                raise DriveError(
                    f"node {self.node_id}: the motor torque constant is not known ({what}); "
                    "set the motor data in the drive first"
                )
            self._torque_constant = value
        return self._torque_constant

    def _context(self, param: Parameter) -> tuple[float | None, float | None]:
        """(rated torque, torque constant) as far as ``param``'s conversion needs them."""
        if param.relative_to == "rated_torque":
            return self.rated_torque_nm, None
        if param.relative_to == "torque_constant":
            return None, self.torque_constant_nm_per_a
        return None, None

    def _derived_ki(self, name: str) -> bool:
        return name == "speed_ki" and self.profile.speed_integral != "gain"

    def read(self, name: str) -> float:
        """Read a logical parameter in SI units.

        ``speed_ki`` of a drive that holds an integrator time or rate is computed
        from it and Kp (see :meth:`drivers.profile.Profile.speed_gains_from_raw`).

        Raises
        ------
        ProfileError
            The profile does not map ``name``.
        SdoError
            The drive refused (abort code and its CiA 301 meaning in the message).
        """
        if self._derived_ki(name):
            names = self.profile.speed_gain_objects
            raw = {n: self._upload(self.profile.parameter(n)) for n in names}
            ctx = self._context(self.profile.parameter(names[0]))
            return self.profile.speed_gains_from_raw(
                raw, rated_torque_nm=ctx[0], torque_constant_nm_per_a=ctx[1]
            )[1]
        param = self.profile.parameter(name)
        return param.from_raw(self._upload(param), *self._context(param))

    def read_raw(self, name: str) -> float | int:
        """Read a logical parameter's raw object value (no scaling)."""
        return self._upload(self.profile.parameter(name))

    def write(self, name: str, value: float) -> None:
        """Write a logical parameter in SI units, after checking range and type.

        Raises
        ------
        ProfileError
            Unknown name, read-only, or value outside the profile's range (nothing is sent).
        SdoError
            The drive refused it.
        """
        if self._derived_ki(name):
            self.write_many({name: value})
            return
        param = self.profile.parameter(name)
        raw = param.to_raw(float(value), *self._context(param))
        self._download(param, raw)

    def read_many(self, names: Iterable[str]) -> dict[str, float]:
        """Read several logical parameters; ``ProfileError`` names every one the profile lacks."""
        wanted = list(names)
        self.profile.require(wanted)
        return {name: self.read(name) for name in wanted}

    def write_many(self, values: Mapping[str, float]) -> None:
        """Check every value first, then write them in order.

        A derived ``speed_ki`` (integrator time or rate) becomes its object's value
        for the Kp given alongside, else the drive's present Kp.
        """
        for param, raw_value in self._plan(values):
            self._download(param, raw_value)

    def _plan(self, values: Mapping[str, float]) -> list[tuple[Parameter, float | int]]:
        """(object, raw value) for each logical value, checked, in order (nothing sent)."""
        self.profile.require(values)
        planned: list[tuple[Parameter, float | int]] = []
        for name, value in values.items():
            if self._derived_ki(name):
                kp_name, i_name = self.profile.speed_gain_objects
                kp_param = self.profile.parameter(kp_name)
                ctx = self._context(kp_param)
                if kp_name in values:  # the Kp the drive will hold: whole steps of its unit
                    kp = kp_param.from_raw(kp_param.to_raw(float(values[kp_name]), *ctx), *ctx)
                else:
                    kp = self.read(kp_name)
                raw = self.profile.speed_gains_to_raw(
                    kp, float(value), rated_torque_nm=ctx[0], torque_constant_nm_per_a=ctx[1]
                )
                planned.append((self.profile.parameter(i_name), raw[i_name]))
                continue
            param = self.profile.parameter(name)
            planned.append((param, param.to_raw(float(value), *self._context(param))))
        return planned

    def held_values(self, values: Mapping[str, float]) -> dict[str, float]:
        """The SI values the drive will hold once ``values`` are written (nothing is sent).

        An integer object holds whole steps of its unit (EPOS4 gains in uA, Nanotec's Kp
        in mA/Hz): what it runs is the value rounded to a step, and that is what a read
        back finds. A derived ``speed_ki`` is computed with the Kp written alongside.
        """
        planned = dict(zip(values, self._plan(values), strict=True))
        held: dict[str, float] = {}
        for name, (param, raw) in planned.items():
            if self._derived_ki(name):
                kp_name, i_name = self.profile.speed_gain_objects
                kp_raw = (
                    planned[kp_name][1]
                    if kp_name in planned
                    else self._upload(self.profile.parameter(kp_name))
                )
                ctx = self._context(self.profile.parameter(kp_name))
                held[name] = self.profile.speed_gains_from_raw(
                    {kp_name: kp_raw, i_name: raw},
                    rated_torque_nm=ctx[0],
                    torque_constant_nm_per_a=ctx[1],
                )[1]
            else:
                held[name] = param.from_raw(raw, *self._context(param))
        return held

    def store_parameters(self) -> None:
        """Make the drive keep its parameters over a restart (0x1010:1 "save").

        The host's consumer heartbeat entry is a property of this session, not
        of the drive, so it is cleared while storing and set again afterwards.
        """
        watching = self._heartbeat_task is not None
        if watching:
            self._release_drive()
        try:
            self._download(self.profile.parameter("store_all"), _STORE_SIGNATURE)
        finally:
            if watching:
                self.start_heartbeat()

    # -- state ------------------------------------------------------------------------------

    @property
    def nmt_state(self) -> str:
        """NMT state from the drive's heartbeat, else as last commanded (``"OPERATIONAL"``...)."""
        if getattr(self.node.nmt, "timestamp", None) is None and not self._nmt_commanded:
            return "UNKNOWN (the drive sends no heartbeat)"
        return str(self.node.nmt.state)

    def set_nmt(self, state: str) -> None:
        """Command an NMT state (``"OPERATIONAL"``, ``"PRE-OPERATIONAL"``, ...)."""
        try:
            self.node.nmt.state = state
            self._nmt_commanded = True
        except (can.CanError, OSError) as exc:
            raise BusError(f"sending NMT {state} on {self.channel_label} failed: {exc}") from None

    @property
    def statusword(self) -> int:
        """CiA 402 statusword (0x6041), read now."""
        return int(self.read_raw("statusword"))

    @property
    def cia402_state(self) -> str:
        """CiA 402 state name, read now."""
        return state_from_statusword(self.statusword)

    @property
    def mode(self) -> str:
        """Mode of operation display (0x6061) as text."""
        value = int(self.read_raw("modes_display"))
        return MODE_NAMES.get(value, f"mode {value}")

    @property
    def sample_period_s(self) -> float:
        """Communication cycle period (0x1006): the time one SYNC advances, s."""
        return self.read("cycle_period_s")

    @property
    def loop(self) -> DriveLoop:
        """The drive's speed-loop description from the profile, reading objects it names."""
        values: dict[str, float] = {}
        for key in ("control_period_s", "current_loop_pole_rad_s", "computation_delay_samples"):
            source = self.profile.loop.get(key)
            if source is None:
                raise DriveError(f"profile {self.profile.name!r} does not state [loop] {key}")
            if isinstance(source, str):
                value = self.read(source)
                if key == "control_period_s" and self.profile.parameter(source).unit == "Hz":
                    # The drive states a loop rate (e.g. Ingenia 0x2520): its period.
                    if not value > 0.0:
                        raise DriveError(f"node {self.node_id} reports a loop rate of {value} Hz")
                    value = 1.0 / value
                values[key] = value
            else:
                values[key] = float(source)
        return DriveLoop(
            control_period_s=values["control_period_s"],
            current_loop_pole_rad_s=values["current_loop_pole_rad_s"],
            computation_delay_samples=round(values["computation_delay_samples"]),
            fir_realisation=self.profile.fir_realisation,
        )

    def controlword(self, value: int) -> None:
        """Write the controlword (0x6040) over SDO."""
        self._download(self.profile.parameter("controlword"), value)

    def wait_state(self, wanted: str | Sequence[str], timeout_s: float | None = None) -> str:
        """Poll the statusword until the drive is in one of ``wanted``.

        Raises
        ------
        DriveFaultError
            The drive went to FAULT instead (message has the last EMCY).
        DriveError
            Timeout.
        """
        targets = (wanted,) if isinstance(wanted, str) else tuple(wanted)
        deadline = time.monotonic() + (timeout_s if timeout_s is not None else self.timeout_s)
        while True:
            state = self.cia402_state
            if state in targets:
                return state
            if state == "FAULT" and "FAULT" not in targets:
                raise DriveFaultError(f"node {self.node_id} is in FAULT: {self.fault_text()}")
            if time.monotonic() > deadline:
                raise DriveError(
                    f"node {self.node_id} stayed in {state}, expected {' or '.join(targets)}"
                )
            time.sleep(0.002)

    def fault_text(self) -> str:
        """The last EMCY text, or the error code 0x603F if no EMCY was seen."""
        faults = [f for f in self.faults if f.code != 0]
        if faults:
            return faults[-1].text
        try:
            return emcy_text(int(self.read_raw("error_code")))
        except DriveError:
            return "no error code available"

    def fault_reset(self) -> None:
        """Clear a fault (controlword bit 7 rising edge) and wait for SWITCH ON DISABLED."""
        self.controlword(CW_DISABLE_VOLTAGE)
        self.controlword(CW_FAULT_RESET)
        self.wait_state("SWITCH ON DISABLED")
        self.controlword(CW_DISABLE_VOLTAGE)

    def clear_fault(self, timeout_s: float | None = None) -> FaultReset:
        """Record what the fault is, then clear it (controlword fault reset).

        Only a drive in FAULT is touched: a rising edge of controlword bit 7,
        then disable voltage, and the statusword read back. A drive in any
        other state is left as it is.

        Parameters
        ----------
        timeout_s : float, optional
            How long to wait for SWITCH ON DISABLED, s (default: the link's timeout).

        Returns
        -------
        FaultReset
            The state before and after, the error code 0x603F (if the profile
            has it and the drive answers) and the EMCYs received on this link.
        """
        before = self.cia402_state
        code: int | None = None
        if self.has("error_code"):
            with contextlib.suppress(SdoError):
                code = int(self.read_raw("error_code"))
        faults = [f for f in self.faults if f.code != 0]
        problem = ""
        if before == "FAULT":
            try:
                self.controlword(CW_DISABLE_VOLTAGE)  # bit 7 low: the edge needs it
                self.controlword(CW_FAULT_RESET)
                self.wait_state("SWITCH ON DISABLED", timeout_s)
                self.controlword(CW_DISABLE_VOLTAGE)
            except DriveFaultError:
                problem = "the fault is still present (its cause remains)"
            except NodeNotFoundError:
                raise
            except DriveError as exc:
                problem = str(exc)
        after = self.cia402_state
        return FaultReset(
            state_before=before,
            state_after=after,
            error_code=code,
            error_text=emcy_text(code) if code else None,
            faults=faults,
            problem=problem,
        )

    def enable(self, mode: str) -> None:
        """Select ``mode`` and walk the state machine to OPERATION ENABLED."""
        if mode not in MODES:
            raise DriveError(f"unknown mode {mode!r}; use one of {', '.join(MODES)}")
        state = self.cia402_state
        if state == "FAULT":
            raise DriveFaultError(
                f"node {self.node_id} is in FAULT ({self.fault_text()}); reset the fault first"
            )
        self._download(self.profile.parameter("modes_of_operation"), MODES[mode])
        self._enabled_here = True  # from now on, close() releases only a confirmed disable
        if state != "OPERATION ENABLED":
            self.controlword(CW_SHUTDOWN)
            self.wait_state("READY TO SWITCH ON")
            self.controlword(CW_SWITCH_ON)
            self.wait_state("SWITCHED ON")
            self.controlword(CW_ENABLE_OPERATION)
            self.wait_state("OPERATION ENABLED")

    def disable(self) -> None:
        """Disable voltage: the drive goes to SWITCH ON DISABLED (no torque)."""
        self.controlword(CW_DISABLE_VOLTAGE)

    def quick_stop(self) -> None:
        """Quick stop command, then disable voltage."""
        try:
            self.controlword(CW_QUICK_STOP)
        finally:
            self.controlword(CW_DISABLE_VOLTAGE)

    # -- experiments ------------------------------------------------------------------------

    @contextlib.contextmanager
    def experiment(
        self,
        mode: str = "velocity",
        limits: SafetyLimits | None = None,
        *,
        max_lost_fraction: float = 0.01,
        lockstep: bool | None = None,
        reset_fault: bool = False,
        moving: bool = False,
    ) -> Iterator[Experiment]:
        """Enable the drive for an experiment; the only way to move the axis.

        Parameters
        ----------
        mode : {"velocity", "torque"}
            Cyclic synchronous velocity or torque mode.
        limits : SafetyLimits, optional
            Torque clamp and speed/travel windows (defaults: see SafetyLimits).
        max_lost_fraction : float
            Fail when more than this fraction of cycles is lost.
        lockstep : bool, optional
            Override the drive link's timing (default: :attr:`lockstep`).
        reset_fault : bool
            Clear a pending fault before enabling.
        moving : bool
            The axis may be turning: skip the at-rest check (only to brake it,
            :func:`drivers.cia402.experiment.brake_to_rest`).

        Yields
        ------
        Experiment
            Call :meth:`Experiment.run` (more than once if wanted).

        Notes
        -----
        On any exit the drive is stopped: a clean exit sends zero setpoints and
        disables; an exception, KeyboardInterrupt, EMCY or safety abort
        first sends a quick stop. The exception is re-raised.
        """
        self.check_single_master()  # before any SDO of ours can meet its responses
        if reset_fault and self.cia402_state == "FAULT":
            self.fault_reset()
        exp = Experiment(
            self,
            mode,
            limits or SafetyLimits(),
            max_lost_fraction=max_lost_fraction,
            lockstep=self.lockstep if lockstep is None else lockstep,
        )
        try:
            exp.prepare()
            self.check_single_master()
            if not moving:
                self.check_at_rest(exp.limits)
                self.rest_verdict = None  # it moves from here on
            self.enable(mode)
            yield exp
        except BaseException as exc:
            exp.shutdown(quick=True, cause=exc)
            raise
        exp.shutdown(quick=False)

    def check_single_master(self) -> None:
        """Refuse to go on when another SDO client or NMT master talks to the drive.

        Raises
        ------
        SecondMasterError
            Frames for the node that this host did not send were seen since
            connecting (SDO requests on 0x600+node, NMT commands), or the
            heartbeat of another consumer the drive watches; the message names them.
        """
        seen = list(self._master_watch.seen)
        if seen:
            raise SecondMasterError(
                f"another master is talking to node {self.node_id} on {self.channel_label}: "
                f"{'; '.join(seen[:3])}; stop it before enabling the drive (nothing was enabled)"
            )

    def check_at_rest(self, limits: SafetyLimits | None = None) -> float:
        """Refuse to enable an axis that still turns; return the measured speed, rad/s.

        One read decides, unless :attr:`rest_verdict` (a window judged by
        ``brake_to_rest`` in the last :data:`REST_VERDICT_S`) says the axis does not
        drift but rings: then a read inside that ring is at rest (a lightly
        damped mode rings for seconds; where one read lands on it is chance).

        Raises
        ------
        DriveError
            The measured speed is above :data:`REST_SPEED_RAD_S` (or 5% of the
            speed window, whichever is larger), and outside the ring of a recent
            verdict: the axis is coasting.
        """
        window = (limits or SafetyLimits()).speed_rad_s
        rest = max(REST_SPEED_RAD_S, 0.05 * window)
        speed = self.read(self.profile.signals["speed"])
        if abs(speed) <= rest:
            return speed
        verdict = self.rest_verdict
        if (
            verdict is not None
            and time.monotonic() - verdict.at_s <= scaled(REST_VERDICT_S)
            and abs(verdict.drift_rad_s) <= 0.5 * rest
            and verdict.ring_rad_s + abs(verdict.drift_rad_s) <= RING_WINDOW_FRACTION * window
            # The quick stop after the judgement may move it a little: half a rest more.
            and abs(speed - verdict.drift_rad_s) <= verdict.ring_rad_s + 0.5 * rest
        ):
            return speed
        how = f"; braked, it {verdict.describe()}" if verdict is not None else ""
        raise DriveError(
            f"the axis of node {self.node_id} is not at rest ({speed:.1f} rad/s, "
            f"at rest means below {rest:g} rad/s{how}): wait until it has stopped; "
            "the drive was not enabled"
        )
