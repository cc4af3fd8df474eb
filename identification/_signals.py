"""Input checks shared by the identification modules (private)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from identification.errors import InsufficientDataError, InvalidSignalError

FloatArray = NDArray[np.float64]


def check_period(sample_period_s: float) -> float:
    """Return the sample period as a float, or raise if it is not positive and finite."""
    period = float(sample_period_s)
    if not (math.isfinite(period) and period > 0.0):
        raise InvalidSignalError(f"sample period must be positive and finite, got {period!r} s")
    return period


def as_signal(
    values: ArrayLike, name: str, min_samples: int = 16, *, copy: bool = True
) -> FloatArray:
    """A 1-D float copy of ``values``; NaN/inf, too-short and constant signals raise.

    With ``copy=False`` a float64 array comes back as a view (for readers of an
    hour-long record that must not hold it twice; they must not write to it).
    """
    array = (np.array if copy else np.asarray)(values, dtype=np.float64).ravel()
    if array.size < min_samples:
        raise InsufficientDataError(
            f"{name} has {array.size} samples; at least {min_samples} are needed"
        )
    bad = ~np.isfinite(array)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise InvalidSignalError(f"{name} contains NaN or inf (first at sample {first})")
    if np.ptp(array) == 0.0:
        raise InvalidSignalError(f"{name} is constant: nothing was excited or measured")
    return array


def same_length(**signals: FloatArray) -> int:
    """The common length of the signals, or raise naming the lengths."""
    lengths = {name: value.size for name, value in signals.items()}
    if len(set(lengths.values())) != 1:
        text = ", ".join(f"{name}={size}" for name, size in lengths.items())
        raise InvalidSignalError(f"signals have different lengths ({text}); capture them together")
    return next(iter(lengths.values()))


def check_not_saturated(signal: FloatArray, name: str, max_fraction: float = 0.05) -> None:
    """Raise if more than ``max_fraction`` of the samples sit at the signal's extremes.

    A clipped torque demand pins many samples at exactly the same extreme value; a
    quantised speed does not (its extremes are reached rarely).
    """
    low, high = float(signal.min()), float(signal.max())
    at_limit = max(np.count_nonzero(signal == low), np.count_nonzero(signal == high))
    levels = np.unique(signal).size
    # Two- or three-level signals (PRBS, steps) legitimately sit at their extremes.
    if levels > 3 and at_limit > max_fraction * signal.size:
        raise InvalidSignalError(
            f"{name} sits at its limit in {at_limit} of {signal.size} samples (saturated); "
            "reduce the excitation amplitude"
        )
