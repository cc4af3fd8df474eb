"""The drive link: a CiA 402 drive seen through canopen.

Modules: :mod:`.states` (the standard's vocabulary), :mod:`.dictionary` (the host's
object dictionary from a profile), :mod:`.experiment` (SYNC cycles, PDOs, windows),
:mod:`.drive` (:class:`Drive`), :mod:`.connect` (:func:`open_drive`, :func:`connect_drive`).

Public API (stable; tuner.commissioning.identify builds on it)
------------------------------------------------
``open_drive(*, interface=None, channel=None, bitrate=None, node=1, profile=None,
sim=False, sim_plant=None, sim_state_file=None, listeners=(), timeout_s=2.0)``
    Context manager yielding a connected :class:`Drive`. ``sim=True`` starts the
    virtual drive on a private in-process ``virtual`` channel (lockstep timing;
    state file in a temporary directory unless ``sim_state_file``); otherwise the
    bus comes from :func:`drivers.bus.open_bus` (fixed-period timing). Profile
    default: ``virtual`` with ``sim``, else ``generic-cia402``.
``connect_drive(bus, *, node=1, profile=None, listeners=(), timeout_s=2.0,
lockstep=False, channel_label=None, request_heartbeat=True, own_echo=False,
sdo_timeout_s=None)``
    The same on a bus the caller opened and keeps (tests, tools).
``Drive``
    ``identity`` (:class:`Identity`), ``profile``, ``node_id``, ``channel_label``,
    ``read(name) -> float``, ``read_raw(name)``, ``write(name, value)``,
    ``read_many(names) -> dict``, ``write_many(mapping)``, ``has(name)``,
    ``store_parameters()``, ``nmt_state``, ``statusword``, ``cia402_state``, ``mode``,
    ``faults`` (list of :class:`Fault`), ``fault_text()``, ``loop``
    (:class:`drivers.profile.DriveLoop`), ``rated_torque_nm``, ``sample_period_s``,
    ``enable(mode)``, ``disable()``, ``quick_stop()``, ``fault_reset()``,
    ``clear_fault(timeout_s=None) -> FaultReset`` (what the fault was, then reset),
    ``check_at_rest(limits=None)``, ``check_single_master()``, and
    ``experiment(mode="velocity"|"torque", limits=SafetyLimits(torque_nm=None,
    speed_rad_s=60.0, travel_rad=20*pi), *, max_lost_fraction=0.01, lockstep=None,
    reset_fault=False)`` -> context manager yielding a
    :class:`drivers.cia402.experiment.Experiment` whose ``run(*, target_velocity_rad_s=0.0,
    torque_offset_nm=None, target_torque_nm=None, load_torque_nm=None, n_cycles=None,
    progress=None) -> drivers.capture.Capture``. Leaving the ``with`` block in any way
    ends in quick stop and disable.
Errors: everything raised is a :class:`drivers.errors.DriveError` subclass
(``ProfileError`` for bad names/values, ``SdoError`` with ``abort_code``).
"""

from drivers.cia402.connect import connect_drive, open_drive
from drivers.cia402.drive import Drive
from drivers.cia402.experiment import Experiment, SafetyLimits
from drivers.cia402.states import Fault, Identity, state_from_statusword

__all__ = [
    "Drive",
    "Experiment",
    "Fault",
    "Identity",
    "SafetyLimits",
    "connect_drive",
    "open_drive",
    "state_from_statusword",
]
