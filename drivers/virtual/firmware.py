"""The drive firmware of the virtual drive, at the control period.

Per control period: sample the speed sensor (feedback side, white noise,
quantisation), run the speed PI in the paper's incremental form
(``dM = Kp d(error) + Ki T error``, accumulated and clamped to the torque
limit), pass its output through the series compensator (none, FIR with a
fractional delay, notch by K1..K5, notch by frequency and damping), add the
torque offset, clamp to the torque limit, and hold the result for one period
(after ``computation_delay_samples`` periods) on the plant of
:mod:`drivers.virtual.plant`, whose discretisation includes the current loop.

The compensator filters the accumulated PI output; as it is linear this is
the paper's filtering of every increment. In cyclic synchronous torque mode the
speed loop is open: the compensator's input is the target torque. Trips
(overspeed, torque limit held too long) set :attr:`Firmware.trip_code` to a
CiA 402 error code and switch the torque off; the node turns that into a fault
and an EMCY frame.
"""

from __future__ import annotations

import math
import random

from drivers.virtual.plant import DiscretePlant, PlantConfig

MODE_CSV = 9
MODE_CST = 10

COMP_NONE = 0
COMP_FIR = 1
COMP_NOTCH_K = 2
COMP_NOTCH_FREQ = 3

MAX_FIR_DELAY_S = 0.1
# Leaky saturation timer: +T per saturated period, -T otherwise; trip above this.
TORQUE_LIMIT_TRIP_S = 0.1

ERR_OVERSPEED = 0x8400  # CiA 402: velocity speed controller (overspeed)
ERR_TORQUE_LIMIT = 0x8311  # CiA 402: excess torque
ERR_HEARTBEAT = 0x8130  # CiA 301: life guard / heartbeat error
ERR_COMMUNICATION = 0x8100  # CiA 301: communication (the bus failed)
ERR_PARAMETER = 0x6320  # CiA 301: parameter error (an unstable compensator diverged)
#: A compensator output beyond this many torque limits has diverged (unstable K1..K5):
#: trip long before the filter state overflows to inf/NaN.
DIVERGED_LIMITS = 1e3


def notch_coefficients(
    frequency_hz: float, zeta_z: float, zeta_p: float, period_s: float
) -> tuple[float, float, float, float, float]:
    """K1..K5 of the notch by matched pole-zero mapping, DC gain exactly 1.

    ``W(z) = (K3 z^2 - K4 z + K5) / (z^2 - K1 z + K2)`` with the zeros at
    ``exp(s T)`` of ``s^2 + 2 zeta_z w s + w^2`` and the poles at those of
    ``s^2 + 2 zeta_p w s + w^2``, ``w = 2 pi frequency_hz``.

    Parameters
    ----------
    frequency_hz : float
        Notch frequency, Hz (below the Nyquist frequency).
    zeta_z, zeta_p : float
        Damping of the zeros and of the poles, in [0, 1).
    period_s : float
        Control period, s.

    Returns
    -------
    tuple of 5 floats
        K1, K2, K3, K4, K5.
    """
    wt = 2.0 * math.pi * frequency_hz * period_s

    def pair(zeta: float) -> tuple[float, float]:
        r = math.exp(-zeta * wt)
        return 2.0 * r * math.cos(wt * math.sqrt(1.0 - zeta * zeta)), r * r

    k1, k2 = pair(zeta_p)
    a1, a2 = pair(zeta_z)
    gain = (1.0 - k1 + k2) / (1.0 - a1 + a2)
    return k1, k2, gain, gain * a1, gain * a2


class Firmware:
    """Speed loop, compensator, limits and sensor around a :class:`DiscretePlant`.

    Parameters
    ----------
    cfg : PlantConfig
        The plant and the drive's fixed properties.

    Notes
    -----
    All attributes are SI units (N m, rad/s, s). The node writes parameters
    and setpoints directly; call :meth:`compensator_changed` after changing
    any compensator attribute so the filter restarts without a bump.
    """

    def __init__(self, cfg: PlantConfig) -> None:
        self.cfg = cfg
        self.plant = DiscretePlant(cfg)
        self.period_s = cfg.control_period_s
        self._rng = random.Random(cfg.seed)
        # The sensor's constants and the noise source, bound once: read 9 times a SYNC.
        self._gauss = self._rng.gauss
        self._noise_rad_s = cfg.noise_rad_s
        self._quantum_rad_s = cfg.quantum_rad_s
        # Parameters (written by the node).
        self.kp = 0.5
        self.ki = 5.0
        self.comp_type = COMP_NONE
        self.fir_delay_s = 0.0
        self.fir_w0 = 0.5
        self.fir_w1 = 0.5
        self.notch_k: tuple[float, float, float, float, float] = (0.0, 0.0, 1.0, 0.0, 0.0)
        self.notch_frequency_hz = 150.0
        self.notch_zeta_z = 0.005
        self.notch_zeta_p = 0.5
        self.feedback_load = cfg.feedback == "load"
        #: Raw values of an emulated family's vendor objects (drivers.virtual.families).
        self.vendor_raw: dict[tuple[int, int], float] = {}
        # Torque-reference biquads (an emulated Ingenia's): (b0, b1, b2), (a1, a2) per stage.
        self._biquads: list[tuple[tuple[float, float, float], tuple[float, float]]] = []
        self._bq_state: list[list[float]] = []
        self.max_torque_nm = cfg.torque_limit_nm
        self.max_speed_rad_s = 400.0
        # Setpoints (latched at SYNC by the node).
        self.mode = MODE_CSV
        self.target_velocity_rad_s = 0.0
        self.target_torque_nm = 0.0
        self.torque_offset_nm = 0.0
        self.load_torque_nm = 0.0
        # Operation: 0 off, 1 enabled, 2 quick stop (speed loop to zero).
        self.operation = 0
        self.trip_code: int | None = None
        # Outputs of the last sample.
        self.speed_meas_rad_s = 0.0
        self.load_speed_meas_rad_s = 0.0
        self.motor_speed_meas_rad_s = 0.0
        self.demand_nm = 0.0
        self.limit_active = False
        self.time_s = 0.0
        self._delay_fifo = [0.0] * cfg.computation_delay_samples
        self._fir_len = int(MAX_FIR_DELAY_S / self.period_s) + 3
        self._reset_controller()
        self.compensator_changed()

    # -- state resets ---------------------------------------------------------------------
    def _reset_controller(self) -> None:
        self._acc_nm = 0.0
        self._e_prev = 0.0
        self._sat_s = 0.0
        self._comp_in = 0.0
        self._bq_in = 0.0
        if self._biquads:
            self._restart_biquads()

    def compensator_changed(self) -> None:
        """Restart the compensator in steady state at its present input."""
        x0 = self._comp_in
        self._fir_buf = [x0] * self._fir_len
        self._fir_pos = 0
        d = self.fir_delay_s / self.period_s
        self._fir_n = math.floor(d)
        self._fir_frac = d - self._fir_n
        if self.comp_type == COMP_NOTCH_FREQ:
            self._k = notch_coefficients(
                self.notch_frequency_hz, self.notch_zeta_z, self.notch_zeta_p, self.period_s
            )
        else:
            self._k = self.notch_k
        k1, k2, k3, k4, k5 = self._k
        den = 1.0 - k1 + k2
        g = (k3 - k4 + k5) / den if den != 0.0 else 1.0
        self._nx1 = self._nx2 = x0
        self._ny1 = self._ny2 = g * x0

    def set_biquad(self, stage: int, b: tuple[float, float, float], a: tuple[float, float]) -> None:
        """Set one torque-reference biquad (``a0 = 1``), restarting it in steady state.

        Stages run in series on the torque reference after the compensator and the
        torque offset (a drive's current-reference filters), before the torque limit.
        """
        while len(self._biquads) <= stage:
            self._biquads.append(((1.0, 0.0, 0.0), (0.0, 0.0)))
            self._bq_state.append([0.0, 0.0])
        self._biquads[stage] = (b, a)
        self._restart_biquads()

    def _restart_biquads(self) -> None:
        # Steady state at the present input x0 (transposed direct form II): y = g x0,
        # s1 = (b1 + b2 - g (a1 + a2)) x0, s2 = (b2 - g a2) x0, so no bump at a change.
        x = self._bq_in
        for n, ((b0, b1, b2), (a1, a2)) in enumerate(self._biquads):
            den = 1.0 + a1 + a2
            g = (b0 + b1 + b2) / den if den != 0.0 else 1.0
            self._bq_state[n] = [(b1 + b2 - g * (a1 + a2)) * x, (b2 - g * a2) * x]
            x = g * x

    def _run_biquads(self, x: float) -> float:
        self._bq_in = x
        for n, ((b0, b1, b2), (a1, a2)) in enumerate(self._biquads):
            s = self._bq_state[n]
            y = b0 * x + s[0]
            s[0] = b1 * x - a1 * y + s[1]
            s[1] = b2 * x - a2 * y
            x = y
        return x

    def set_operation(self, operation: int) -> None:
        """Switch the power stage: 0 torque off, 1 operation enabled, 2 quick stop."""
        if operation != self.operation:
            if self.operation == 0:
                self._reset_controller()
                self.compensator_changed()
            self.operation = operation

    def reset_setpoints(self) -> None:
        """Clear the setpoints (torque off)."""
        self.target_velocity_rad_s = 0.0
        self.target_torque_nm = 0.0
        self.torque_offset_nm = 0.0

    # -- one control period -----------------------------------------------------------------
    def _measure(self, speed: float) -> float:
        noise = self._noise_rad_s
        if noise > 0.0:
            speed += self._gauss(0.0, noise)
        q = self._quantum_rad_s
        if q > 0.0:
            speed = q * math.floor(speed / q + 0.5)
        return speed

    def _control(self) -> None:
        """Sample the sensor and compute the torque demand for this period."""
        x = self.plant.x
        meas = self._measure(x[3] if self.feedback_load else x[2])
        self.speed_meas_rad_s = meas
        op = self.operation
        if op == 0:
            self.demand_nm = 0.0
            self.limit_active = False
            return
        limit = min(self.max_torque_nm, self.cfg.torque_limit_nm)
        if self.mode == MODE_CSV or op == 2:
            ref = self.target_velocity_rad_s if op == 1 else 0.0
            e = ref - meas
            acc = self._acc_nm + self.kp * (e - self._e_prev) + self.ki * self.period_s * e
            self._e_prev = e
            # Clamping the accumulated output is the incremental form's anti-windup.
            acc = limit if acc > limit else (-limit if acc < -limit else acc)
            self._acc_nm = acc
            xin = acc
        else:
            xin = self.target_torque_nm
        self._comp_in = xin
        ctype = self.comp_type
        if ctype == COMP_FIR:
            buf, n_len = self._fir_buf, self._fir_len
            pos = (self._fir_pos + 1) % n_len
            buf[pos] = xin
            self._fir_pos = pos
            i = pos - self._fir_n
            f = self._fir_frac
            xd = (1.0 - f) * buf[i % n_len] + f * buf[(i - 1) % n_len]
            y = self.fir_w0 * xin + self.fir_w1 * xd
        elif ctype != COMP_NONE:
            k1, k2, k3, k4, k5 = self._k
            y = k1 * self._ny1 - k2 * self._ny2 + k3 * xin - k4 * self._nx1 + k5 * self._nx2
            self._nx2, self._nx1 = self._nx1, xin
            self._ny2, self._ny1 = self._ny1, y
        else:
            y = xin
        if not abs(y) <= DIVERGED_LIMITS * limit:  # also catches NaN
            self._trip(ERR_PARAMETER)
            self.compensator_changed()  # no inf/NaN left in the filter state
            return
        y += self.torque_offset_nm
        if self._biquads:
            y = self._run_biquads(y)
        if y > limit or y < -limit:
            y = limit if y > 0.0 else -limit
            self.limit_active = True
            self._sat_s += self.period_s
            if self._sat_s > TORQUE_LIMIT_TRIP_S:
                self._trip(ERR_TORQUE_LIMIT)
                return
        else:
            self.limit_active = False
            if self._sat_s > 0.0:
                self._sat_s = max(0.0, self._sat_s - self.period_s)
        if abs(meas) > self.max_speed_rad_s:
            self._trip(ERR_OVERSPEED)
            return
        self.demand_nm = y

    def _trip(self, code: int) -> None:
        if self.trip_code is None:
            self.trip_code = code
        self.operation = 0
        self.demand_nm = 0.0
        self.limit_active = False
        self._reset_controller()

    def _apply(self) -> None:
        u = self.demand_nm
        fifo = self._delay_fifo
        if fifo:
            fifo.append(u)
            u = fifo.pop(0)
        plant = self.plant
        plant.x = plant.step_state(plant.x, u, self.load_torque_nm)
        self.time_s += self.period_s

    # -- one SYNC cycle ----------------------------------------------------------------------
    def begin_cycle(self) -> None:
        """Sample at t_k and compute the first torque demand of the cycle.

        Both speeds are measured at t_k (the one not fed back with its own noise).
        """
        self._control()
        if self.feedback_load:
            self.load_speed_meas_rad_s = self.speed_meas_rad_s
            self.motor_speed_meas_rad_s = self._measure(self.plant.x[2])
        else:
            self.motor_speed_meas_rad_s = self.speed_meas_rad_s
            self.load_speed_meas_rad_s = self._measure(self.plant.x[3])

    def finish_cycle(self, periods: int) -> None:
        """Run the control periods of [t_k, t_k+1) (``periods`` of them)."""
        self._apply()
        if periods > 1 and self.operation != 0 and not self._biquads:
            self._run_enabled(periods - 1)
        else:
            for _ in range(periods - 1):
                self._control()
                self._apply()

    def _run_enabled(self, n: int) -> None:
        """``n`` times :meth:`_control` then :meth:`_apply`, the power stage on.

        The same arithmetic in the same order on local variables (the samples are
        bit-identical): the per-period attribute look-ups and calls were most of the
        virtual drive's time a SYNC. Nothing writes the parameters during a cycle
        (the node holds its lock), so they are read once. A trip hands the state back
        and the remaining periods run through :meth:`_control` (torque off).
        """
        plant = self.plant
        step = plant.step_state
        x = plant.x
        load_nm = self.load_torque_nm
        fifo = self._delay_fifo
        period_s = self.period_s
        time_s = self.time_s
        fb = 3 if self.feedback_load else 2
        noise, gauss, quantum = self._noise_rad_s, self._gauss, self._quantum_rad_s
        op = self.operation
        limit = min(self.max_torque_nm, self.cfg.torque_limit_nm)
        diverged = DIVERGED_LIMITS * limit
        speed_loop = self.mode == MODE_CSV or op == 2
        ref = self.target_velocity_rad_s if op == 1 else 0.0
        kp, ki_t = self.kp, self.ki * self.period_s
        acc, e_prev = self._acc_nm, self._e_prev
        target_nm, offset_nm = self.target_torque_nm, self.torque_offset_nm
        ctype = self.comp_type
        buf, n_len, pos = self._fir_buf, self._fir_len, self._fir_pos
        fir_n, frac, w0, w1 = self._fir_n, self._fir_frac, self.fir_w0, self.fir_w1
        k1, k2, k3, k4, k5 = self._k
        nx1, nx2, ny1, ny2 = self._nx1, self._nx2, self._ny1, self._ny2
        sat_s, max_speed = self._sat_s, self.max_speed_rad_s
        limit_active, meas, xin, demand = (
            self.limit_active,
            self.speed_meas_rad_s,
            self._comp_in,
            self.demand_nm,
        )
        trip = 0
        done = 0
        while done < n:
            done += 1
            # _control
            meas = x[fb]
            if noise > 0.0:
                meas += gauss(0.0, noise)
            if quantum > 0.0:
                meas = quantum * math.floor(meas / quantum + 0.5)
            if speed_loop:
                e = ref - meas
                acc = acc + kp * (e - e_prev) + ki_t * e
                e_prev = e
                acc = limit if acc > limit else (-limit if acc < -limit else acc)
                xin = acc
            else:
                xin = target_nm
            if ctype == COMP_FIR:
                pos = (pos + 1) % n_len
                buf[pos] = xin
                i = pos - fir_n
                xd = (1.0 - frac) * buf[i % n_len] + frac * buf[(i - 1) % n_len]
                y = w0 * xin + w1 * xd
            elif ctype != COMP_NONE:
                y = k1 * ny1 - k2 * ny2 + k3 * xin - k4 * nx1 + k5 * nx2
                nx2, nx1 = nx1, xin
                ny2, ny1 = ny1, y
            else:
                y = xin
            if not abs(y) <= diverged:  # also catches NaN
                trip = ERR_PARAMETER
                break
            y += offset_nm
            if y > limit or y < -limit:
                y = limit if y > 0.0 else -limit
                limit_active = True
                sat_s += period_s
                if sat_s > TORQUE_LIMIT_TRIP_S:
                    trip = ERR_TORQUE_LIMIT
                    break
            else:
                limit_active = False
                if sat_s > 0.0:
                    sat_s = max(0.0, sat_s - period_s)
            if abs(meas) > max_speed:
                trip = ERR_OVERSPEED
                break
            demand = y
            # _apply
            u = demand
            if fifo:
                fifo.append(u)
                u = fifo.pop(0)
            x = step(x, u, load_nm)
            time_s += period_s
        plant.x = x
        self.time_s = time_s
        self.speed_meas_rad_s = meas
        self._acc_nm, self._e_prev, self._comp_in = acc, e_prev, xin
        self._fir_pos = pos
        self._nx1, self._nx2, self._ny1, self._ny2 = nx1, nx2, ny1, ny2
        self._sat_s, self.limit_active, self.demand_nm = sat_s, limit_active, demand
        if trip:
            self._trip(trip)
            if trip == ERR_PARAMETER:
                self.compensator_changed()  # no inf/NaN left in the filter state
            self._apply()
            for _ in range(n - done):
                self._control()
                self._apply()

    @property
    def position_rad(self) -> float:
        """Motor angle, rad."""
        return self.plant.x[0]

    @property
    def load_speed_rad_s(self) -> float:
        """True load speed, rad/s (for tests of the physics)."""
        return self.plant.x[3]
