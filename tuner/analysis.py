"""From captures to numbers: the identification of a capture and the measured open loop.

The glue between :mod:`drivers.capture` (what the drive sent) and
:mod:`identification` / :mod:`tuner.margins` (what it means); results are plain
JSON-ready dicts in the shape :mod:`tuner.report` reads.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from drivers.capture import Capture
from identification.frf import Frf, closed_loop_frf
from identification.twomass import TwoMassParams
from tuner.loop import Compensator, LoopStructure, SpeedGains, open_loop
from tuner.margins import margins_from_frf
from tuner.metrics import deembed_open_loop

#: Bins of a measured open loop below this coherence are not used for margins.
OPEN_LOOP_COHERENCE_MIN = 0.8


def frf_dict(freq_hz: ArrayLike, response: ArrayLike, coherence: ArrayLike | None = None
             ) -> dict[str, list[float]]:
    """An FRF as the archive and the report store it: {freq_hz, re, im[, coherence]}."""
    h = np.asarray(response, dtype=complex)
    out = {"freq_hz": np.asarray(freq_hz, dtype=float).tolist(),
           "re": h.real.tolist(), "im": h.imag.tolist()}
    if coherence is not None:
        out["coherence"] = np.asarray(coherence, dtype=float).tolist()
    return out


def frf_from_dict(data: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Inverse of :func:`frf_dict`: (freq_hz, complex response, coherence or None)."""
    freq = np.asarray(data["freq_hz"], dtype=float)
    h = np.asarray(data["re"], dtype=float) + 1j * np.asarray(data["im"], dtype=float)
    coh = data.get("coherence")
    return freq, h, (np.asarray(coh, dtype=float) if coh is not None else None)


def _valid(capture: Capture, skip: int) -> slice:
    return slice(skip, capture.t_s.size)


def measured_open_loop(capture: Capture, skip: int = 0) -> dict[str, Any]:
    """Margins of the open loop measured by a torque offset injected into the speed loop.

    The loop gain seen at the SYNC period is corrected for the host's hold of
    the injected torque (:func:`tuner.metrics.deembed_open_loop`), so that it
    compares with the model loop at the drive's control period.
    """
    part = _valid(capture, skip)
    d = capture.torque_offset_nm[part]
    u = capture.torque_demand_nm[part]
    y = capture.speed_rad_s[part]
    ok = np.isfinite(d) & np.isfinite(u) & np.isfinite(y)
    # Lost cycles are rare (<1 %); hold the previous value so the record stays uniform.
    d, u, y = (_fill(x, ok) for x in (d, u, y))
    est = closed_loop_frf(d, u, y, capture.sample_period_s)
    ol = est.open_loop
    loop = deembed_open_loop(ol.freq_hz, ol.response, capture.sample_period_s)
    # Above ~0.8 Nyquist the first-alias correction is no longer trustworthy.
    usable = ol.freq_hz <= 0.8 * 0.5 / capture.sample_period_s
    coherence = np.where(usable, ol.coherence, 0.0)
    m = margins_from_frf(ol.freq_hz, loop, coherence, OPEN_LOOP_COHERENCE_MIN)
    return {
        "gain_margin_db": m.gain_margin_db,
        "gain_margin_hz": m.gm_freq_hz,
        "phase_margin_deg": m.phase_margin_deg,
        "phase_margin_hz": m.pm_freq_hz,
        "frf": frf_dict(ol.freq_hz, loop, ol.coherence),
        "plant_frf": frf_dict(est.plant.freq_hz, est.plant.response, est.plant.coherence),
    }


def _fill(x: np.ndarray, ok: np.ndarray) -> np.ndarray:
    if ok.all():
        return np.asarray(x, dtype=float)
    idx = np.where(ok, np.arange(x.size), 0)
    np.maximum.accumulate(idx, out=idx)
    out = np.asarray(x, dtype=float)[idx]
    return np.nan_to_num(out)


def margins_agree(model_db: float, measured_db: float, tolerance_db: float) -> bool:
    """True when two gain margins agree within ``tolerance_db`` (both infinite agree)."""
    if math.isinf(model_db) and math.isinf(measured_db):
        return True
    return math.isfinite(model_db) and math.isfinite(measured_db) and abs(
        model_db - measured_db) <= tolerance_db


def model_open_loop_frf(model: TwoMassParams, loop: LoopStructure, gains: SpeedGains,
                        comp: Compensator, freq_hz: ArrayLike) -> dict[str, list[float]]:
    """The model's open loop at ``freq_hz`` as an FRF dict."""
    f = np.asarray(freq_hz, dtype=float)
    return frf_dict(f, open_loop(model, loop, gains, comp)(f))


def compensator_frf(comp: Compensator, model: TwoMassParams, loop: LoopStructure
                    ) -> dict[str, list[float]]:
    """The compensator's response from 1 Hz to Nyquist (or 5 f_osc), for the report."""
    top = min(0.5 / loop.control_period_s, 5.0 * model.resonance_hz)
    f = np.logspace(0.0, math.log10(top), 400)
    return frf_dict(f, comp.frequency_response(f, loop.control_period_s))


def frf_of(frf: Frf) -> dict[str, list[float]]:
    """An identification :class:`~identification.frf.Frf` as an FRF dict."""
    return frf_dict(frf.freq_hz, frf.response, frf.coherence)
