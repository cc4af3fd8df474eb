"""What the user asked for, as typed and checked values: one frozen dataclass per option group.

The command line (:mod:`tuner.cli.options`) builds these from its option groups; the
commissioning procedures take them. Each checks in ``__post_init__`` that every number
is finite and inside its physical range and raises :class:`tuner.errors.InputError`
with a one-line message naming the command-line option (or the field, where no option
sets it) otherwise: click's ``FloatRange`` lets NaN through, and a NaN safety window
would never trip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from drivers.cia402.experiment import SafetyLimits
from tuner.errors import InputError

ExcitationKind = Literal["prbs", "chirp", "multisine", "step"]
CompensatorMode = Literal["auto", "fir", "notch", "none"]
EXCITATIONS: tuple[ExcitationKind, ...] = ("prbs", "chirp", "multisine", "step")
COMPENSATOR_MODES: tuple[CompensatorMode, ...] = ("auto", "fir", "notch", "none")

#: How far the real resonance may move from the identified one in service (load,
#: position, temperature, wear), as a fraction; the design must hold over it.
DEFAULT_ALLOWANCE = 0.05
#: Largest ``--allowance``: beyond +-30 % the "identified" resonance means little.
MAX_ALLOWANCE = 0.3


def _number(option: str, value: Any) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{option} must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise InputError(f"{option} must be a finite number, got {value!r}")
    return x


def check_positive(option: str, value: Any, unit: str = "") -> float:
    """``value`` as a finite float > 0, else :class:`InputError` naming ``option``."""
    x = _number(option, value)
    if x <= 0.0:
        raise InputError(f"{option} must be > 0{unit}, got {x:g}")
    return x


def check_range(
    option: str, value: Any, lo: float, hi: float, unit: str = "", lo_open: bool = False
) -> float:
    """``value`` as a finite float in [lo, hi] (``(lo, hi]`` with ``lo_open``)."""
    x = _number(option, value)
    if x > hi or x < lo or (lo_open and x == lo):
        bracket = "(" if lo_open else "["
        raise InputError(f"{option} must be in {bracket}{lo:g}, {hi:g}]{unit}, got {x:g}")
    return x


def safety_limits(
    torque_nm: float | None, speed_rad_s: float, travel_rad: float | None
) -> SafetyLimits:
    """The experiment's safety windows from the options, each checked under its option's name."""
    return SafetyLimits(
        torque_nm=None if torque_nm is None else check_positive("--max-torque", torque_nm, " N m"),
        speed_rad_s=check_positive("--max-speed", speed_rad_s, " rad/s"),
        travel_rad=None
        if travel_rad is None
        else check_positive("--max-travel", travel_rad, " rad"),
    )


def check_limits(limits: SafetyLimits) -> None:
    """Check the safety windows of an experiment (torque clamp, speed and travel window)."""
    if limits.torque_nm is not None:
        check_positive("--max-torque", limits.torque_nm, " N m")
    check_positive("--max-speed", limits.speed_rad_s, " rad/s")
    if limits.travel_rad is not None:
        check_positive("--max-travel", limits.travel_rad, " rad")


@dataclass(frozen=True)
class BusOptions:
    """Where the drive is: a CAN bus and node, or the in-process virtual drive.

    Attributes
    ----------
    interface, channel : str or None
        python-can interface name and channel; ``None`` defers to python-can's
        configuration.
    bitrate : int or None
        Bit rate in bit/s, ``None`` to leave the interface's setting.
    node : int
        CANopen node id, 1..127.
    profile : str or None
        Name of a shipped drive profile or path of a profile TOML file.
    sim : bool
        Start the virtual drive in this process on a private ``virtual`` bus.
    sim_plant : pathlib.Path or None
        Plant TOML file of the virtual drive (only with ``sim``).
    sim_emulate : str or None
        Drive family the virtual drive emulates (only with ``sim``; the profile is then
        picked from its identity).
    """

    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    node: int = 1
    profile: str | None = None
    sim: bool = False
    sim_plant: Path | None = None
    sim_emulate: str | None = None

    def __post_init__(self) -> None:
        if not 1 <= self.node <= 127:
            raise InputError(f"--node must be in 1..127, got {self.node}")
        if self.bitrate is not None and self.bitrate < 1:
            raise InputError(f"--bitrate must be >= 1 bit/s, got {self.bitrate}")
        if self.sim_plant is not None and not self.sim:
            raise InputError("--sim-plant needs --sim")
        if self.sim_emulate is not None and not self.sim:
            raise InputError("--sim-emulate needs --sim")
        if self.sim and (self.interface or self.channel):
            raise InputError("--sim runs its own bus: drop --interface/--channel")

    def drive_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :func:`drivers.cia402.open_drive` for these options."""
        return {
            "interface": self.interface,
            "channel": self.channel,
            "bitrate": self.bitrate,
            "node": self.node,
            "profile": self.profile,
            "sim": self.sim,
            "sim_plant": self.sim_plant,
            "sim_emulate": self.sim_emulate,
        }


@dataclass(frozen=True)
class IdentifyOptions:
    """How to excite the axis.

    Attributes
    ----------
    excitation : {"prbs", "chirp", "multisine", "step"}
        Signal injected as torque offset (or target torque with ``open_loop``).
    amplitude_nm : float or None
        Excitation amplitude, N m (default 5 % of the rated torque).
    duration_s : float
        Length of the excitation, s (0.1 .. 600).
    band_hz : (float, float) or None
        Band searched for the resonance (and of chirp/multisine), Hz.
    speed_rad_s : float
        Constant speed held during a closed-loop experiment, rad/s; chosen so
        that speed plus excitation response does not cross zero. Must lie inside
        the speed window.
    loop_gain : float or None
        Multiplier in (0, 1] on the speed-loop gains during the experiment;
        the present gains are restored afterwards.
    open_loop : bool
        Cyclic synchronous torque instead of velocity mode.
    kp, ki : float or None
        The speed-loop gains the drive runs with, N m s/rad and N m/rad, stated by the
        user for a profile without gain objects (closed loop without reading them).
    limits : SafetyLimits
        Torque clamp, speed and travel windows.
    seed : int
        Seed of the PRBS.
    sync_period_s : float or None
        SYNC (capture) period of the experiment, s (the drive's 0x1006 is set to
        it and restored afterwards; ``None``: as the drive has it). The band's
        upper edge follows it.
    """

    excitation: ExcitationKind = "prbs"
    amplitude_nm: float | None = None
    duration_s: float = 4.0
    band_hz: tuple[float, float] | None = None
    speed_rad_s: float = 5.0
    loop_gain: float | None = None
    open_loop: bool = False
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    seed: int = 1
    kp: float | None = None
    ki: float | None = None
    sync_period_s: float | None = None

    def __post_init__(self) -> None:
        if self.sync_period_s is not None:
            check_range("--sync-period", self.sync_period_s, 1e-5, 0.1, " s")
        if self.excitation not in EXCITATIONS:
            raise InputError(f"--excitation must be one of {', '.join(EXCITATIONS)}")
        if self.amplitude_nm is not None:
            check_positive("--amplitude", self.amplitude_nm, " N m")
        check_range("--duration", self.duration_s, 0.1, 600.0, " s")
        if self.band_hz is not None:
            lo = _number("--band", self.band_hz[0])
            hi = _number("--band", self.band_hz[1])
            if not 0.0 < lo < hi:
                raise InputError(f"--band needs 0 < F1 < F2, got {lo:g}:{hi:g}")
        if self.loop_gain is not None:
            check_range("--loop-gain", self.loop_gain, 0.0, 1.0, lo_open=True)
        if self.ki is not None and self.kp is None:
            raise InputError("--ki needs --kp (the speed controller the drive runs)")
        if self.kp is not None:
            check_positive("--kp", self.kp, " N m s/rad")
            if self.ki is not None and not (math.isfinite(self.ki) and self.ki >= 0.0):
                raise InputError(f"--ki must be a finite number >= 0, got {self.ki:g} N m/rad")
            if self.open_loop:
                raise InputError("--kp/--ki are for a closed-loop experiment: drop --open-loop")
            if self.loop_gain is not None:
                raise InputError(
                    "--loop-gain needs gains the drive's objects hold; with --kp/--ki scale them "
                    "yourself"
                )
        check_limits(self.limits)
        speed = _number("--speed", self.speed_rad_s)
        if abs(speed) >= self.limits.speed_rad_s:
            raise InputError(
                f"--speed {speed:g} is outside the speed window "
                f"(--max-speed {self.limits.speed_rad_s:g})"
            )


@dataclass(frozen=True)
class CsvOptions:
    """How to read recorded CSV data (``identify --from-csv``).

    Attributes
    ----------
    time_column : str
        Column of the sample time, s.
    sample_rate_hz : float or None
        Sample rate, Hz, instead of a time column.
    torque_column, speed_column : str
        Columns of the torque demand (N m) and the measured speed (rad/s).
    injected_column : str or None
        Column of the injected torque offset, N m (closed-loop data); without it
        the data are taken as open loop.
    feedback : {"motor", "load"}
        Which side's speed the data hold.
    delimiter : str
        Field separator (one character).
    position_column : str or None
        Column of a measured position, rad, differentiated into the speed
        (instead of ``speed_column``).
    kp_nm_s_rad, ki_nm_rad : float or None
        The PI speed controller that ran during closed-loop data, N m s/rad and N m/rad.
    control_period_s : float or None
        Its control period, s (required with ``kp_nm_s_rad``).
    current_loop_pole_rad_s : float or None
        The drive's current-loop double pole, rad/s, if known (else the fit's delay
        stands for the current loop's lag).
    loop_from_run : str or None
        A run whose identification capture describes the loop instead.
    """

    time_column: str = "time_s"
    sample_rate_hz: float | None = None
    torque_column: str = "torque_nm"
    speed_column: str = "speed_rad_s"
    injected_column: str | None = None
    feedback: Literal["motor", "load"] = "motor"
    delimiter: str = ","
    position_column: str | None = None
    kp_nm_s_rad: float | None = None
    ki_nm_rad: float | None = None
    control_period_s: float | None = None
    current_loop_pole_rad_s: float | None = None
    loop_from_run: str | None = None

    def __post_init__(self) -> None:
        if self.sample_rate_hz is not None:
            check_positive("--sample-rate", self.sample_rate_hz, " Hz")
        if self.feedback not in ("motor", "load"):
            raise InputError(f"--feedback must be motor or load, got {self.feedback!r}")
        if len(self.delimiter) != 1 or self.delimiter in '\r\n"':
            raise InputError(f"--delimiter must be one character, got {self.delimiter!r}")
        if self.kp_nm_s_rad is not None:
            check_positive("--kp", self.kp_nm_s_rad, " N m s/rad")
        if self.ki_nm_rad is not None and not (
            math.isfinite(self.ki_nm_rad) and self.ki_nm_rad >= 0.0
        ):
            raise InputError(f"--ki must be >= 0 N m/rad, got {self.ki_nm_rad!r}")
        if self.control_period_s is not None:
            check_positive("--control-period", self.control_period_s, " s")
        if self.current_loop_pole_rad_s is not None:
            check_positive("--current-loop-pole", self.current_loop_pole_rad_s, " rad/s")

    def check_loop(self) -> None:
        """Refuse a loop description that does not go together (:class:`InputError`).

        Separate from the per-value checks: ``--kp``/``--ki`` come from the identify
        options and join these only when the data are a CSV file.
        """
        if self.current_loop_pole_rad_s is not None and self.kp_nm_s_rad is None:
            raise InputError("--current-loop-pole needs --kp (it describes that loop)")
        if self.ki_nm_rad is not None and self.kp_nm_s_rad is None:
            raise InputError("--ki needs --kp (the speed controller of the data)")
        if self.kp_nm_s_rad is not None and self.control_period_s is None:
            raise InputError("--kp needs --control-period (the speed loop's period, s)")
        if self.kp_nm_s_rad is not None and self.loop_from_run is not None:
            raise InputError("give --kp/--ki or --loop-from-run, not both")
        if (self.kp_nm_s_rad is not None or self.loop_from_run) and not self.injected_column:
            raise InputError(
                "a closed-loop record needs the injected torque: give --injected-column "
                "with --kp or --loop-from-run"
            )

    @property
    def describes_loop(self) -> bool:
        """Whether the options say which speed loop ran during the data."""
        return self.kp_nm_s_rad is not None or self.loop_from_run is not None

    def columns(self) -> dict[str, Any]:
        """Keyword arguments of :func:`tuner.commissioning.analysis.capture_from_csv`."""
        return {
            "time_column": self.time_column,
            "sample_rate_hz": self.sample_rate_hz,
            "torque_column": self.torque_column,
            "speed_column": self.speed_column,
            "injected_column": self.injected_column,
            "delimiter": self.delimiter,
            "position_column": self.position_column,
        }


@dataclass(frozen=True)
class DesignOptions:
    """How to design the compensator (``apply``, ``tune``).

    Attributes
    ----------
    compensator : {"auto", "fir", "notch", "none"}
        Compensator to design; ``auto`` picks the one allowing the largest gain.
    notch_damping : float
        Pole damping of the notch, 0.05 .. 1.
    allowance : float
        How far the resonance may move in service, as a fraction (0 .. 0.3); the
        design must keep the margins over the identified resonance +- this.
    exact_fir : bool
        FIR delay exactly T_osc/2 (the paper) instead of biased to the safe side.
    """

    compensator: CompensatorMode = "auto"
    notch_damping: float = 0.5
    allowance: float = DEFAULT_ALLOWANCE
    exact_fir: bool = False

    def __post_init__(self) -> None:
        if self.compensator not in COMPENSATOR_MODES:
            raise InputError(f"--compensator must be one of {', '.join(COMPENSATOR_MODES)}")
        check_range("--notch-damping", self.notch_damping, 0.05, 1.0)
        check_range("--allowance", self.allowance, 0.0, MAX_ALLOWANCE)

    @property
    def robust_fir(self) -> bool:
        """Bias the FIR delay to the safe side of its stability cliff."""
        return not self.exact_fir


@dataclass(frozen=True)
class VerifyOptions:
    """Pass criteria and test signals of ``verify``.

    Attributes
    ----------
    min_gm_db, min_pm_deg : float
        Smallest gain margin (dB, >= 0) and phase margin (deg, 0 .. 180) that pass.
    max_model_mismatch_db : float
        Largest difference between measured and model gain margin, dB.
    max_residual : float
        Largest residual oscillation at f_osc after the speed step, relative to the step.
    step_rad_s : float
        Speed reference step, rad/s (the paper's 100 r/min is 10.5 rad/s); not zero,
        and the stepped speed must stay inside the speed window (:meth:`check_window`).
    load_step_nm : float or None
        Load torque step where the drive has a load-torque input (default 10 % rated), N m.
    allow_none : bool
        Verify even when no compensator is active in the drive.
    min_drift : float or None
        Resonance drift (fraction, 0 .. 0.3) over which the model loop must keep the
        margins, either way; ``None``: the design allowance (``tune``'s
        ``--allowance``, else :data:`DEFAULT_ALLOWANCE`), see :attr:`required_drift`.
    model_only : bool
        A margin the open-loop measurement could not locate passes on the model's
        value alone (and the verdict says so); without it, it fails as not measured.
    """

    min_gm_db: float = 8.0
    min_pm_deg: float = 45.0
    max_model_mismatch_db: float = 2.0
    max_residual: float = 0.02
    step_rad_s: float = 10.5
    load_step_nm: float | None = None
    allow_none: bool = False
    min_drift: float | None = None
    model_only: bool = False

    def __post_init__(self) -> None:
        check_range("--min-gm", self.min_gm_db, 0.0, 60.0, " dB")
        if self.min_drift is not None:
            check_range("--min-drift", self.min_drift, 0.0, MAX_ALLOWANCE)
        check_range("--min-pm", self.min_pm_deg, 0.0, 180.0, " deg")
        check_positive("max_model_mismatch_db", self.max_model_mismatch_db, " dB")
        check_range("--max-residual", self.max_residual, 0.0, 1.0)
        step = _number("--step", self.step_rad_s)
        if step == 0.0:
            raise InputError("--step must not be 0 rad/s")
        if self.load_step_nm is not None:
            _number("load_step_nm", self.load_step_nm)

    @property
    def required_drift(self) -> float:
        """The drift (fraction) the margins must cover either way to pass."""
        return DEFAULT_ALLOWANCE if self.min_drift is None else self.min_drift

    def check_window(self, identify: IdentifyOptions) -> None:
        """Raise :class:`InputError` when the stepped speed leaves the speed window."""
        stepped = identify.speed_rad_s + self.step_rad_s
        window = identify.limits.speed_rad_s
        if abs(stepped) >= window:
            raise InputError(
                f"--step {self.step_rad_s:g} takes the speed to {stepped:g} rad/s, outside the "
                f"speed window (--max-speed {window:g})"
            )
