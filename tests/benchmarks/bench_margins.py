"""FIR against notch on the shipped plant types: largest stable gain and detuning.

Run: ``pytest tests/benchmarks/bench_margins.py -o python_files='bench_*.py' -s``

Prints, for the paper plant (157.6 Hz), the soft belt (40 Hz, Jl/Jm = 4) and
the stiff coupling (300 Hz), motor- and load-side feedback, and each
compensator (none, FIR with the interpolated delay T_osc/2, the robust
interpolated FIR of design_fir(robust=True), FIR with the whole-sample delay
design_fir picks for a rounding drive, matched notch with pole damping 0.5):
the largest stable relative gain G of a P controller at the identified
resonance, its worst case over -10..+10 % and -25..+25 % of the real
resonance, and the speed-loop gain and bandwidth tune_gains finds for
GM >= 8 dB, PM >= 45 deg. Also the time one stability limit takes.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from identification.twomass import TwoMassParams
from tuner.design.compensators import FirCompensator, design_fir, design_notch
from tuner.design.gains import tune_gains
from tuner.design.loop import Compensator, LoopStructure
from tuner.design.margins import bandwidth, detuning_table, max_relative_gain_p
from tuner.errors import DesignError

# drivers/virtual/plants/{paper,belt,stiff}.toml, copied (host code does not read them).
PLANTS = {
    "paper 157.6 Hz": TwoMassParams(jm=0.00062, jl=0.00084, ks=350.0, kv=0.004),
    "belt 40 Hz": TwoMassParams(jm=0.002, jl=0.008, ks=101.0, kv=0.016),
    "stiff 300 Hz": TwoMassParams(jm=0.00062, jl=0.0005, ks=980.0, kv=0.01),
}
SHIFTS = np.round(np.linspace(-0.25, 0.25, 11), 3)


def _compensators(model: TwoMassParams, loop: LoopStructure) -> dict[str, Compensator | None]:
    whole = design_fir(model, replace(loop, fir_realisation="round"))
    return {
        "none": None,
        "fir interp": design_fir(model, loop).compensator,
        "fir robust": design_fir(model, loop, robust=True).compensator,
        f"fir n={whole.compensator.delay_samples:.0f}": whole.compensator,
        "notch 0.5": design_notch(model, loop, zeta_p=0.5),
    }


def test_fir_versus_notch_table() -> None:
    t0 = time.perf_counter()
    summary = []
    for name, model in PLANTS.items():
        for feedback in ("motor", "load"):
            loop = LoopStructure(feedback=feedback)
            print(
                f"\n== {name} (f_p {model.resonance_hz:.1f} Hz, "
                f"f_z {model.antiresonance_hz:.1f} Hz,"
                f" zeta {model.zeta_p:.4f}, T_osc/2 = {model.t_osc_s / 2 / 125e-6:.2f} samples),"
                f" {feedback}-side feedback"
            )
            print(
                f"{'compensator':<12} {'G nominal':>9} {'worst10%':>9} {'worst25%':>9} | "
                + " ".join(f"{s:+.0%}".rjust(6) for s in SHIFTS)
                + " | tuned G  f_c Hz  f_3dB Hz"
            )
            for label, comp in _compensators(model, loop).items():
                table = detuning_table(model, loop, None, comp, SHIFTS)
                g = {r.shift: r.max_relative_gain for r in table.rows}
                nominal = g[0.0]
                w10 = table.worst(-0.1, 0.1).max_relative_gain
                w25 = table.worst().max_relative_gain
                try:
                    gains = tune_gains(model, loop, comp)
                    bw = bandwidth(model, loop, gains, comp)
                    tuned = (
                        f"{gains.relative_gain(model):7.3f} {bw.crossover_hz:7.1f} "
                        f"{bw.closed_loop_3db_hz:8.1f}"
                    )
                except DesignError:
                    tuned = "   (no gain meets the margins)"
                print(
                    f"{label:<12} {nominal:9.3f} {w10:9.3f} {w25:9.3f} | "
                    + " ".join(f"{g[s]:6.3f}" for s in SHIFTS)
                    + f" | {tuned}"
                )
                summary.append((name, feedback, label, nominal, w25))
                assert math.isfinite(nominal) and nominal > 0.0
    elapsed = time.perf_counter() - t0
    print(f"\ntable computed in {elapsed:.1f} s")

    paper = PLANTS["paper 157.6 Hz"]
    fir25 = FirCompensator(delay_s=25 * 125e-6, delay_samples=25.0, sample_period_s=125e-6)
    for label, loop, comp in (
        ("no compensator", LoopStructure(), None),
        ("FIR n=25 load side", LoopStructure(feedback="load"), fir25),
    ):
        t = time.perf_counter()
        for _ in range(10):
            max_relative_gain_p(paper, loop, comp)
        print(
            f"max_relative_gain_p, paper plant, {label}: {(time.perf_counter() - t) * 100:.0f} ms"
        )
