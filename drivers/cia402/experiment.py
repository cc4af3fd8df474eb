"""Experiments: setpoints out in RPDOs, samples in from TPDOs, one pair per SYNC cycle.

Use it only through :meth:`drivers.cia402.Drive.experiment`, which enables the
drive and guarantees quick stop and disable on every way out.

Two timings. *Lockstep* (in-process virtual drive): the host sends the
cycle's RPDOs, one SYNC, and waits for all of the cycle's TPDOs before the
next; nothing is lost unless a frame is. *Fixed period* (real or remote bus):
SYNC runs from ``send_periodic`` at the drive's cycle period; on each
cycle's first TPDO the host sends the next setpoints, and since it cannot
know which SYNC latched them the drive echoes the setpoints it applied in its
TPDOs and those become the capture's inputs.
"""

from __future__ import annotations

import collections
import contextlib
import math
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

import can
import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.capture import Capture
from drivers.cia402.states import (
    CW_DISABLE_VOLTAGE,
    CW_QUICK_STOP,
    SW_FAULT,
    Fault,
    state_from_statusword,
)
from drivers.errors import (
    BusError,
    DriveError,
    DriveFaultError,
    DriveStateUnknownError,
    ExperimentError,
    LimitsError,
    NodeNotFoundError,
    RunawayError,
    SafetyAbortError,
    SdoError,
)
from drivers.profile import Parameter
from drivers.timing import scaled

if TYPE_CHECKING:
    import canopen

    from drivers.cia402.drive import Drive

#: Statusword bits.
SW_OPERATION_ENABLED_MASK, SW_OPERATION_ENABLED = 0x6F, 0x27
PDO_BITS = 64
N_PDOS = 4
#: Every time-out below is applied times drivers.timing.time_scale() (1 unless the machine is
#: slow, e.g. emulated).
#: Lockstep: the drive answers each SYNC before the next is sent. A cycle whose answer is
#: incomplete after LOCKSTEP_TIMEOUT_S, and still after LOCKSTEP_LATE_S more, is lost; one
#: with no answer at all is waited for up to LOCKSTEP_STALL_S (a loaded machine makes the
#: drive late, and a late answer must never be taken for the next cycle's).
LOCKSTEP_TIMEOUT_S = 0.1
LOCKSTEP_LATE_S = 0.5
LOCKSTEP_STALL_S = 1.0
SYNC_COB_ID = 0x80
#: Fixed period with SYNC echo: a SYNC without TPDOs after this many periods is lost.
LATE_AFTER_PERIODS = 50
LATE_AFTER_MIN_S = 0.25
#: Fixed period with SYNC echo: an answer later than this fraction of that bound means
#: the drive falls behind the SYNC (it stops the run before answers would count as lost).
BEHIND_FRACTION = 0.8
#: Fixed period: a drive that fell behind (by more than this many periods) has SYNCs
#: queued; the stop halts SYNC (its SDO answers wait behind them) and waits up to this
#: many times that backlog longer for each SDO answer (a drive that falls behind takes
#: longer than a period per SYNC: the emulated one up to about 8).
BACKLOG_PERIODS = 5
BACKLOG_DRAIN_FACTOR = 10.0
#: Fixed period with SYNC echo: the host handles the bus's frames at most this much later
#: than they came, s (each SYNC echo's time stamp against this machine's clock, measured
#: from the smallest such delay of the run: the bus's clock need not agree). Later, its
#: safety checks are as late: the run stops (a host too slow or too busy for the SYNC
#: period, as the emulated one of tests/vm can be), and the stop handles that backlog as
#: a drive's.
HOST_BEHIND_S = 1.0
#: A drive behind the SYNC has worked through its queue when every SYNC is answered and
#: no frame came for this long after SYNC stopped, s.
DRAINED_QUIET_S = 0.05
#: How long a quick stop may take before the drive is disabled anyway, s.
QUICK_STOP_WAIT_S = 1.5
#: SDO response timeout while stopping, s (canopen's default is 0.3 s).
SHUTDOWN_SDO_TIMEOUT_S = 1.0
#: Fixed period: no cycle at all for this long means the bus or the drive is gone.
STALL_TIMEOUT_S = 0.5
#: Cycles per block handed to ``run(on_block=...)`` (0.25 s at 1 kHz).
BLOCK_CYCLES = 250

#: ``on_block`` callback: one block of samples, signal name -> array of the block's cycles.
BlockCallback = Callable[[dict[str, NDArray[Any]]], None]
#: States in which the drive produces no torque: a stop is confirmed when it reads one.
TORQUE_OFF_STATES = ("SWITCH ON DISABLED", "FAULT")
#: An axis slower than this is "at rest" for starting an experiment, rad/s (above
#: a speed sensor's quantisation and noise, far below any excitation).
REST_SPEED_RAD_S = 2.0
#: Default bound of the torque demand, fraction of rated torque. The loop's own
#: reaction adds to an injected torque (the sensitivity peak, 2..3 near the
#: crossover), so the demand of an excitation at 5..10 % of rated reaches
#: about three times that; the bound leaves it room without saturating.
DEFAULT_TORQUE_FRACTION = 0.3
#: The measured torque demand may exceed the clamp by this fraction (plus two
#: per mille of rated torque, the resolution of 0x6072/0x6074) before the host stops.
TORQUE_CHECK_TOLERANCE = 0.02
#: SDO aborts that mean "the drive has no such object" (CiA 301).
NO_OBJECT_ABORTS = (0x06020000, 0x06090011)
#: A run must move the axis at least this far for the speed/position scale check, rad.
MIN_SCALE_CHECK_TRAVEL_RAD = 0.5


@dataclass(frozen=True)
class SafetyLimits:
    """Windows an experiment must stay inside; leaving one ends it with a quick stop.

    Attributes
    ----------
    torque_nm : float or None
        Bound of the torque demand, N m (``None``: :data:`DEFAULT_TORQUE_FRACTION`
        of the drive's rated torque). The drive's max torque (0x6072) is set to
        it for the experiment and restored afterwards, the host stops the
        experiment when the measured demand is above it, and the torque offset
        and target torque sent are clamped to it.
    speed_rad_s : float
        Largest measured speed magnitude allowed, rad/s (default 60 rad/s,
        about 570 r/min).
    travel_rad : float or None
        Largest distance from the start position, rad (default 10 turns;
        ``None`` for no travel limit).
    """

    torque_nm: float | None = None
    speed_rad_s: float = 60.0
    travel_rad: float | None = 20.0 * math.pi

    def torque_clamp_nm(self, rated_torque_nm: float) -> float:
        """The torque demand's bound for a drive of this rated torque, N m."""
        if self.torque_nm is not None:
            return float(self.torque_nm)
        return DEFAULT_TORQUE_FRACTION * rated_torque_nm

    def __post_init__(self) -> None:
        # A NaN limit compares False with everything: every window check would pass.
        for name in ("torque_nm", "speed_rad_s", "travel_rad"):
            value = getattr(self, name)
            if value is None and name != "speed_rad_s":
                continue
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not math.isfinite(value)
                or value <= 0.0
            ):
                raise LimitsError(
                    f"safety limit {name} must be a positive finite number, got {value!r}"
                )


@dataclass
class _Pdo:
    """One PDO's layout: which signals at which position."""

    number: int
    cob_id: int
    signals: list[tuple[str, Parameter]]
    fmt: struct.Struct
    factors: tuple[float, ...]


def _pack(items: list[tuple[str, Parameter]], base_cob: int, node_id: int) -> list[_Pdo]:
    """First-fit packing of signals into up to four 8-byte PDOs."""
    groups: list[list[tuple[str, Parameter]]] = []
    sizes: list[int] = []
    for item in items:
        bits = item[1].size_bits
        for i, used in enumerate(sizes):
            if used + bits <= PDO_BITS:
                groups[i].append(item)
                sizes[i] += bits
                break
        else:
            groups.append([item])
            sizes.append(bits)
    if len(groups) > N_PDOS:
        names = ", ".join(name for name, _ in items)
        raise ExperimentError(f"the signals {names} do not fit into {N_PDOS} PDOs")
    from drivers.profile import DATA_TYPES

    pdos = []
    for n, group in enumerate(groups):
        fmt = struct.Struct("<" + "".join(DATA_TYPES[p.type][0] for _, p in group))
        pdos.append(_Pdo(n + 1, base_cob + 0x100 * n + node_id, group, fmt, ()))
    return pdos


def _as_array(value: ArrayLike | None, n: int, name: str) -> NDArray[np.float64]:
    arr = np.zeros(n) if value is None else np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        return np.full(n, float(arr))
    if arr.shape != (n,):
        raise ExperimentError(f"{name} has {arr.size} samples, the experiment has {n} cycles")
    if not np.all(np.isfinite(arr)):
        raise ExperimentError(f"{name} contains NaN or infinite values")
    return arr


class Experiment:
    """An enabled drive ready to run setpoint sequences (see module docstring)."""

    def __init__(
        self,
        drive: Drive,
        mode: str,
        limits: SafetyLimits,
        *,
        max_lost_fraction: float,
        lockstep: bool,
    ) -> None:
        if mode not in ("velocity", "torque"):
            raise ExperimentError(f"unknown mode {mode!r}; use 'velocity' or 'torque'")
        self.drive = drive
        self.mode = mode
        self.limits = limits
        self.max_lost_fraction = max_lost_fraction
        self.lockstep = lockstep
        self.torque_limit_nm = 0.0
        #: Bound the host checks the measured torque demand against, N m (inf: none yet).
        self.torque_check_nm = math.inf
        self._max_torque_before: float | None = None
        self.sample_period_s = 0.0
        self._rx: list[_Pdo] = []
        self._tx: list[_Pdo] = []
        self._faults: list[Fault] = []
        self._sync_running = False
        #: Fixed period: how late the drive answered when it fell behind the SYNC, s (0: it
        #: kept up).
        self._behind_s = 0.0
        #: Fixed period: how far the host was behind the bus when its last run ended, s.
        self._host_lag_s = 0.0
        #: Fixed period with SYNC echo: the matcher of every run while SYNC runs.
        self._echo_slots: _SyncSlots | None = None
        self._echo_subscribed: list[tuple[int, Callable[..., None]]] = []
        self._subscribed: list[tuple[int, Callable[..., None]]] = []
        #: Where the travel window is measured from (``"pos"``, rad), see ``run``.
        self._travel_start: dict[str, float] = {}

    # -- set-up -----------------------------------------------------------------------------

    def _signals(self) -> tuple[list[tuple[str, Parameter]], list[tuple[str, Parameter]]]:
        prof = self.drive.profile
        sig = prof.signals
        rx_names = ["target_velocity_rad_s", "torque_offset_nm", "target_torque_nm"]
        if "load_torque" in sig:
            rx_names.append(sig["load_torque"])
        rx = [(n if n in rx_names[:3] else "load_torque_nm", prof.parameter(n)) for n in rx_names]
        tx = [
            ("statusword", prof.parameter("statusword")),
            ("speed_rad_s", prof.parameter(sig["speed"])),
            ("torque_demand_nm", prof.parameter(sig["torque_demand"])),
        ]
        if "load_speed" in sig:
            tx.append(("load_speed_rad_s", prof.parameter(sig["load_speed"])))
        if not self.lockstep:
            tx += [(f"echo:{name}", param) for name, param in rx]
        if "position" in sig:
            tx.append(("position_rad", prof.parameter(sig["position"])))
        return rx, tx

    def prepare(self) -> None:
        """Configure the PDO mapping over SDO and zero the setpoints (drive still disabled)."""
        drive = self.drive
        rated = drive.rated_torque_nm
        limit = self.limits.torque_clamp_nm(rated)
        if limit < 0:
            raise ExperimentError(f"torque limit {limit} N m is negative")
        self.torque_limit_nm = limit
        self._clamp_max_torque(limit, rated)
        self.sample_period_s = drive.sample_period_s
        if self.sample_period_s <= 0:
            raise ExperimentError(f"node {drive.node_id} reports a cycle period of 0 (0x1006)")
        rx, tx = self._signals()
        self._rx = _pack(rx, 0x200, drive.node_id)
        self._tx = _pack(tx, 0x180, drive.node_id)
        for pdo in (*self._rx, *self._tx):
            pdo.factors = tuple(p.factor(rated if p.relative_to else None) for _, p in pdo.signals)
        for name in self._setpoint_names():
            drive.write(name, 0.0)
        drive.set_nmt("PRE-OPERATIONAL")
        self._map(drive.node.rpdo, self._rx)
        self._map(drive.node.tpdo, self._tx)
        drive.set_nmt("OPERATIONAL")
        self._send_setpoints((0.0,) * len(rx))

    def _clamp_max_torque(self, limit_nm: float, rated_nm: float) -> None:
        """Set the drive's max torque (0x6072) to the experiment's clamp (drive disabled).

        The old value is kept for :meth:`shutdown`; the value the drive reads
        back (rounded to its resolution) is what the host checks against.
        """
        drive = self.drive
        resolution_nm = 2e-3 * rated_nm  # 0x6072 and 0x6074 count per mille of rated
        before: float | None = None
        if drive.has("max_torque_nm"):
            try:
                before = drive.read("max_torque_nm")
            except SdoError as exc:
                if exc.abort_code not in NO_OBJECT_ABORTS:
                    raise
                # A drive without 0x6072: the host's own check is all there is.
        if before is not None:
            self._max_torque_before = before
            drive.write("max_torque_nm", limit_nm)
            applied_nm = drive.read("max_torque_nm")
            if abs(applied_nm - limit_nm) > resolution_nm:
                raise ExperimentError(
                    f"node {drive.node_id} did not take the torque clamp: max torque (0x6072) "
                    f"written {limit_nm:.4g} N m, reads back {applied_nm:.4g} N m"
                )
        # Against the clamp asked for: a drive that ignores 0x6072 is caught here.
        self.torque_check_nm = limit_nm * (1.0 + TORQUE_CHECK_TOLERANCE) + resolution_nm

    def _restore_max_torque(self, errors: list[DriveError]) -> None:
        """Put 0x6072 back as it was before the experiment (after the stop)."""
        before, self._max_torque_before = self._max_torque_before, None
        if before is None or any(isinstance(e, NodeNotFoundError) for e in errors):
            return
        try:
            self.drive.write("max_torque_nm", before)
        except DriveError as exc:
            errors.append(
                DriveError(
                    f"the drive's max torque (0x6072) could not be restored to {before:.4g} N m "
                    f"after the experiment: {exc}"
                )
            )

    def _setpoint_names(self) -> list[str]:
        """Every setpoint and offset the profile has (load torque only if mapped)."""
        names = ["torque_offset_nm", "target_torque_nm", "target_velocity_rad_s"]
        load = self.drive.profile.signals.get("load_torque")
        if load is not None:
            names.append(load)
        return names

    def _map(self, maps: Any, layout: list[_Pdo]) -> None:
        from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

        try:
            for number in range(1, N_PDOS + 1):
                pdo_map = maps[number]
                pdo_map.clear()
                mine = next((p for p in layout if p.number == number), None)
                pdo_map.cob_id = (0x200 if maps is self.drive.node.rpdo else 0x180) + (
                    0x100 * (number - 1) + self.drive.node_id
                )
                pdo_map.trans_type = 1
                pdo_map.enabled = mine is not None
                if mine is not None:
                    for _, param in mine.signals:
                        pdo_map.add_variable(param.index, param.subindex)
                pdo_map.save()
                if mine is not None:
                    # canopen subscribed its own decoder; ours is faster and we need only one.
                    self.drive.network.unsubscribe(pdo_map.cob_id, pdo_map.on_message)
        except SdoAbortedError as exc:
            from drivers.codes import sdo_abort_text
            from drivers.errors import SdoError

            raise SdoError(
                f"node {self.drive.node_id} refused the PDO mapping: SDO abort "
                f"{sdo_abort_text(exc.code)}",
                abort_code=exc.code,
            ) from None
        except SdoCommunicationError as exc:
            raise DriveError(f"PDO mapping on node {self.drive.node_id}: {exc}") from None

    def _send_setpoints(self, values: tuple[float, ...]) -> None:
        pos = 0
        for pdo in self._rx:
            k = len(pdo.signals)
            raws = []
            for (_, param), factor, v in zip(
                pdo.signals, pdo.factors, values[pos : pos + k], strict=True
            ):
                raw = v / factor
                raws.append(float(raw) if param.type == "REAL32" else round(raw))
            pos += k
            self.drive.network.send_message(pdo.cob_id, pdo.fmt.pack(*raws))

    def _setpoint_sender(self) -> Callable[[list[float]], None]:
        """:meth:`_send_setpoints` with the layout resolved once (the lockstep loop's).

        Same frames: each value divided by its factor, REAL32 as float, integers
        rounded, packed by the PDO's format, one frame per receive PDO in order.
        """
        send = _data_sender(self.drive.network)
        layout: list[tuple[int, Callable[..., bytes], list[tuple[float, bool]], int, int]] = []
        pos = 0
        for pdo in self._rx:
            k = len(pdo.signals)
            conv = [
                (factor, param.type == "REAL32")
                for (_, param), factor in zip(pdo.signals, pdo.factors, strict=True)
            ]
            layout.append((pdo.cob_id, pdo.fmt.pack, conv, pos, pos + k))
            pos += k

        def send_setpoints(values: list[float]) -> None:
            for cob_id, pack, conv, lo, hi in layout:
                raws = [
                    float(v / factor) if real else round(v / factor)
                    for (factor, real), v in zip(conv, values[lo:hi], strict=True)
                ]
                send(cob_id, pack(*raws))

        return send_setpoints

    def _on_fault(self, fault: Fault) -> None:
        if fault.code != 0:
            self._faults.append(fault)

    # -- running ----------------------------------------------------------------------------

    def run(
        self,
        *,
        target_velocity_rad_s: ArrayLike = 0.0,
        torque_offset_nm: ArrayLike | None = None,
        target_torque_nm: ArrayLike | None = None,
        load_torque_nm: ArrayLike | None = None,
        n_cycles: int | None = None,
        progress: Callable[[int, int], None] | None = None,
        on_block: BlockCallback | None = None,
        block_cycles: int = BLOCK_CYCLES,
        continue_travel: bool = False,
        check_scale: bool = True,
    ) -> Capture:
        """Run one setpoint sequence, one sample per SYNC cycle.

        Parameters
        ----------
        target_velocity_rad_s : float or array_like, shape (n,)
            Target velocity per cycle, rad/s (velocity mode).
        torque_offset_nm : float or array_like, shape (n,), optional
            Torque injected after the compensator, N m; clamped to the torque limit.
        target_torque_nm : float or array_like, shape (n,), optional
            Target torque (torque mode), N m; clamped to the torque limit.
        load_torque_nm : float or array_like, shape (n,), optional
            Load torque (needs a profile with a ``load_torque`` signal), N m.
        n_cycles : int, optional
            Number of cycles when every setpoint is a scalar.
        progress : callable, optional
            ``progress(done_cycles, total_cycles)``, called about 100 times.
        on_block : callable, optional
            ``on_block(block)`` with each finished block of ``block_cycles``
            cycles (the last one shorter), as they complete: ``block`` maps the
            names of the returned capture's arrays (``t_s``, ``speed_rad_s``,
            ``statusword``, ``lost``, ...) to that block's slices of them, so the
            blocks joined equal the capture. Called on this thread between
            cycles (keep it to milliseconds: in lockstep it delays the next
            SYNC); what it raises ends the experiment (quick stop) and
            propagates. When the experiment fails, the cycles received since the
            last block are handed over first.
        block_cycles : int
            Cycles per block (default :data:`BLOCK_CYCLES`).
        continue_travel : bool
            Measure the travel window from where the previous run of this
            experiment started, not from where this one starts: a sequence of
            runs (segments going back and forth) stays inside one window.
        check_scale : bool
            Compare the integrated speed with the position moved
            (:meth:`_check_speed_scale`); off for runs too short for it (a few
            tens of ms of an oscillating axis).

        Returns
        -------
        Capture

        Raises
        ------
        SafetyAbortError
            Speed or travel window left, or a setpoint outside the speed window.
        DriveFaultError
            EMCY or fault bit from the drive (message has the EMCY text).
        ExperimentError
            Too many lost cycles, or inconsistent setpoint arrays.
        """
        lengths = [
            np.size(a)
            for a in (target_velocity_rad_s, torque_offset_nm, target_torque_nm, load_torque_nm)
            if a is not None and np.ndim(a) > 0
        ]
        n = n_cycles if n_cycles is not None else (max(lengths) if lengths else 0)
        if n <= 0:
            raise ExperimentError("an experiment needs at least one cycle (give n_cycles)")
        if load_torque_nm is not None and not any(
            name == "load_torque_nm" for pdo in self._rx for name, _ in pdo.signals
        ):
            raise ExperimentError(
                f"profile {self.drive.profile.name!r} has no load torque object for load_torque_nm"
            )
        lim = self.torque_limit_nm
        tv = _as_array(target_velocity_rad_s, n, "target_velocity_rad_s")
        to = np.clip(_as_array(torque_offset_nm, n, "torque_offset_nm"), -lim, lim)
        tt = np.clip(_as_array(target_torque_nm, n, "target_torque_nm"), -lim, lim)
        lt = _as_array(load_torque_nm, n, "load_torque_nm")
        if np.max(np.abs(tv)) > self.limits.speed_rad_s:
            raise SafetyAbortError(
                f"target velocity up to {np.max(np.abs(tv)):g} rad/s exceeds the speed window "
                f"of {self.limits.speed_rad_s:g} rad/s; nothing was sent"
            )
        self._check_speed_before_run()
        setpoints = np.column_stack([tv, to, tt, lt])
        n_rx = sum(len(p.signals) for p in self._rx)
        setpoints = setpoints[:, :n_rx]
        if block_cycles < 1:
            raise ExperimentError(f"block_cycles must be >= 1, got {block_cycles}")
        rows: list[list[float] | None] = [None] * n
        lost = np.zeros(n, dtype=bool)
        blocks = _Blocks(self, rows, lost, setpoints, on_block, block_cycles)
        if not continue_travel:
            self._travel_start = {}
        self._faults.clear()
        self.drive.add_fault_listener(self._on_fault)
        try:
            if self.lockstep:
                self._run_lockstep(setpoints, progress, rows, lost, blocks)
            else:
                self._run_fixed(setpoints, progress, rows, lost, blocks)
            blocks.flush(n)
        except (can.CanError, OSError) as exc:
            if blocks.failed:
                raise  # the callback's own error (a full disk is no bus failure)
            blocks.flush_on_error()
            raise BusError(
                f"the bus failed during the experiment ({self.drive.channel_label}): {exc}"
            ) from None
        except BaseException:
            blocks.flush_on_error()
            raise
        finally:
            self.drive.remove_fault_listener(self._on_fault)
            self._unsubscribe()
        capture = self._capture(rows, lost, setpoints)
        if check_scale:
            self._check_speed_scale(capture)
        return capture

    def present_speed_rad_s(self) -> float:
        """The axis's measured speed now (read over SDO), rad/s.

        Where the next run's setpoints must start: after a run the drive holds
        its last setpoints, so the axis may still turn.
        """
        return self.drive.read(self.drive.profile.signals["speed"])

    def _check_speed_scale(self, capture: Capture) -> None:
        """Refuse a run whose speed and position disagree: a profile scale is wrong.

        The drive measures both; over a run that moves the axis, the integral
        of the speed must match the change of position (within a factor of 2,
        as the speed may be the load's). A wrong ``scale`` in the profile
        otherwise gives a plausible but wrong resonance.
        """
        pos = capture.position_rad
        if pos is None:
            return
        ok = ~capture.lost & np.isfinite(pos) & np.isfinite(capture.speed_rad_s)
        if np.count_nonzero(ok) < 2:
            return
        t, p = capture.t_s[ok], pos[ok]
        moved_rad = float(p[-1] - p[0])
        if abs(moved_rad) < MIN_SCALE_CHECK_TRAVEL_RAD:
            return
        integrated_rad = float(np.mean(capture.speed_rad_s[ok])) * float(t[-1] - t[0])
        ratio = integrated_rad / moved_rad
        if not 0.5 <= ratio <= 2.0:
            sig = self.drive.profile.signals
            raise ExperimentError(
                f"speed and position of node {self.drive.node_id} disagree: the speed adds "
                f"up to {integrated_rad:.4g} rad while the position moved {moved_rad:.4g} rad "
                f"(ratio {ratio:.3g}); check parameters.{sig['speed']}.scale and "
                f"parameters.{sig['position']}.scale of profile {self.drive.profile.name!r}"
            )

    def _check_speed_before_run(self) -> None:
        """Refuse to excite an axis that already turns outside the speed window."""
        speed = self.drive.read(self.drive.profile.signals["speed"])
        if abs(speed) > self.limits.speed_rad_s:
            raise ExperimentError(
                f"the axis of node {self.drive.node_id} already turns at {speed:.1f} rad/s, "
                f"outside the speed window of +-{self.limits.speed_rad_s:g} rad/s; "
                "nothing was sent"
            )

    def _tx_names(self) -> list[str]:
        return [name for pdo in self._tx for name, _ in pdo.signals]

    def _decode(self, frames: dict[int, bytes]) -> list[float] | None:
        """SI values of one cycle's TPDOs; ``None`` if a frame is missing or short."""
        out: list[float] = []
        for pdo in self._tx:
            data = frames.get(pdo.cob_id)
            if data is None or len(data) < pdo.fmt.size:
                return None
            raws = pdo.fmt.unpack_from(data)
            out.extend(r * f for r, f in zip(raws, pdo.factors, strict=True))
        return out

    def _subscribe(self, callback: Callable[[int, bytearray, float], None]) -> None:
        for pdo in self._tx:
            self.drive.network.subscribe(pdo.cob_id, callback)
            self._subscribed.append((pdo.cob_id, callback))

    def _unsubscribe(self, *, matcher: bool = False) -> None:
        """Drop this run's subscriptions (``matcher``: the SYNC echo matcher's too)."""
        subscribed = self._subscribed + (self._echo_subscribed if matcher else [])
        for cob_id, callback in subscribed:
            with contextlib.suppress(KeyError, ValueError):
                self.drive.network.unsubscribe(cob_id, callback)
        self._subscribed.clear()
        if matcher:
            self._echo_subscribed.clear()
            self._echo_slots = None

    def _fault_error(self, k: int) -> DriveFaultError:
        """The EMCY the drive reported (``self._faults`` not empty), at cycle ``k``."""
        return DriveFaultError(
            f"drive node {self.drive.node_id} reported a fault at cycle {k}: "
            f"{self._faults[-1].text}; quick stop"
        )

    def _checker(
        self, names: list[str], start: dict[str, float]
    ) -> Callable[[int, list[float]], None]:
        """The safety checks of one received cycle laid out as ``names`` (main thread),
        the signals' positions found once (a dict a cycle told in the emulated VM)."""
        i_sw = names.index("statusword")
        i_demand = names.index("torque_demand_nm")
        i_speed = names.index("speed_rad_s")
        i_pos = names.index("position_rad") if "position_rad" in names else None
        node = self.drive.node_id
        faults = self._faults
        speed_window = self.limits.speed_rad_s
        travel = self.limits.travel_rad
        period = self.sample_period_s

        def check(k: int, values: list[float]) -> None:
            if faults:
                raise self._fault_error(k)
            sw = int(values[i_sw])
            if sw & SW_FAULT:
                raise DriveFaultError(
                    f"drive node {node} went to FAULT at cycle {k}: {self.drive.fault_text()}"
                )
            if sw & SW_OPERATION_ENABLED_MASK != SW_OPERATION_ENABLED:
                raise DriveError(
                    f"drive node {node} left OPERATION ENABLED at cycle {k} "
                    f"(now {state_from_statusword(sw)})"
                )
            demand = values[i_demand]
            if abs(demand) > self.torque_check_nm:
                raise RunawayError(
                    f"torque demand {demand:.3g} N m above the experiment's clamp of "
                    f"{self.torque_limit_nm:.3g} N m at cycle {k} (the drive does not hold "
                    "its max torque 0x6072); quick stop"
                )
            speed = values[i_speed]
            if abs(speed) > speed_window:
                raise RunawayError(
                    f"speed {speed:.1f} rad/s left the window of +-{speed_window:g} rad/s "
                    f"at cycle {k}; quick stop"
                )
            if travel is not None:
                if i_pos is not None:
                    pos = values[i_pos]
                    moved = pos - start.setdefault("pos", pos)
                else:
                    start["pos"] = start.get("pos", 0.0) + speed * period
                    moved = start["pos"]
                if abs(moved) > travel:
                    raise SafetyAbortError(
                        f"the axis moved {moved:.1f} rad, outside the travel window of "
                        f"+-{travel:g} rad, at cycle {k}; quick stop"
                    )

        return check

    def _run_lockstep(
        self,
        setpoints: NDArray[np.float64],
        progress: Callable[[int, int], None] | None,
        rows: list[list[float] | None],
        lost: NDArray[np.bool_],
        blocks: _Blocks,
    ) -> None:
        n = len(setpoints)
        n_tx = len(self._tx)
        frames: dict[int, bytes] = {}
        done = threading.Event()

        def on_tpdo(can_id: int, data: bytearray, timestamp: float) -> None:
            frames[can_id] = bytes(data)
            if len(frames) == n_tx:
                done.set()

        self._subscribe(on_tpdo)
        names = self._tx_names()
        start = self._travel_start
        sync_frame = _data_sender(self.drive.network)
        sync_cob_id = self.drive.network.sync.cob_id
        step = max(1, n // 100)
        # Per run, not per cycle: the time-outs, and the setpoints as plain floats (the
        # same frames as _send_setpoints(tuple(row)) of numpy floats, built faster).
        timeout_s = scaled(LOCKSTEP_TIMEOUT_S)
        late_s = scaled(LOCKSTEP_LATE_S)
        stall_rest_s = scaled(LOCKSTEP_STALL_S - LOCKSTEP_TIMEOUT_S)
        send_setpoints = self._setpoint_sender()
        setpoint_rows = setpoints.tolist()
        check = self._checker(names, start)
        for k in range(n):
            send_setpoints(setpoint_rows[k])
            frames = {}
            done.clear()
            sync_frame(sync_cob_id, b"")  # what network.sync.transmit() sends
            answered = done.wait(timeout_s)
            if not answered:
                answered = done.wait(late_s if frames else stall_rest_s)
                if not answered and not frames:
                    if self._faults:
                        raise self._fault_error(k)
                    raise self._stalled(k, scaled(LOCKSTEP_STALL_S))
            values = self._decode(frames) if answered else None
            if values is None:
                lost[k] = True
                if self._faults:
                    raise self._fault_error(k)
                self._check_lost(lost, final=False)
            else:
                rows[k] = values
                check(k, values)
            blocks.advance(k + 1)
            if progress is not None and (k % step == 0 or k == n - 1):
                progress(k + 1, n)
        self._check_lost(lost)

    def _run_fixed(
        self,
        setpoints: NDArray[np.float64],
        progress: Callable[[int, int], None] | None,
        rows: list[list[float] | None],
        lost: NDArray[np.bool_],
        blocks: _Blocks,
    ) -> None:
        n = len(setpoints)
        period = self.sample_period_s
        setpoint_rows = [tuple(row) for row in setpoints]
        # (slot, frames) per SYNC cycle, from the receive thread; frames None = nothing came.
        completed = _Handoff()

        def send_next(j: int) -> None:
            self._send_setpoints(setpoint_rows[min(j, n - 1)])

        self._send_setpoints(setpoint_rows[0])
        slots = self._echo_slots
        if slots is not None:  # SYNC runs on from the last run: slot 0 is the next SYNC
            slots.begin(completed.put, send_next)
        else:
            slots = _SyncSlots(
                first_cob=self._tx[0].cob_id,
                period_s=period,
                by_sync=self.drive.sync_echo,
                put=completed.put,
                send_next=send_next,
            )
            if self._sync_running:  # not counted from its start: from the next echo
                slots.begin(completed.put, send_next)
            if self.drive.sync_echo:
                # One matcher for as long as SYNC runs: it knows which answers are to
                # SYNCs from before a run (unsubscribed in shutdown).
                self._echo_slots = slots
                for cob_id in [p.cob_id for p in self._tx] + [SYNC_COB_ID]:
                    handler = slots.on_sync if cob_id == SYNC_COB_ID else slots.on_tpdo
                    self.drive.network.subscribe(cob_id, handler)
                    self._echo_subscribed.append((cob_id, handler))
            else:
                self._subscribe(slots.on_tpdo)
        try:
            self._receive_fixed(slots, completed, setpoints, progress, rows, lost, blocks)
        finally:
            slots.end()

    def _receive_fixed(
        self,
        slots: _SyncSlots,
        completed: _Handoff,
        setpoints: NDArray[np.float64],
        progress: Callable[[int, int], None] | None,
        rows: list[list[float] | None],
        lost: NDArray[np.bool_],
        blocks: _Blocks,
    ) -> None:
        """The main thread's part of :meth:`_run_fixed`: check and store each cycle."""
        n = len(setpoints)
        period = self.sample_period_s
        tx_cobs = {p.cob_id for p in self._tx}
        names = self._tx_names()
        start = self._travel_start
        step = max(1, n // 100)
        k = -1
        if not self._sync_running:
            self.drive.network.sync.start(period)
            self._sync_running = True
        # SYNC keeps running after the run: the quick stop in shutdown() needs it, and
        # restarting it would only queue more work for a drive that is behind.
        wait_s = scaled(STALL_TIMEOUT_S) + 10 * period
        n_tx = len(tx_cobs)
        check = self._checker(names, start)
        while k < n - 1:
            # Every cycle that came since the last look: one wake-up for a batch when the
            # host is behind (a queue.Queue's lock, condition and wake-up per cycle were
            # most of the main thread in the emulated VM).
            batch = completed.take(wait_s)
            if not batch:
                if self._faults:
                    raise self._fault_error(max(k, 0)) from None
                raise self._stalled(k + 1) from None
            for slot, frames in batch:
                if slots.behind is not None:
                    self._behind_s = slots.behind[1]
                    raise self._fell_behind(max(k, 0), *slots.behind)
                if slots.host_behind is not None:
                    self._behind_s = slots.host_lag_s
                    raise self._host_fell_behind(max(k, 0), slots.host_behind)
                if slot <= k:
                    continue
                newly_lost = min(slot, n) - (k + 1)
                if newly_lost > 0:
                    lost[k + 1 : min(slot, n)] = True  # cycles that never showed up at all
                k = slot
                if k >= n:
                    if newly_lost > 0:
                        self._check_lost(lost, final=False)
                    break
                # The matcher keeps only this run's TPDOs: all of them is a complete cycle.
                values = self._decode(frames) if frames and len(frames) == n_tx else None
                if values is None:
                    lost[k] = True
                    newly_lost += 1
                else:
                    rows[k] = values
                    check(k, values)
                if newly_lost > 0:  # counted only when it grew (numpy calls are dear in the VM)
                    self._check_lost(lost, final=False)
                blocks.advance(k + 1)  # later TPDOs of slots <= k are ignored: these are final
                if progress is not None and k % step == 0:
                    progress(k + 1, n)
                if k >= n - 1:
                    break
        if progress is not None:
            progress(n, n)
        # Kept up: the stop keeps SYNC running (the virtual drive brakes only on SYNC); its
        # SDO answers may still wait behind what the host has not read yet.
        self._behind_s = 0.0
        self._host_lag_s = slots.host_lag_s
        self._check_lost(lost)

    def _fell_behind(self, k: int, cycles: int, lateness_s: float) -> ExperimentError:
        period_ms = self.sample_period_s * 1e3
        return ExperimentError(
            f"node {self.drive.node_id} on {self.drive.channel_label} fell behind the SYNC at "
            f"cycle {k}: it answered a SYNC {lateness_s:.3g} s late, {cycles} SYNC cycles of "
            f"{period_ms:g} ms behind; it cannot keep up with this cycle period (0x1006); "
            "quick stop"
        )

    def _host_fell_behind(self, k: int, lag_s: float) -> ExperimentError:
        period_ms = self.sample_period_s * 1e3
        return ExperimentError(
            f"this machine handled the frames of node {self.drive.node_id} on "
            f"{self.drive.channel_label} {lag_s:.3g} s after they came, at cycle {k}: it "
            f"cannot keep up with a SYNC every {period_ms:g} ms, and its safety checks were "
            "as late; quick stop; give a longer --sync-period (or run on a less busy machine)"
        )

    def _stop_sync(self) -> None:
        if self._sync_running:
            self._sync_running = False
            with contextlib.suppress(Exception):
                self.drive.network.sync.stop()

    def _check_lost(self, lost: NDArray[np.bool_], *, final: bool = True) -> None:
        """Fail when more cycles are lost than allowed (while running: as soon as that is sure)."""
        count = int(np.count_nonzero(lost))
        if count > self.max_lost_fraction * len(lost):
            so_far = "" if final else "at least "
            raise ExperimentError(
                f"{so_far}{count} of {len(lost)} cycles lost ({100.0 * count / len(lost):.2f}%, "
                f"limit {100.0 * self.max_lost_fraction:g}%) on {self.drive.channel_label}"
            )

    def _stalled(self, k: int, after_s: float | None = None) -> ExperimentError:
        if after_s is None:
            after_s = scaled(STALL_TIMEOUT_S)
        return ExperimentError(
            f"no TPDO from node {self.drive.node_id} on {self.drive.channel_label} for "
            f"{after_s:g} s at cycle {k}: drive or bus lost"
        )

    def _capture(
        self,
        rows: list[list[float] | None],
        lost: NDArray[np.bool_],
        setpoints: NDArray[np.float64],
    ) -> Capture:
        return Capture(
            sample_period_s=self.sample_period_s,
            mode=self.mode,
            inputs_echoed=not self.lockstep,
            **self._columns(rows, lost, setpoints, 0),
        )

    def _columns(
        self,
        rows: list[list[float] | None],
        lost: NDArray[np.bool_],
        setpoints: NDArray[np.float64],
        first_cycle: int,
    ) -> dict[str, NDArray[Any]]:
        """The capture's arrays for the cycles ``first_cycle ...`` (``None`` ones left out)."""
        n = len(rows)
        names = self._tx_names()
        table = np.full((n, len(names)), np.nan)
        for k, row in enumerate(rows):
            if row is not None:
                table[k] = row
        col = {name: table[:, i] for i, name in enumerate(names)}
        sent = {
            name: setpoints[:, i]
            for i, name in enumerate(
                ["target_velocity_rad_s", "torque_offset_nm", "target_torque_nm", "load_torque_nm"][
                    : setpoints.shape[1]
                ]
            )
        }

        def applied(name: str) -> NDArray[np.float64] | None:
            if not self.lockstep and f"echo:{name}" in col:
                return col[f"echo:{name}"]
            return sent.get(name)

        status = np.nan_to_num(col["statusword"], nan=0.0).astype(np.uint16)
        zeros = np.zeros(n)
        columns: dict[str, NDArray[Any] | None] = {
            "t_s": (first_cycle + np.arange(n, dtype=np.float64)) * self.sample_period_s,
            "torque_offset_nm": _or(applied("torque_offset_nm"), zeros),
            "target_velocity_rad_s": _or(applied("target_velocity_rad_s"), zeros),
            "target_torque_nm": _or(applied("target_torque_nm"), zeros),
            "torque_demand_nm": col["torque_demand_nm"],
            "speed_rad_s": col["speed_rad_s"],
            "statusword": status,
            "lost": lost,
            "load_speed_rad_s": col.get("load_speed_rad_s"),
            "position_rad": col.get("position_rad"),
            "load_torque_nm": applied("load_torque_nm"),
        }
        return {name: value for name, value in columns.items() if value is not None}

    # -- the way out ------------------------------------------------------------------------

    def shutdown(self, *, quick: bool, cause: BaseException | None = None) -> None:
        """Stop the drive in a sequence that ends in a confirmed torque-off state.

        Zero every setpoint and offset (torque offset, target torque, target
        velocity, load torque where the profile has it), quick stop and wait for
        the drive to leave QUICK STOP ACTIVE, disable voltage, and read the
        statusword back after each command. Runs on every way out of
        :meth:`drivers.cia402.Drive.experiment`. SYNC keeps running during the
        quick stop (the virtual drive's time advances only on SYNC), unless the
        run stopped because the drive fell behind the SYNC: then SYNC stops
        first, the drive's answers to the SYNCs it has queued are waited for, the
        SDO answers longer, and those queued SYNCs carry it through the quick stop.

        Parameters
        ----------
        quick : bool
            An error is already on its way: a failure to *command* the stop is
            not raised (the first error stays the one reported).
        cause : BaseException, optional
            That error, named in the message when the stop cannot be confirmed.

        Raises
        ------
        DriveStateUnknownError
            The drive's state could not be confirmed as torque-off (with or
            without ``quick``: that is the more important news).
        DriveError
            Without ``quick``: the first failure of a stop that was confirmed.
        """
        drive = self.drive
        errors: list[DriveError] = []
        sdo = drive.node.sdo
        normal_timeout_s = sdo.RESPONSE_TIMEOUT
        # A drive that is behind on SYNCs answers late; still better than giving up.
        backlog_s = self._behind_s if not self.lockstep else 0.0
        # The host's own lag at the end of a run that kept up: its SDO answers queue
        # behind the frames it has not read yet (SYNC keeps running for the quick stop).
        host_lag_s = self._host_lag_s if not self.lockstep else 0.0
        self._host_lag_s = 0.0
        drain_s = scaled(SHUTDOWN_SDO_TIMEOUT_S) + BACKLOG_DRAIN_FACTOR * max(backlog_s, host_lag_s)
        sdo.RESPONSE_TIMEOUT = max(normal_timeout_s, drain_s)
        behind = backlog_s > BACKLOG_PERIODS * self.sample_period_s
        if behind:
            # It reads our SDO requests only after the SYNCs queued before them: more
            # SYNCs would only push the stop further back. The queued ones carry it
            # through the quick stop (a real drive brakes on its own clock anyway).
            self._stop_sync()
            self._wait_drained(drain_s)
        self._unsubscribe(matcher=True)
        try:
            state = self._shutdown(errors, restart_sync=not behind)
            self._restore_max_torque(errors)
        finally:
            sdo.RESPONSE_TIMEOUT = normal_timeout_s
        if state not in TORQUE_OFF_STATES:
            why = f"it reads {state}" if state is not None else "; ".join(map(str, errors[:1]))
            after = f" (stopping after: {' '.join(str(cause).split())})" if cause else ""
            raise DriveStateUnknownError(
                f"could not confirm the drive is disabled: node {drive.node_id}: {why}{after}; "
                "check the drive before going near the axis"
            ) from cause
        if errors and not quick:
            raise errors[0]

    def _shutdown(self, errors: list[DriveError], *, restart_sync: bool = True) -> str | None:
        """Run the stop sequence; return the confirmed final state (``None``: unknown)."""
        drive = self.drive

        def attempt(action: Callable[[], Any]) -> Any:
            if any(isinstance(e, NodeNotFoundError) for e in errors):
                return None  # the drive does not answer: further SDOs would only time out
            try:
                return action()
            except DriveError as exc:
                errors.append(exc)
                return None

        # 1. No excitation left: the quick stop must brake, not keep the last torque.
        if self._rx:
            with contextlib.suppress(Exception):  # the SDO writes below are what counts
                self._send_setpoints((0.0,) * sum(len(p.signals) for p in self._rx))
        for name in self._setpoint_names():
            attempt(lambda name=name: drive.write(name, 0.0))  # type: ignore[misc]
        if (
            restart_sync
            and not self.lockstep
            and not self._sync_running
            and self.sample_period_s > 0
        ):
            with contextlib.suppress(Exception):
                drive.network.sync.start(self.sample_period_s)
                self._sync_running = True
        # 2. Quick stop, confirmed by the drive leaving OPERATION ENABLED.
        state = attempt(lambda: drive.cia402_state)
        if state in ("OPERATION ENABLED", "QUICK STOP ACTIVE"):
            attempt(lambda: drive.controlword(CW_QUICK_STOP))
            attempt(self._wait_quick_stop)
        self._stop_sync()
        # 3. Disable, confirmed by the statusword.
        attempt(lambda: drive.controlword(CW_DISABLE_VOLTAGE))
        final: str | None = attempt(lambda: drive.cia402_state)
        if any(isinstance(e, NodeNotFoundError) for e in errors):
            # Unconfirmed, but it needs no answer: leaving OPERATIONAL stops the PDOs,
            # and a CiA 402 drive reacts to that by its abort connection option (0x6007).
            with contextlib.suppress(DriveError):
                drive.set_nmt("PRE-OPERATIONAL")
        return final

    def _wait_drained(self, limit_s: float) -> None:
        """After SYNC stopped: wait (up to ``limit_s``) until the drive answered every SYNC.

        Done when no SYNC is unanswered and the bus was quiet for
        :data:`DRAINED_QUIET_S` (scaled): the last echoes may still be on their way.
        """
        slots = self._echo_slots
        if slots is None:
            return
        quiet_s = scaled(DRAINED_QUIET_S)
        deadline = time.monotonic() + limit_s
        while time.monotonic() < deadline:
            if not slots.open and time.monotonic() - slots.last_frame_s > quiet_s:
                return
            time.sleep(0.01)

    def _wait_quick_stop(self) -> None:
        """Poll until the drive has left QUICK STOP ACTIVE (it brakes, then disables)."""
        deadline = time.monotonic() + scaled(QUICK_STOP_WAIT_S)
        sync = self.drive.network.sync
        while time.monotonic() < deadline:
            if self.lockstep:
                for _ in range(20):
                    sync.transmit()
            else:
                time.sleep(0.005)
            if self.drive.statusword & 0x6F != 0x07:
                return


#: Window over which :func:`brake_to_rest` judges the axis, s: a few periods of the
#: lowest mode worth a compensator (5 Hz), so that a ring is told from a drift.
REST_WINDOW_S = 0.5
#: Length of one smooth braking pulse of :func:`brake_to_rest`, s (a Hann pulse: its
#: spectrum falls off above 2 / length, so it hardly excites a mode above 10 Hz).
BRAKE_PULSE_S = 0.2
#: First braking pulse of :func:`brake_to_rest`, fraction of its torque: the inertia is
#: not known yet (a full pulse reversed a light axis at 50 rad/s); each next probe
#: grows by :data:`BRAKE_PROBE_GROWTH` until the drift's change measures the inertia.
BRAKE_PROBE_FRACTION = 0.05
BRAKE_PROBE_GROWTH = 3.0
#: Share of the drift a sized pulse takes away (short of all: no reversal).
BRAKE_AIM = 0.9
#: Drift :func:`brake_to_rest` brakes down to, fraction of the at-rest speed (it gives
#: up above half of it).
BRAKE_TARGET_FRACTION = 0.15
#: Longest :func:`brake_to_rest` brakes (axis time) before giving up, s.
BRAKE_MAX_S = 5.0
#: How long a verdict of :func:`brake_to_rest` vouches for a ringing axis, s (wall).
REST_VERDICT_S = 5.0
#: A ring this far inside the speed window is no danger to the next enable (fraction).
RING_WINDOW_FRACTION = 0.5


@dataclass(frozen=True)
class RestVerdict:
    """How an axis moves at zero torque, judged on a window of samples.

    Attributes
    ----------
    drift_rad_s : float
        The rigid-body speed (the window's mean with the ring fitted out), rad/s.
    ring_rad_s : float
        Envelope of the rest of the motion (a ringing mode, noise), rad/s.
    ring_hz : float
        Frequency of the dominant ring, Hz (``nan``: none found).
    at_s : float
        ``time.monotonic()`` when judged, s.
    """

    drift_rad_s: float
    ring_rad_s: float
    ring_hz: float
    at_s: float

    def describe(self) -> str:
        """``"drifts at x rad/s, ringing +-y rad/s at f Hz"``."""
        ring = (
            f", ringing +-{self.ring_rad_s:.1f} rad/s at {self.ring_hz:.3g} Hz"
            if math.isfinite(self.ring_hz)
            else f", +-{self.ring_rad_s:.2g} rad/s about it"
        )
        return f"drifts at {self.drift_rad_s:+.2f} rad/s{ring}"


def judge_rest(speed_rad_s: NDArray[np.float64], sample_period_s: float) -> RestVerdict:
    """Split a window of measured speed into a drift and a ring (a sinusoid fitted out).

    A lightly damped mode rings for seconds at zero torque: one read of the speed
    lands anywhere on it. The mean of the window alone is biased by the ring's
    unfinished period; the ring is fitted (the window's strongest spectral line,
    refined by least squares with the mean) and the drift is what remains constant.

    Parameters
    ----------
    speed_rad_s : ndarray, shape (n,)
        Speed samples at zero torque, rad/s (NaN: lost, left out).
    sample_period_s : float
        Sample period, s.
    """
    y = np.asarray(speed_rad_s, dtype=np.float64)
    t = np.arange(y.size) * sample_period_s
    ok = np.isfinite(y)
    y, t = y[ok], t[ok]
    if y.size < 8:
        raise ExperimentError("too few speed samples to judge whether the axis is at rest")
    mean = float(np.mean(y))
    detrended = y - mean
    # The strongest line of the window (zero-padded 8x for a finer start).
    size = 8 * y.size
    spectrum = np.abs(np.fft.rfft(detrended * np.hanning(y.size), size))
    freq = np.fft.rfftfreq(size, sample_period_s)
    lowest = 1.0 / (t[-1] - t[0] + sample_period_s)  # less than one period is a drift
    spectrum[freq < lowest] = 0.0
    ring_hz = math.nan
    drift, residual = mean, detrended
    if np.any(spectrum > 0.0):
        best: tuple[float, float, NDArray[np.float64]] | None = None
        f0 = float(freq[int(np.argmax(spectrum))])
        for f in f0 * (1.0 + np.linspace(-0.05, 0.05, 21)):
            w = 2.0 * math.pi * f * t
            basis = np.column_stack([np.ones_like(t), np.sin(w), np.cos(w)])
            coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
            rest = y - basis @ coef
            cost = float(rest @ rest)
            if best is None or cost < best[0]:
                best = (cost, float(coef[0]), y - coef[0])
                ring_hz = float(f)
        assert best is not None
        drift, residual = best[1], best[2]
    return RestVerdict(
        drift_rad_s=drift,
        ring_rad_s=float(np.max(np.abs(residual))),
        ring_hz=ring_hz,
        at_s=time.monotonic(),
    )


def brake_to_rest(drive: Drive, limits: SafetyLimits, torque_nm: float) -> float:
    """Bring a coasting or ringing axis to rest with torque; return its drift, rad/s.

    After a quick stop at gains the loop could not hold (the quick stop brakes
    with the speed loop), the axis may coast, and a lightly damped mode may ring
    on for seconds: one read of the speed lands anywhere on the ring, and the
    next experiment would refuse to enable. So the axis is judged on a window of
    :data:`REST_WINDOW_S` at zero torque (:func:`judge_rest`: the drift with the
    ring fitted out), in cyclic synchronous torque; against a drift, smooth
    pulses of :data:`BRAKE_PULSE_S` of at most ``torque_nm`` (N m) are applied,
    each sized by the inertia the last one measured, so the axis stops without
    reversing and without exciting the ring. The verdict is kept on the drive
    (:attr:`Drive.rest_verdict`): a ring about rest that stays well inside the
    speed window does not refuse the next enable. Inside the torque clamp and a
    speed window of at least twice the starting speed, ending in quick stop and
    disable like any experiment.

    Returns
    -------
    float
        The drift at the end, rad/s (at most half the at-rest speed).

    Raises
    ------
    ExperimentError
        The drift was not stopped within :data:`BRAKE_MAX_S`, or the axis rings
        too strongly to enable: the message says how it moves.
    """
    window = limits.speed_rad_s
    rest = max(REST_SPEED_RAD_S, 0.05 * window)
    drive.rest_verdict = None
    speed = float(drive.read(drive.profile.signals["speed"]))
    if abs(speed) <= rest:
        return speed
    # It only slows the axis down: the speed window starts at twice the starting speed
    # (a ringing load-side sensor reads above it), and the travel window (already left,
    # perhaps, while coasting) does not apply.
    braking = SafetyLimits(
        torque_nm=limits.torque_nm,
        speed_rad_s=max(limits.speed_rad_s, 2.0 * abs(speed)),
        travel_rad=None,
    )
    with drive.experiment("torque", braking, moving=True) as ex:
        period = ex.sample_period_s
        n_window = max(16, round(REST_WINDOW_S / period))
        n_pulse = max(4, round(BRAKE_PULSE_S / period))
        pulse = np.hanning(n_pulse + 2)[1:-1]  # peak 1, area about n_pulse / 2
        limit = min(torque_nm, ex.torque_limit_nm)
        inertia: float | None = None

        def observe(torque_nm: float) -> RestVerdict:
            setpoints = np.concatenate([-torque_nm * pulse, np.zeros(n_window)])
            cap = ex.run(target_torque_nm=setpoints, continue_travel=True, check_scale=False)
            return judge_rest(cap.speed_rad_s[-n_window:], period)

        verdict = observe(0.0)
        spent_s = n_window * period
        # Impulse of a pulse per N m of peak: the area of the Hann shape, s.
        area_s = float(np.sum(pulse)) * period
        probe = BRAKE_PROBE_FRACTION * limit
        # Aimed well below the at-rest speed (what is left, the quick stop takes).
        while abs(verdict.drift_rad_s) > BRAKE_TARGET_FRACTION * rest and spent_s < BRAKE_MAX_S:
            drift = verdict.drift_rad_s
            if inertia is None:
                # The inertia is unknown: probe gently, more each time until it tells.
                peak = probe
                probe = min(limit, BRAKE_PROBE_GROWTH * probe)
            else:
                # Short of the whole drift: the inertia was measured through the ring.
                peak = min(limit, BRAKE_AIM * inertia * abs(drift) / area_s)
            verdict = observe(math.copysign(peak, drift))
            spent_s += (n_pulse + n_window) * period
            change = drift - verdict.drift_rad_s
            # Slowed down by more than the ring's error of the drift: the inertia it met.
            if change * drift > 0.0 and abs(change) > 0.1 * abs(drift):
                inertia = peak * area_s / abs(change)
        drive.rest_verdict = verdict
    if abs(verdict.drift_rad_s) > 0.5 * rest:
        drive.rest_verdict = None
        raise ExperimentError(
            f"could not bring the axis of node {drive.node_id} to rest in {spent_s:.1f} s of "
            f"braking with up to {limit:.3g} N m: it {verdict.describe()}; stop it by hand "
            "or raise the torque limit"
        )
    if verdict.ring_rad_s + abs(verdict.drift_rad_s) > RING_WINDOW_FRACTION * window:
        drive.rest_verdict = None
        raise ExperimentError(
            f"the axis of node {drive.node_id} is stopped but {verdict.describe()}, more than "
            f"{RING_WINDOW_FRACTION:.0%} of the speed window of +-{window:g} rad/s: let the "
            "mode ring down before the next experiment"
        )
    return float(verdict.drift_rad_s)


class _Blocks:
    """Hands the finished cycles of a run to its ``on_block`` callback, block by block."""

    def __init__(
        self,
        experiment: Experiment,
        rows: list[list[float] | None],
        lost: NDArray[np.bool_],
        setpoints: NDArray[np.float64],
        callback: BlockCallback | None,
        block_cycles: int,
    ) -> None:
        self._experiment = experiment
        self._rows = rows
        self._lost = lost
        self._setpoints = setpoints
        self._callback = callback
        self._block_cycles = block_cycles
        self._sent = 0  # cycles handed over
        self._final = 0  # cycles that will not change any more
        self.failed = False  # the callback raised: never call it again

    def advance(self, final_cycles: int) -> None:
        """Cycles ``[0, final_cycles)`` are final: hand over every full block among them."""
        self._final = final_cycles
        while self._final - self._sent >= self._block_cycles:
            self._emit(self._sent + self._block_cycles)

    def flush(self, final_cycles: int) -> None:
        """The run is over: hand over the rest, up to ``final_cycles``."""
        self.advance(final_cycles)
        if self._final > self._sent:
            self._emit(self._final)

    def flush_on_error(self) -> None:
        """The run failed: hand over what was final, without masking the failure."""
        if not self.failed:
            with contextlib.suppress(Exception):
                self.flush(self._final)

    def _emit(self, stop: int) -> None:
        if self._callback is None or self.failed:
            self._sent = stop
            return
        first, self._sent = self._sent, stop
        block = self._experiment._columns(
            self._rows[first:stop],
            self._lost[first:stop].copy(),
            self._setpoints[first:stop],
            first,
        )
        try:
            self._callback(block)
        except BaseException:
            self.failed = True
            raise


class _Handoff:
    """The cycles the receive thread completed, to the main thread in batches.

    :meth:`put` (receive thread) appends; :meth:`take` (main thread) returns
    everything put since its last call, waiting only when nothing is there.
    """

    def __init__(self) -> None:
        self._items: collections.deque[tuple[int, dict[int, bytes] | None]] = collections.deque()
        self._ready = threading.Event()

    def put(self, item: tuple[int, dict[int, bytes] | None]) -> None:
        self._items.append(item)
        if not self._ready.is_set():
            self._ready.set()

    def take(self, timeout_s: float) -> list[tuple[int, dict[int, bytes] | None]]:
        """Every item put since the last call, oldest first; ``[]`` when none came
        within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        items = self._items
        while True:
            # Cleared before looking: an item put after the look sets it again.
            self._ready.clear()
            if items:
                break
            left = deadline - time.monotonic()
            if left <= 0 or not self._ready.wait(left):
                if not items:
                    return []
                break
        out = []
        while items:
            out.append(items.popleft())
        return out


class _SyncSlots:
    """Assigns received TPDOs to SYNC cycles in fixed-period mode (receive thread).

    With the bus echoing the host's own frames (``by_sync``), every SYNC opens a
    slot and each answer (the cycle's TPDOs) fills the oldest open one. CiA 301:
    a node sends its synchronous TPDOs once per SYNC, in the order of the SYNCs,
    with the values sampled at that SYNC; a slow node may send them after the
    next SYNC. So answers are matched to SYNCs first in, first out, for as long
    as SYNC runs (one matcher serves every run of an experiment, :meth:`begin`):
    an answer a cycle or more late is still its own SYNC's sample, and one to a
    SYNC from before the run is known as such and dropped. The time stamps (the
    bus's one clock: the kernel's on SocketCAN, the server's on python-can-remote)
    settle the rest: an answer stamped before the oldest open SYNC cannot answer
    it (dropped, counted in :attr:`stale`); one that arrives while no SYNC is
    open (its SYNC's echo is still on its way) waits for the next echo. A SYNC
    still unanswered :attr:`late_s` after it was sent (at least
    :data:`LATE_AFTER_PERIODS` periods, :data:`LATE_AFTER_MIN_S`) is lost: no
    answer is that late. A drive whose answers lag by more than
    :data:`BEHIND_FRACTION` of that falls behind the SYNC period (an overloaded
    or emulated node): :attr:`behind` is set and the run stops, rather than
    counting its late answers as lost cycles or giving them to the wrong SYNC.

    Without the echo (one matcher per run), the slot of a cycle is estimated
    from the time since the previous cycle's first TPDO, which is exact with a
    steady SYNC (hardware or kernel timing) and counts a late SYNC as a lost cycle.
    """

    def __init__(
        self,
        *,
        first_cob: int,
        period_s: float,
        by_sync: bool,
        put: Callable[[tuple[int, dict[int, bytes] | None]], None],
        send_next: Callable[[int], None],
    ) -> None:
        self.first_cob = first_cob
        self.period_s = period_s
        self.by_sync = by_sync
        self.late_s = scaled(max(LATE_AFTER_PERIODS * period_s, LATE_AFTER_MIN_S))
        self.open: collections.deque[tuple[int, float]] = collections.deque()
        self.syncs = 0  # SYNC echoes seen since the matcher started
        #: The answer being received: (SYNC number, frames); None: it is dropped (stale).
        self.current: tuple[int | None, dict[int, bytes]] | None = None
        self.last_ts: float | None = None
        #: by_sync: the answer being received, waiting for its SYNC's echo (time stamp, frames).
        self.waiting: tuple[float, dict[int, bytes]] | None = None
        #: by_sync: answers dropped as answering no SYNC still open.
        self.stale = 0
        #: When the last SYNC echo or TPDO came, s (time.monotonic).
        self.last_frame_s = time.monotonic()
        self.host_late_s = scaled(HOST_BEHIND_S)
        #: The smallest delay from a SYNC echo's time stamp to its handling here, s.
        self.min_delay_s = math.inf
        #: How much later than that the last SYNC echo was handled, s: the host's lag.
        self.host_lag_s = 0.0
        self.begin(put, send_next, from_sync=0)

    def begin(
        self,
        put: Callable[[tuple[int, dict[int, bytes] | None]], None],
        send_next: Callable[[int], None],
        *,
        from_sync: int | None = None,
    ) -> None:
        """Start a run: its slot 0 is SYNC number ``from_sync`` (``None``: the next echo)."""
        # The receive thread reads these: nothing is emitted until the run is set up.
        self.active = False
        self.put = put
        self.send_next = send_next
        self.sent = 1  # setpoint rows sent so far (row 0 before the run's first SYNC)
        #: The largest time from a SYNC of this run to its answer, s.
        self.max_lateness_s = 0.0
        #: (SYNC cycles, seconds) behind, once the drive fell too far behind in this run.
        self.behind: tuple[int, float] | None = None
        #: Seconds the host was behind the bus, once it fell too far behind in this run.
        self.host_behind: float | None = None
        self.run_from = from_sync
        self.active = True

    def end(self) -> None:
        """The run is over: its answers still coming in are matched and dropped."""
        self.active = False

    def _emit(self, sync: int | None, frames: dict[int, bytes] | None) -> None:
        first = self.run_from
        if self.active and sync is not None and first is not None and sync >= first:
            self.put((sync - first, frames))

    def _next_setpoints(self) -> None:
        if self.active:
            self.send_next(self.sent)
            self.sent += 1

    def on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.last_frame_s = time.monotonic()
        delay_s = time.time() - timestamp
        if delay_s < self.min_delay_s:
            self.min_delay_s = delay_s
        self.host_lag_s = delay_s - self.min_delay_s
        if self.active and self.host_lag_s > self.host_late_s and self.host_behind is None:
            self.host_behind = self.host_lag_s
        if self.run_from is None:
            self.run_from = self.syncs
        self.open.append((self.syncs, timestamp))
        self.syncs += 1
        # Right after SYNC is the earliest moment for the next setpoints.
        self._next_setpoints()
        if self.waiting is not None:
            # An answer came before this SYNC's echo: it is this SYNC's if sent after it.
            answer_ts, frames = self.waiting
            self.waiting = None
            self.current = (self._match(answer_ts), frames)

    def _match(self, timestamp: float) -> int | None:
        """The SYNC of an answer stamped ``timestamp`` (by_sync); ``None``: stale."""
        while self.open and timestamp - self.open[0][1] > self.late_s:
            self._emit(self.open.popleft()[0], None)
        if not self.open or timestamp < self.open[0][1]:
            self.stale += 1
            return None
        sync, sync_ts = self.open.popleft()
        if self.active and self.run_from is not None and sync >= self.run_from:
            lateness_s = timestamp - sync_ts
            self.max_lateness_s = max(self.max_lateness_s, lateness_s)
            if lateness_s > BEHIND_FRACTION * self.late_s and self.behind is None:
                self.behind = (len(self.open) + 1, lateness_s)
        return sync

    def _new_slot(self, timestamp: float) -> int:
        self._next_setpoints()
        if self.last_ts is None or self.current is None or self.current[0] is None:
            slot = 0
        else:
            slot = self.current[0] + max(1, round((timestamp - self.last_ts) / self.period_s))
        self.last_ts = timestamp
        return slot

    def on_tpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.last_frame_s = time.monotonic()
        waiting = self.waiting
        if waiting is not None:
            if can_id != self.first_cob and can_id not in waiting[1]:
                waiting[1][can_id] = bytes(data)  # more of the answer waiting for its SYNC
                return
            # A second answer and still no SYNC echo: the first one answered an older SYNC.
            self.waiting = None
            self.stale += 1
        cycle = self.current
        # A cycle starts with its first TPDO, or with any TPDO the current cycle
        # already has (the first one of the new cycle was lost).
        if cycle is not None and can_id != self.first_cob and can_id not in cycle[1]:
            cycle[1][can_id] = bytes(data)
            return
        if cycle is not None:
            self._emit(*cycle)
        frames = {can_id: bytes(data)}
        if not self.by_sync:
            self.current = (self._new_slot(timestamp), frames)
        elif self.open:
            # A stale answer stays current (SYNC None) so that its other TPDOs are dropped too.
            self.current = (self._match(timestamp), frames)
        else:
            self.current = None
            self.waiting = (timestamp, frames)


def _or(value: NDArray[np.float64] | None, default: NDArray[np.float64]) -> NDArray[np.float64]:
    return default if value is None else value


def _data_sender(network: canopen.Network) -> Callable[[int, bytes], None]:
    """``send(cob_id, data)`` of a data frame: ``network.send_message``, or on the
    in-process link its bus's ``send_data`` (the same frames, without the
    :class:`can.Message` that canopen builds for the bus to copy; six a lockstep cycle)."""
    send_data = getattr(network.bus, "send_data", None)
    if callable(send_data):
        return cast(Callable[[int, bytes], None], send_data)
    return network.send_message
