"""One factor for the slack of the host's real-time checks, for slow machines.

Every time-out the host applies to a running link (an SDO answer, a TPDO that is
late or missing, the heartbeat time the drive is told to watch, a quick stop's
wait) is its nominal value times :func:`time_scale`. The nominal values suit a
real drive and a normal PC. Under software emulation (the SocketCAN VM test,
``tests/vm/run-vcan.sh``) a process can stall for several tenths of a second;
``SERVOTUNE_TIME_SCALE=4`` there keeps those stalls from being taken for a dead
drive. A larger factor makes every safety reaction that much slower, so it is
not meant for a real axis.
"""

from __future__ import annotations

import math
import os

from drivers.errors import LimitsError

#: The environment variable holding the factor (1 when unset).
ENV_VAR = "SERVOTUNE_TIME_SCALE"
#: Largest factor accepted: 10 already makes a 0.5 s stall check 5 s.
MAX_TIME_SCALE = 10.0


def time_scale() -> float:
    """The factor from ``SERVOTUNE_TIME_SCALE``, 1 when unset.

    Returns
    -------
    float
        A number in [1, :data:`MAX_TIME_SCALE`].

    Raises
    ------
    LimitsError
        The variable is set to something else (an input error, exit code 2).
    """
    text = os.environ.get(ENV_VAR, "").strip()
    if not text:
        return 1.0
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 1.0 <= value <= MAX_TIME_SCALE:
        raise LimitsError(f"{ENV_VAR} must be a number from 1 to {MAX_TIME_SCALE:g}, got {text!r}")
    return value


def scaled(seconds: float) -> float:
    """``seconds`` times :func:`time_scale`, s."""
    return seconds * time_scale()
