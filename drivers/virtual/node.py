"""The virtual two-mass drive as a CANopen CiA 402 node on a python-can bus.

Usage (in-process, lockstep with the host)::

    from pathlib import Path
    import can
    from drivers.virtual.node import VirtualDrive, default_plant, load_plant

    bus = can.Bus(interface="virtual", channel="sim-1")   # the node's connection
    with VirtualDrive(bus, node_id=1, plant=load_plant("belt.toml"),
                      state_file=Path("drive.json")):
        host = can.Bus(interface="virtual", channel="sim-1")  # a second connection
        ...  # canopen Network(host) + RemoteNode(1, EDS_PATH): SDO, PDOs, SYNC

``VirtualDrive(bus, node_id=1, plant=None, state_file=None)`` takes a
python-can bus object that the caller created and still owns (``stop()``
does not shut it down); ``plant=None`` is :func:`default_plant` (paper.toml).
``start()`` sends the boot-up message and enters NMT pre-operational;
``stop()`` ends it; both are called by the context manager. The object
dictionary is :data:`EDS_PATH` (documented in OBJECTS.md).

Time advances only on SYNC, by the communication cycle period (0x1006), in
the thread that receives the SYNC (the notifier's, or the sender's on an
in-process link that delivers in the sender's thread): the synchronous TPDOs of sample
k are on the bus before the SYNC callback returns. The mechanics are never
readable over the bus.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import struct
import tempfile
import threading
import time
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from types import TracebackType
from typing import cast

import can
import canopen
from canopen.objectdictionary import ODRecord, ODVariable
from canopen.sdo import SdoAbortedError

from drivers.errors import BusError, DriveError, DriveStateFileError, ProfileError
from drivers.virtual import od as odmod
from drivers.virtual.families import FAMILIES, Family, firmware_specs
from drivers.virtual.firmware import (
    ERR_COMMUNICATION,
    ERR_HEARTBEAT,
    MODE_CST,
    MODE_CSV,
    Firmware,
)
from drivers.virtual.plant import PlantConfig, default_plant, load_plant
from drivers.virtual.state import Cia402StateMachine, State

__all__ = ["EDS_PATH", "VirtualDrive", "default_plant", "load_plant"]

logger = logging.getLogger(__name__)

EDS_PATH = Path(str(resources.files("drivers.virtual").joinpath("servotune-virtual.eds")))

SAVE_SIGNATURE = 0x65766173  # "save"
LOAD_SIGNATURE = 0x64616F6C  # "load"
STORED_INDICES = (
    0x1006,
    0x1016,
    0x1017,
    0x6072,
    0x6080,
    0x2000,
    0x2100,
    0x2101,
    0x2102,
    0x2103,
    0x2200,
)
NMT_PRE_OPERATIONAL = 127
NMT_OPERATIONAL = 5
NMT_STOPPED = 4
EMCY_PDO_LENGTH = 0x8210
QUICK_STOP_SPEED_RAD_S = 0.5
QUICK_STOP_STANDSTILL_S = 0.05
QUICK_STOP_MAX_S = 1.0
WATCHDOG_PERIOD_S = 0.005
#: The heartbeat watch looks every this fraction of the consumer time (at least every
#: WATCHDOG_PERIOD_S, at most every WATCHDOG_IDLE_S): a loss is seen at most 2 % late, and
#: a long consumer time (SERVOTUNE_TIME_SCALE) costs no 200 wake-ups a second, which an
#: emulated machine's drive needs for its SYNCs.
WATCHDOG_FRACTION = 0.02
WATCHDOG_IDLE_S = 0.1
#: CiA 301 EMCY "internal software": a drive thread could not go on.
ERR_INTERNAL_SOFTWARE = 0x6100
#: Consecutive failed watchdog rounds after which the watchdog faults the drive.
WATCHDOG_MAX_FAILURES = 3
NOTIFIER_CYCLE_S = 0.05  # how long stop() may wait for the receive thread
#: Linux's ``struct can_frame`` of a data frame with an 11-bit id: id, length, 2 pad bytes,
#: the DLC again (len8_dlc), 8 data bytes: python-can's build_can_frame's 16 bytes.
_CAN_FRAME = struct.Struct("=IB2xB8s")

_Getter = Callable[[], bytes]


class _Pdo:
    """One PDO's decoded communication and mapping parameters."""

    def __init__(self, cob_id: int, valid: bool, trans_type: int) -> None:
        self.cob_id = cob_id
        self.valid = valid
        self.trans_type = trans_type
        self.entries: list[tuple[int, int, int]] = []  # index, subindex, bits
        # Receive PDOs: the mapped variables, resolved once (None: not in the dictionary;
        # looked up again, and refused, when a frame arrives).
        self.variables: list[ODVariable | None] = []
        self.getters: list[_Getter] = []
        self.length = 0
        self.sync_count = 0


class VirtualDrive:
    """A CiA 402 servo drive with a two-mass plant behind it.

    Parameters
    ----------
    bus : can.BusABC
        The node's own bus connection (owned by the caller).
    node_id : int
        CANopen node id, 1..127.
    plant : PlantConfig, optional
        The mechanics; default :func:`default_plant`.
    state_file : pathlib.Path, optional
        Where "store parameters" (0x1010) writes and where start-up reads the
        stored objects. Without it, stored values live only in this object.
    emulate : str, optional
        Present a real drive family (a key of
        :data:`drivers.virtual.families.FAMILIES`): its identity, vendor objects and
        units, and its loop period, current-loop pole and delay where its profile
        states them as numbers.
    """

    def __init__(
        self,
        bus: can.BusABC,
        node_id: int = 1,
        plant: PlantConfig | None = None,
        state_file: Path | None = None,
        emulate: str | None = None,
    ) -> None:
        if not 1 <= node_id <= 127:
            raise DriveError(f"node id must be 1..127, got {node_id}")
        if emulate is not None and emulate not in FAMILIES:
            raise ProfileError(
                f"cannot emulate {emulate!r}: the families are {', '.join(sorted(FAMILIES))}"
            )
        self.family: Family | None = FAMILIES[emulate] if emulate is not None else None
        self.bus = bus
        self.node_id = node_id
        plant = plant if plant is not None else default_plant()
        if self.family is not None and self.family.loop:
            loop = dict(self.family.loop)
            if "computation_delay_samples" in loop:
                loop["computation_delay_samples"] = int(loop["computation_delay_samples"])
            plant = dataclasses.replace(plant, **loop)  # type: ignore[arg-type]
        self.plant = plant
        self.state_file = Path(state_file) if state_file is not None else None
        self._stored_memory: dict[str, str] = {}
        self._lock = threading.RLock()
        self._network: canopen.Network | None = None
        self._send_tpdo: Callable[[int, bytes], None] = lambda cob_id, data: None
        self._watchdog: threading.Thread | None = None
        #: Why the bus failed under the node (``None`` while it works).
        self.bus_error: Exception | None = None
        self._stop_event = threading.Event()
        self.sync_count = 0
        self._build()

    # -- construction and reset ------------------------------------------------------------------
    def _build(self) -> None:
        self.fw = Firmware(self.plant)
        self.cia402 = Cia402StateMachine()
        od = canopen.import_od(str(EDS_PATH), self.node_id)
        self._params = dict(odmod.FIRMWARE_PARAMS)
        self._stored_indices: tuple[int, ...] = STORED_INDICES
        if self.family is not None:
            self._emulate(od, self.family)
        self._fit_cycle_default(od)
        self.local = canopen.LocalNode(self.node_id, od)
        self.od = self.local.object_dictionary
        self.local.add_read_callback(self._on_read)
        self.local.add_write_callback(self._on_write)
        # Routed through the node: NMT resets need the node's own reset, and a
        # stopped node answers no SDO (CiA 301). LocalNode subscribes these attributes.
        self.local.nmt.on_command = self._on_nmt_command  # type: ignore[method-assign]
        self.local.sdo.on_request = self._sdo_gate(self.local.sdo.on_request)  # type: ignore[method-assign]
        self._error_code = 0
        self._quick_stop_s = self._standstill_s = 0.0
        self._pending: dict[int, bytes] = {}
        self._live = self._live_getters()
        self._hb_last: float | None = None
        self._hb_time_s = 0.0
        self._hb_cob_id = -1
        self._sync_cob_id = 0x80
        self._cycle_periods = 8
        self._rpdos: list[_Pdo] = []
        self._tpdos: list[_Pdo] = []
        self._rpdo_by_cob: dict[int, _Pdo] = {}
        self._pdo_dirty = False
        self._apply_defaults(communication=True, application=True)

    def _emulate(self, od: canopen.ObjectDictionary, family: Family) -> None:
        """Turn the virtual drive's dictionary into the family's (identity, vendor objects)."""
        gone = [i for i in od.indices if 0x2000 <= i < 0x6000 or i in family.removed_standard]
        for index in gone:
            obj = od.indices.pop(index)
            od.names.pop(obj.name, None)
        for map_index in (*range(0x1600, 0x1604), *range(0x1A00, 0x1A04)):
            mapping = od.indices.get(map_index)
            if not isinstance(mapping, ODRecord):
                continue
            entries = [int(mapping[sub].default or 0) for sub in range(1, 9) if sub in mapping]
            if any(0x2000 <= e >> 16 < 0x6000 for e in entries):
                mapping[0].default = 0  # a default mapping of a removed object: none
        identity = od[0x1018]
        assert isinstance(identity, ODRecord)
        for sub, value in ((1, family.vendor_id), (2, family.product_code), (3, family.revision)):
            identity[sub].default = value
        device_type = od[0x1000]
        assert isinstance(device_type, ODVariable)
        device_type.default = family.device_type
        if family.cycle_period_us is not None:
            cycle = od[0x1006]
            assert isinstance(cycle, ODVariable)
            cycle.default = family.cycle_period_us
        constants = family.constants_for(self.plant.rated_torque_nm, self.plant.control_period_s)
        kp, ki = family.default_gains or (self.fw.kp, self.fw.ki)
        if self.plant.speed_kp is not None:
            kp = self.plant.speed_kp
        if self.plant.speed_ki is not None:
            ki = self.plant.speed_ki
        gains = family.gains_to_raw(kp, ki, family.torque_constant_nm_per_a)
        records: dict[int, ODRecord] = {}
        for obj in family.objects:
            key = (obj.index, obj.subindex)
            var = ODVariable(obj.name, obj.index, obj.subindex)
            var.data_type = obj.data_type
            var.access_type = obj.access
            default = gains.get(key, constants.get(key, obj.default))
            var.default = float(default) if obj.data_type == 0x08 else round(default)  # type: ignore[assignment]
            if obj.subindex == 0:
                od.add_object(var)
                continue
            record = records.get(obj.index)
            if record is None:
                record = ODRecord(f"0x{obj.index:04X}", obj.index)
                top = ODVariable("Highest sub-index supported", obj.index, 0)
                top.data_type, top.access_type, top.default = 0x05, "ro", 0
                record.add_member(top)
                records[obj.index] = record
                od.add_object(record)
            record.add_member(var)
            record[0].default = max(int(record[0].default or 0), obj.subindex)
        self._params = {k: v for k, v in self._params.items() if k[0] < 0x2000 or k[0] >= 0x6000}
        self._params.update(firmware_specs(family))
        self._stored_indices = tuple(
            [i for i in STORED_INDICES if i < 0x2000 or i >= 0x6000]
            + sorted({o.index for o in family.objects if o.access == "rw"})
        )

    def _apply_defaults(self, communication: bool, application: bool) -> None:
        """Set objects to EDS defaults, the plant's values, then the stored values.

        ``communication`` covers 0x1000-0x1FFF, ``application`` the rest (CiA 301
        reset communication / reset node).
        """

        def in_scope(index: int) -> bool:
            return communication if index < 0x2000 else application

        store = self.local.data_store
        for index in [i for i in store if in_scope(i)]:
            del store[index]
        cfg = self.plant
        if application:
            self._put(
                0x6072, 0, odmod.clamp_int(cfg.torque_limit_nm / cfg.rated_torque_nm * 1e3, 6)
            )
            if self.family is None:
                self._put(0x2200, 0, 1 if cfg.feedback == "load" else 0)
                if cfg.speed_kp is not None:
                    self._put(0x2000, 1, cfg.speed_kp)
                if cfg.speed_ki is not None:
                    self._put(0x2000, 2, cfg.speed_ki)
            for (index, sub), spec in self._params.items():
                var = self._var(index, sub)
                spec.apply(self.fw, odmod.decode(var.data_type, self.local.get_data(index, sub)))
            self.fw.mode = MODE_CSV
        for key, hexdata in self._load_stored().items():
            index, sub = (int(part, 16) for part in key.split(":"))
            if not in_scope(index):
                continue
            try:
                var = self._var(index, sub)
                raw = bytes.fromhex(hexdata)
                if not var.writable or 8 * len(raw) != len(var):
                    continue
                self._write(index, sub, var, raw)
            except (KeyError, ValueError, SdoAbortedError):
                continue  # a stored value this firmware no longer accepts: keep the default
            store.setdefault(index, {})[sub] = raw
        self._apply_communication()
        self._rebuild_pdos()

    def _apply_communication(self) -> None:
        self._sync_cob_id = self._u32(0x1005, 0) & 0x7FF
        self._cycle_periods = self._periods_of(self._u32(0x1006, 0))
        self._set_consumer(self._u32(0x1016, 1))

    def _var(self, index: int, sub: int) -> ODVariable:
        obj = self.od[index]
        var = obj if isinstance(obj, ODVariable) else obj[sub]
        assert isinstance(var, ODVariable) and var.data_type is not None
        return var

    def _put(self, index: int, sub: int, value: int | float) -> None:
        var = self._var(index, sub)
        self.local.data_store.setdefault(index, {})[sub] = var.encode_raw(value)

    def _u32(self, index: int, sub: int) -> int:
        return int(struct.unpack("<I", self.local.get_data(index, sub))[0])

    def _periods_of(self, cycle_us: int) -> int:
        return round(cycle_us * 1e-6 / self.plant.control_period_s)

    # -- start / stop ----------------------------------------------------------------------------
    def start(self) -> VirtualDrive:
        """Join the bus: boot-up message, NMT pre-operational, heartbeat producer."""
        if self._network is not None:
            return self
        network = canopen.Network(self.bus)
        network.NOTIFIER_CYCLE = NOTIFIER_CYCLE_S
        network.listeners.insert(0, _Listener(self))  # type: ignore[arg-type]
        network.add_node(self.local)
        try:
            network.connect()
        except can.CanError as exc:
            raise BusError(f"cannot listen on the bus: {exc}") from exc
        # A bus that delivers in the sender's thread (drivers.bus.InProcessBus, the
        # in-process --sim link) hands frames straight to the notifier's listeners.
        attach = getattr(self.bus, "attach", None)
        if callable(attach) and network.notifier is not None:
            attach(network.notifier)
        self._network = network
        self._send_tpdo = self._tpdo_sender(network)
        self._boot()
        self._stop_event.clear()
        self._watchdog = threading.Thread(
            target=self._watch, name=f"virtual-drive-{self.node_id}-heartbeat", daemon=True
        )
        self._watchdog.start()
        return self

    def _tpdo_sender(self, network: canopen.Network) -> Callable[[int, bytes], None]:
        """How the synchronous TPDOs go out: ``send(cob_id, data)``.

        On SocketCAN straight into the bus's raw socket: python-can's send builds each
        frame in Python, with a logger look-up, and canopen's adds a lock and a check
        around it; in the emulated VM those two TPDOs cost more than the rest of a SYNC.
        The in-process --sim link takes them as data (its ``send_data``: no
        :class:`can.Message` built to be copied). Every other bus goes through canopen.
        """
        send_data = getattr(self.bus, "send_data", None)
        if callable(send_data):
            return cast(Callable[[int, bytes], None], send_data)
        sock = getattr(self.bus, "socket", None)
        if type(self.bus).__name__ != "SocketcanBus" or sock is None:
            return network.send_message
        pack, send = _CAN_FRAME.pack, sock.send

        def send_raw(cob_id: int, data: bytes) -> None:
            n = len(data)
            send(pack(cob_id, n, n, data))

        return send_raw

    def _boot(self) -> None:
        assert self._network is not None
        self._network.send_message(0x700 + self.node_id, b"\x00")
        nmt = self.local.nmt
        nmt._state = NMT_PRE_OPERATIONAL
        nmt.start_heartbeat(struct.unpack("<H", self.local.get_data(0x1017, 0))[0])

    def stop(self) -> None:
        """Leave the bus (the bus itself stays open)."""
        network, self._network = self._network, None
        if network is None:
            return
        self._stop_event.set()
        if self._watchdog is not None:
            self._watchdog.join(timeout=1.0)
            self._watchdog = None
        self.local.nmt.stop_heartbeat()
        if network.notifier is not None:
            network.notifier.stop(1.0)
        self.local.remove_network()

    def __enter__(self) -> VirtualDrive:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def on_bus_lost(self, exc: Exception) -> None:
        """The bus failed under the node: remember why, and fault (torque off)."""
        if self.bus_error is None:
            self.bus_error = exc
            logger.error("virtual drive: the bus failed: %s", exc)
            self._fault(ERR_COMMUNICATION)

    # -- status for the CLI and tests ------------------------------------------------------------
    @property
    def nmt_state(self) -> str:
        """NMT state name (``PRE-OPERATIONAL``, ``OPERATIONAL``, ...)."""
        return self.local.nmt.state

    @property
    def state(self) -> State:
        """CiA 402 state."""
        return self.cia402.state

    @property
    def time_s(self) -> float:
        """Simulated time since start, s."""
        return self.fw.time_s

    # -- message dispatch (notifier thread) ------------------------------------------------------
    def on_message(self, msg: can.Message) -> None:
        """Handle SYNC, RPDO, NMT and heartbeat frames (SDO goes through canopen)."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        can_id = msg.arbitration_id
        if self._pdo_dirty:
            with self._lock:
                self._rebuild_pdos()
        if can_id == self._sync_cob_id:
            try:
                self._on_sync()
            except Exception as exc:
                # Half a cycle done: the drive cannot know what it applied. Torque off.
                _log_failure("SYNC handling failed; faulting the drive", exc)
                with self._lock:
                    self._fault(ERR_INTERNAL_SOFTWARE)
        elif can_id == self._hb_cob_id:
            self._hb_last = time.monotonic()
        elif can_id in self._rpdo_by_cob:
            self._on_rpdo(can_id, bytes(msg.data))

    def _sdo_gate(self, on_request: Callable[[int, bytes, float], None]) -> Callable[..., None]:
        def gated(can_id: int, data: bytes, timestamp: float) -> None:
            if self.local.nmt._state != NMT_STOPPED:
                on_request(can_id, data, timestamp)

        return gated

    def _on_nmt_command(self, can_id: int, data: bytes, timestamp: float) -> None:
        if len(data) < 2 or data[1] not in (0, self.node_id):
            return
        command = data[0]
        with self._lock:
            nmt = self.local.nmt
            if command == 1:
                nmt._state = NMT_OPERATIONAL
            elif command == 2:
                nmt._state = NMT_STOPPED
            elif command == 0x80:
                nmt._state = NMT_PRE_OPERATIONAL
            elif command in (0x81, 0x82):
                self._reset(application=command == 0x81)
                return
            else:
                return
            if nmt._state != NMT_OPERATIONAL:
                self._pending.clear()
            nmt.update_heartbeat()

    def _reset(self, application: bool) -> None:
        self.local.nmt.stop_heartbeat()
        if application:
            self.cia402 = Cia402StateMachine()
            self.fw.set_operation(0)
            self.fw.reset_setpoints()
            self.fw.trip_code = None
        self._pending.clear()
        self._apply_defaults(communication=True, application=application)
        self._boot()

    def _on_rpdo(self, cob_id: int, data: bytes) -> None:
        with self._lock:
            if self.local.nmt._state != NMT_OPERATIONAL:
                return
            pdo = self._rpdo_by_cob.get(cob_id)
            if pdo is None:
                return
            if len(data) < pdo.length:
                self._emcy(EMCY_PDO_LENGTH)
                return
            if pdo.trans_type >= 254:
                self._write_pdo(pdo, data)
            else:
                self._pending[cob_id] = data

    def _on_sync(self) -> None:
        with self._lock:
            if self._pending:
                for pdo in self._rpdos:
                    data = self._pending.pop(pdo.cob_id, None)
                    if data is not None:
                        self._write_pdo(pdo, data)
            fw = self.fw
            fw.begin_cycle()
            if fw.trip_code is not None:
                self._fault(fw.trip_code)
            self.sync_count += 1
            if self.local.nmt._state == NMT_OPERATIONAL and self._network is not None:
                send = self._send_tpdo
                for pdo in self._tpdos:
                    pdo.sync_count += 1
                    if pdo.sync_count >= pdo.trans_type:
                        pdo.sync_count = 0
                        send(pdo.cob_id, b"".join([g() for g in pdo.getters]))
            fw.finish_cycle(self._cycle_periods)
            if fw.trip_code is not None:
                self._fault(fw.trip_code)
            elif self.cia402.state is State.QUICK_STOP_ACTIVE:
                cycle_s = self._cycle_periods * fw.period_s
                self._quick_stop_s += cycle_s
                if abs(fw.speed_meas_rad_s) < QUICK_STOP_SPEED_RAD_S:
                    self._standstill_s += cycle_s
                else:
                    self._standstill_s = 0.0
                if (
                    self._standstill_s >= QUICK_STOP_STANDSTILL_S
                    or self._quick_stop_s > QUICK_STOP_MAX_S
                ):
                    self.cia402.quick_stop_done()
                    self._sync_operation()

    # -- heartbeat consumer ----------------------------------------------------------------------
    def _set_consumer(self, value: int) -> None:
        host = (value >> 16) & 0xFF
        self._hb_time_s = (value & 0xFFFF) / 1000.0
        self._hb_cob_id = 0x700 + host if self._hb_time_s > 0 and 1 <= host <= 127 else -1
        self._hb_last = None

    def _watch(self) -> None:
        """Heartbeat consumer thread: survives every exception (it is the host-loss guard)."""
        failures = 0
        while not self._stop_event.wait(self._watch_period_s()):
            try:
                self._watch_once()
                failures = 0
            except Exception as exc:
                failures += 1
                _log_failure("heartbeat watchdog round failed", exc)
                if failures >= WATCHDOG_MAX_FAILURES:
                    # Watching no longer works: a drive that cannot watch its host stops.
                    with contextlib.suppress(Exception):
                        with self._lock:
                            self._fault(ERR_INTERNAL_SOFTWARE, emcy=False)
                        self._send_emcy(ERR_INTERNAL_SOFTWARE)
                    failures = 0

    def _watch_period_s(self) -> float:
        """How long the heartbeat watch sleeps between looks, s."""
        if self._hb_cob_id < 0:
            return WATCHDOG_IDLE_S  # nothing watched: a consumer set later waits this long
        return min(WATCHDOG_IDLE_S, max(WATCHDOG_PERIOD_S, WATCHDOG_FRACTION * self._hb_time_s))

    def _watch_once(self) -> None:
        last = self._hb_last
        if last is None or self._hb_cob_id < 0:
            return
        if time.monotonic() - last > self._hb_time_s:
            with self._lock:
                tripped = self._hb_last == last  # no heartbeat arrived meanwhile
                if tripped:
                    self._hb_last = None  # monitoring restarts with the next heartbeat
                    self._fault(ERR_HEARTBEAT, emcy=False)
            # The EMCY goes out after the node's lock is released: a host thread may hold
            # the in-process bus's delivery lock while it waits for the node's (an RPDO),
            # and sending under the node's lock would wait for it the other way round.
            if tripped:
                self._send_emcy(ERR_HEARTBEAT)

    # -- faults ----------------------------------------------------------------------------------
    def _fault(self, code: int, *, emcy: bool = True) -> None:
        """Torque off and FAULT first, then the EMCY (whose send may fail).

        ``emcy=False`` leaves the EMCY to the caller (:meth:`_send_emcy`), for a thread
        that holds the node's lock but not the bus's: it sends it once it has let go.
        """
        self.fw.trip_code = None
        self.fw.set_operation(0)
        self.cia402.fault()
        self._error_code = code
        if emcy:
            self._send_emcy(code)

    def _send_emcy(self, code: int) -> None:
        try:
            self._emcy(code)
        except Exception as exc:  # the state is what counts; the host reads 0x603F
            logger.error("virtual drive: EMCY 0x%04X could not be sent: %s", code, exc)

    def _emcy(self, code: int) -> None:
        if self._network is not None:
            self.local.emcy.send(code, self._error_register())

    def _error_register(self) -> int:
        return 0x01 if self.cia402.state is State.FAULT else 0x00

    def _sync_operation(self) -> None:
        s = self.cia402.state
        if s is State.OPERATION_ENABLED:
            self.fw.set_operation(1)
        elif s is State.QUICK_STOP_ACTIVE:
            if self.fw.operation != 2:
                self._quick_stop_s = self._standstill_s = 0.0
            self.fw.set_operation(2)
        else:
            self.fw.set_operation(0)

    def _controlword(self, word: int) -> None:
        before = self.cia402.state
        after = self.cia402.on_controlword(word)
        if before is State.FAULT and after is not State.FAULT and self._network is not None:
            self.local.emcy.reset(0)
        self._sync_operation()

    # -- object dictionary callbacks -------------------------------------------------------------
    def _on_read(self, index: int, subindex: int, od: ODVariable) -> int | float | None:
        getter = self._live.get(index)
        return getter() if getter is not None else None

    def _live_getters(self) -> dict[int, Callable[[], int | float]]:
        fw, cfg = self.fw, self.plant
        return {
            0x1001: self._error_register,
            0x1010: lambda: 1,
            0x1011: lambda: 1,
            0x603F: lambda: self._error_code,
            0x6041: lambda: self.cia402.statusword(fw.limit_active),
            0x6061: lambda: fw.mode,
            0x6064: lambda: _wrap_i32(fw.position_rad * 1e3),
            0x606C: lambda: odmod.clamp_int(fw.speed_meas_rad_s * 1e3, 4),
            0x6074: lambda: odmod.clamp_int(fw.demand_nm / cfg.rated_torque_nm * 1e3, 3),
            0x6076: lambda: odmod.clamp_int(cfg.rated_torque_nm * 1e3, 7),
            0x2001: lambda: odmod.clamp_int(cfg.control_period_s * 1e9, 7),
            0x2002: lambda: cfg.current_loop_pole_rad_s,
            0x2003: lambda: cfg.computation_delay_samples,
            0x2004: lambda: odmod.clamp_int(fw.demand_nm * 1e6, 4),
            0x2201: lambda: odmod.clamp_int(fw.load_speed_meas_rad_s * 1e3, 4),
            0x2203: lambda: odmod.clamp_int(fw.motor_speed_meas_rad_s * 1e3, 4),
        }

    def _on_write(self, index: int, subindex: int, od: ODVariable, data: bytes) -> None:
        with self._lock:
            self._write(index, subindex, od, bytes(data))

    def _write(self, index: int, sub: int, var: ODVariable, data: bytes) -> None:
        """Check and apply one write (SDO or PDO); raise SdoAbortedError to refuse it."""
        spec = self._params.get((index, sub))
        if spec is not None:
            value = odmod.decode(var.data_type, data)
            code = spec.check(self.fw, value)
            if code is not None:
                raise SdoAbortedError(code)
            spec.apply(self.fw, value)
            return
        if var.data_type is None or var.data_type not in odmod.TYPE_FORMATS:
            return
        value_i = int(odmod.decode(var.data_type, data))
        if index == 0x6040:
            self._controlword(value_i)
        elif index == 0x6060:
            if value_i not in (MODE_CSV, MODE_CST):
                raise SdoAbortedError(odmod.ABORT_VALUE_RANGE)
            if value_i != self.fw.mode:
                self.fw.mode = value_i
                if self.fw.operation:
                    self.fw.set_operation(0)
                    self._sync_operation()
        elif index == 0x1005:
            self._sync_cob_id = value_i & 0x7FF
        elif index == 0x1006:
            self._check_cycle(value_i)
            self._cycle_periods = self._periods_of(value_i)
        elif index == 0x1016:
            self._set_consumer(value_i)
        elif index == 0x1010:
            if value_i != SAVE_SIGNATURE:
                raise SdoAbortedError(odmod.ABORT_CANNOT_STORE)
            self._store()
        elif index == 0x1011:
            if value_i != LOAD_SIGNATURE:
                raise SdoAbortedError(odmod.ABORT_CANNOT_STORE)
            self._clear_store()
        elif 0x1400 <= index <= 0x1BFF:
            if index & 0x0200 and sub == 0:  # a mapping object: its number of entries
                self._check_mapping(index, value_i)
            self._pdo_dirty = True

    def _fit_cycle_default(self, od: canopen.ObjectDictionary) -> None:
        """Make the default SYNC period (0x1006) one this drive accepts.

        A whole number, at least one, of its control periods: the EDS's 1 ms is none
        for a 2 ms or a 0.3 ms drive, and a host restoring it after an experiment
        would be refused.
        """
        cycle = od[0x1006]
        assert isinstance(cycle, ODVariable)
        period_us = self.plant.control_period_s * 1e6
        n = int(cycle.default or 0) / period_us
        if n < 1.0 - 1e-9 or abs(n - round(n)) > 1e-6:
            cycle.default = round(max(1, math.ceil(n - 1e-6)) * period_us)

    def _check_cycle(self, cycle_us: int) -> None:
        period_us = self.plant.control_period_s * 1e6
        if cycle_us < period_us - 1e-9:
            raise SdoAbortedError(odmod.ABORT_VALUE_TOO_LOW)
        if cycle_us > 100_000:
            raise SdoAbortedError(odmod.ABORT_VALUE_TOO_HIGH)
        n = cycle_us / period_us
        if abs(n - round(n)) > 1e-6:
            raise SdoAbortedError(odmod.ABORT_VALUE_RANGE)

    def _check_mapping(self, map_index: int, count: int) -> None:
        if count > 8:
            raise SdoAbortedError(odmod.ABORT_VALUE_TOO_HIGH)
        receive = map_index < 0x1A00
        bits = 0
        for sub in range(1, count + 1):
            entry = self._u32(map_index, sub)
            index, subindex, length = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
            try:
                var = self._var(index, subindex)
            except KeyError:
                raise SdoAbortedError(odmod.ABORT_NOT_MAPPABLE) from None
            usable = var.writable if receive else var.readable
            if not (var.pdo_mappable and usable and len(var) == length):
                raise SdoAbortedError(odmod.ABORT_NOT_MAPPABLE)
            bits += length
        if bits > 64:
            raise SdoAbortedError(odmod.ABORT_PDO_TOO_LONG)

    # -- PDOs ------------------------------------------------------------------------------------
    def _rebuild_pdos(self) -> None:
        self._rpdos = [p for p in (self._read_pdo(0x1400 + n, True) for n in range(4)) if p]
        self._tpdos = [p for p in (self._read_pdo(0x1800 + n, False) for n in range(4)) if p]
        self._rpdo_by_cob = {p.cob_id: p for p in self._rpdos}
        self._pdo_dirty = False

    def _read_pdo(self, com_index: int, receive: bool) -> _Pdo | None:
        cob = self._u32(com_index, 1)
        trans = self.local.get_data(com_index, 2)[0]
        pdo = _Pdo(cob & 0x7FF, not cob & 0x80000000, trans)
        if not pdo.valid or (not receive and not 1 <= trans <= 240):
            return None
        map_index = com_index + 0x200
        for sub in range(1, self.local.get_data(map_index, 0)[0] + 1):
            entry = self._u32(map_index, sub)
            index, subindex, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
            pdo.entries.append((index, subindex, bits))
            pdo.length += bits // 8
            if receive:
                try:
                    pdo.variables.append(self._var(index, subindex))
                except (KeyError, AssertionError):
                    pdo.variables.append(None)
            else:
                pdo.getters.append(self._getter(index, subindex))
        return pdo

    def _getter(self, index: int, subindex: int) -> _Getter:
        data_type = self._var(index, subindex).data_type
        live = self._live.get(index)
        if live is None or data_type is None:
            return lambda: self.local.get_data(index, subindex)
        fmt = struct.Struct(odmod.TYPE_FORMATS[data_type])
        pack = fmt.pack
        return lambda: pack(live())

    def _write_pdo(self, pdo: _Pdo, data: bytes) -> None:
        offset = 0
        store = self.local.data_store
        for (index, sub, bits), var in zip(pdo.entries, pdo.variables, strict=True):
            n = bits // 8
            raw = data[offset : offset + n]
            offset += n
            try:
                self._write(index, sub, var if var is not None else self._var(index, sub), raw)
            except SdoAbortedError:
                continue  # out of range: a PDO cannot be refused, the value is ignored
            store.setdefault(index, {})[sub] = raw

    # -- store / restore -------------------------------------------------------------------------
    def _store(self) -> None:
        values: dict[str, str] = {}
        for index in self._stored_indices:
            obj = self.od[index]
            subs = [obj] if isinstance(obj, ODVariable) else list(obj.values())
            for var in subs:
                if isinstance(var, ODVariable) and var.writable:
                    values[f"{index:04X}:{var.subindex:02X}"] = self.local.get_data(
                        index, var.subindex
                    ).hex()
        if self.state_file is not None:
            try:
                write_atomically(self.state_file, json.dumps(values, indent=1).encode("utf-8"))
            except OSError as exc:
                raise SdoAbortedError(odmod.ABORT_CANNOT_STORE) from exc
        self._stored_memory = values

    def _clear_store(self) -> None:
        self._stored_memory = {}
        if self.state_file is not None and self.state_file.exists():
            try:
                self.state_file.unlink()
            except OSError as exc:
                raise SdoAbortedError(odmod.ABORT_CANNOT_STORE) from exc

    def _load_stored(self) -> dict[str, str]:
        path = self.state_file
        if path is None or not path.exists():
            return dict(self._stored_memory)
        fix = "delete it to start from the defaults, or restore it from a backup"
        try:
            data = json.loads(path.read_bytes().decode("utf-8"))
        except OSError as exc:
            raise DriveStateFileError(
                f"state file {path} cannot be read: {exc.strerror or exc}"
            ) from None
        except ValueError as exc:  # JSONDecodeError and UnicodeDecodeError
            what = "is empty" if path.stat().st_size == 0 else f"is not valid JSON ({exc})"
            raise DriveStateFileError(f"state file {path} {what}; {fix}") from None
        if not isinstance(data, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in data.items()
        ):
            raise DriveStateFileError(
                f"state file {path} is not a JSON object of object -> hex data; {fix}"
            )
        return dict(data)


def write_atomically(path: Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` so that a crash leaves the old or the new file.

    Write a temporary file in the same directory, fsync it, rename it over
    ``path`` (:func:`os.replace`), then fsync the directory so that the rename
    itself is on disk.

    Raises
    ------
    OSError
        Writing failed (disk full, no permission); ``path`` is unchanged.
    """
    folder = path.parent
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as tmp:
            tmp.write(data)
            tmp.flush()
            os.fsync(tmp.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp_name)
        raise
    with contextlib.suppress(OSError):  # not every file system can open a directory
        dir_fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


def _wrap_i32(value: float) -> int:
    n = math.floor(value + 0.5)
    return (n + 2**31) % 2**32 - 2**31


def _log_failure(what: str, exc: Exception) -> None:
    """One line for a failure the drive survives; the traceback only when debugging."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    logger.error("virtual drive: %s: %s", what, text)
    logger.debug("virtual drive: %s", what, exc_info=exc)


class _Listener(can.Listener):
    """Feeds every received frame to the drive before canopen sees it."""

    def __init__(self, drive: VirtualDrive) -> None:
        self._drive = drive

    def on_message_received(self, msg: can.Message) -> None:
        try:
            self._drive.on_message(msg)
        except Exception as exc:  # an exception here would end the notifier thread
            _log_failure(f"frame 0x{msg.arbitration_id:X} not handled", exc)

    def on_error(self, exc: Exception) -> None:
        # The bus itself failed (a bus server gone, an interface down): the receive
        # thread keeps trying; note it once and stop sending torque.
        self._drive.on_bus_lost(exc)
        time.sleep(NOTIFIER_CYCLE_S)  # the receive thread retries at once: do not spin

    def stop(self) -> None:
        """Nothing to release."""
