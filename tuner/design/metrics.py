"""Numbers a commissioning engineer reads off a measured response.

Step metrics (overshoot, recovery time, residual oscillation at the resonance) and
the correction of a measured open loop for the host's setpoint hold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

ComplexArray = NDArray[np.complex128]


@dataclass(frozen=True)
class StepMetrics:
    """What a step response shows (a speed-reference step or a load-torque step).

    Attributes
    ----------
    step_size : float
        Size of the commanded change: rad/s for a speed step, N m for a load step.
    overshoot : float
        Speed step: peak excursion past the final value relative to the measured
        change (0.12 = 12 %). ``nan`` for a load step (it commands no speed change,
        so a ratio to it would divide by noise) and when the speed did not follow.
    residual_oscillation : float
        Amplitude of the component at ``resonance_hz`` after ``settle_s``, relative
        to ``step_size`` (speed step: fraction; load step: rad/s per N m).
    residual_amplitude : float
        The same amplitude in the response's unit, rad/s.
    peak_deviation : float
        Largest deviation from the initial value, rad/s (load step: the speed dip).
    resonance_hz : float
        Frequency the residual oscillation was measured at, Hz.
    recovery_s : float
        Time from the step until the response, averaged over one resonance period,
        stays within a band (speed step: 5 % of the step around the final value; load
        step: 10 % of the dip, at least 4x the noise, around the speed before the
        step), s. ``nan`` when it does not within the capture.
    """

    step_size: float
    overshoot: float
    residual_oscillation: float
    residual_amplitude: float
    peak_deviation: float
    resonance_hz: float
    recovery_s: float = math.nan

    def as_dict(self) -> dict[str, float]:
        return {
            "step_size": self.step_size,
            "overshoot": self.overshoot,
            "residual_oscillation": self.residual_oscillation,
            "residual_amplitude": self.residual_amplitude,
            "peak_deviation": self.peak_deviation,
            "resonance_hz": self.resonance_hz,
            "recovery_s": self.recovery_s,
        }


def tone_amplitude(values: ArrayLike, sample_period_s: float, freq_hz: float) -> float:
    """Amplitude of a sinusoid at ``freq_hz`` in ``values`` (least squares, linear trend removed).

    Parameters
    ----------
    values : array_like, shape (n,)
        Uniformly sampled signal.
    sample_period_s : float
        Sample period, s.
    freq_hz : float
        Frequency of the tone, Hz.
    """
    y = np.asarray(values, dtype=float)
    y = y[np.isfinite(y)]
    if y.size < 8:
        return math.nan
    t = np.arange(y.size) * sample_period_s
    w = 2.0 * math.pi * freq_hz
    basis = np.column_stack([np.ones_like(t), t, np.cos(w * t), np.sin(w * t)])
    coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
    return float(math.hypot(coef[2], coef[3]))


def _recovery_s(
    after: NDArray[np.float64],
    target: float,
    band: float,
    sample_period_s: float,
    resonance_hz: float,
) -> float:
    """Time until the response, averaged over one resonance period, stays within ``band``
    of ``target``."""
    n_avg = max(1, round(1.0 / (resonance_hz * sample_period_s))) if resonance_hz > 0 else 1
    if after.size < n_avg + 1 or not band > 0.0:
        return math.nan
    # A centred moving average removes the resonance and most sensor noise.
    smooth = np.convolve(after, np.ones(n_avg) / n_avg, mode="valid")
    outside = np.nonzero(~(np.abs(smooth - target) <= band))[0]
    if outside.size == 0:
        return 0.0
    last = int(outside[-1]) + 1
    if last >= smooth.size - max(1, round(0.05 * smooth.size)):
        return math.nan  # still outside at the end of the capture
    return (last + 0.5 * n_avg) * sample_period_s


def step_metrics(
    response: ArrayLike,
    sample_period_s: float,
    step_index: int,
    step_size: float,
    resonance_hz: float,
    settle_s: float | None = None,
    tail_s: float = 0.25,
    kind: Literal["speed", "load"] = "speed",
) -> StepMetrics:
    """Metrics of a step response.

    Parameters
    ----------
    response : array_like, shape (n,)
        Measured speed, rad/s, one sample per period.
    sample_period_s : float
        Sample period, s.
    step_index : int
        Sample at which the step was commanded.
    step_size : float
        Size of the commanded change: rad/s (speed step) or N m (load step; the
        residual is then per N m).
    resonance_hz : float
        Where to look for a residual oscillation, Hz.
    settle_s : float, optional
        Time after the step before the residual oscillation is measured, s. By
        default 20 ms or two periods of ``resonance_hz``, the longer: the step's own
        edge has content at the resonance for about that long, which a capture read
        at another rate weighs differently (a 40 Hz mode read at 1 and 6 ms gave
        1.3 and 2.7 % at 20 ms, 0.4 and 0.5 % at 50 ms).
    tail_s : float
        Length of the window the residual is measured in, s.
    kind : {"speed", "load"}
        A speed-reference step or a load-torque step (no overshoot ratio: the
        commanded speed does not change).
    """
    y = np.asarray(response, dtype=float)
    before = y[max(0, step_index - 50) : step_index]
    initial = float(np.nanmean(before)) if before.size else float(y[0])
    noise = float(np.nanstd(before)) if before.size > 2 else 0.0
    after = y[step_index:]
    n_tail = max(8, round(0.2 * after.size))
    final = float(np.nanmean(after[-n_tail:]))
    change = final - initial
    deviation = float(np.nanmax(np.abs(after - initial)))
    size = abs(step_size) if step_size else 1.0
    if kind == "speed":
        direction = math.copysign(1.0, step_size) if step_size else 1.0
        peak = float(np.nanmax((after - final) * direction))
        # A speed that did not follow the step has no meaningful overshoot ratio.
        followed = change * direction >= 0.5 * size
        overshoot = max(0.0, peak) / abs(change) if followed else math.nan
        band, target = 0.05 * size, final
    else:
        overshoot = math.nan
        # The reference did not change: recovered means back at the speed before.
        band, target = max(0.1 * deviation, 4.0 * noise), initial
    if settle_s is None:
        settle_s = max(0.02, 2.0 / resonance_hz) if resonance_hz > 0.0 else 0.02
    start = step_index + round(settle_s / sample_period_s)
    stop = start + round(tail_s / sample_period_s)
    residual = tone_amplitude(y[start:stop], sample_period_s, resonance_hz)
    return StepMetrics(
        step_size=step_size,
        overshoot=overshoot,
        residual_oscillation=residual / size,
        residual_amplitude=residual,
        peak_deviation=deviation,
        resonance_hz=resonance_hz,
        recovery_s=_recovery_s(after, target, band, sample_period_s, resonance_hz),
    )


def hold_response(freq_hz: ArrayLike, sample_period_s: float) -> ComplexArray:
    """Frequency response of the host's zero-order hold, sinc(f T) exp(-j pi f T).

    The host updates the injected torque once per SYNC period while the drive
    runs its loop faster, so a measured complementary sensitivity carries this
    factor (aliases of it sum to one, which is why a loop-free path measures 1).
    """
    x = np.asarray(freq_hz, dtype=float) * sample_period_s
    return np.asarray(np.sinc(x) * np.exp(-1j * math.pi * x), dtype=np.complex128)


def deembed_open_loop(
    freq_hz: ArrayLike, measured_open_loop: ArrayLike, sample_period_s: float
) -> ComplexArray:
    """Open loop at the drive's own rate from one measured through a SYNC-period hold.

    With S_m = 1/(1 + L_m) measured and T_m = 1 - S_m, the drive's
    complementary sensitivity is T = T_m / hold(f) (the first alias; the others
    are small where the loop gain is small), and L = T / (1 - T).

    Parameters
    ----------
    freq_hz : array_like, shape (n,)
        Frequencies, Hz.
    measured_open_loop : array_like of complex, shape (n,)
        L_m = S_dd/S_du - 1 as measured at the SYNC period.
    sample_period_s : float
        SYNC period the injection was held for, s.
    """
    lm = np.asarray(measured_open_loop, dtype=complex)
    t_measured = lm / (1.0 + lm)
    t_true = t_measured / hold_response(freq_hz, sample_period_s)
    return np.asarray(t_true / (1.0 - t_true), dtype=np.complex128)
