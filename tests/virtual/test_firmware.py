"""The firmware at the control period: PI, compensators, offset, delay."""

from __future__ import annotations

import cmath
import dataclasses
import math

import pytest

from drivers.virtual.firmware import (
    COMP_FIR,
    COMP_NONE,
    COMP_NOTCH_FREQ,
    COMP_NOTCH_K,
    ERR_OVERSPEED,
    ERR_PARAMETER,
    ERR_TORQUE_LIMIT,
    MODE_CST,
    MODE_CSV,
    Firmware,
    notch_coefficients,
)
from drivers.virtual.plant import PlantConfig, default_plant


def ideal() -> PlantConfig:
    return dataclasses.replace(default_plant(), quantum_rad_s=0.0, noise_rad_s=0.0)


def demands(fw: Firmware, inputs: list[float], attr: str = "target_torque_nm") -> list[float]:
    """Torque demand per control period (one period per cycle)."""
    out = []
    for value in inputs:
        setattr(fw, attr, value)
        fw.begin_cycle()
        out.append(fw.demand_nm)
        fw.finish_cycle(1)
    return out


def test_notch_coefficients_have_dc_gain_one_and_the_designed_depth() -> None:
    period_s = 125e-6
    freq_hz, zeta_z, zeta_p = 157.6, 0.0057, 0.5
    k1, k2, k3, k4, k5 = notch_coefficients(freq_hz, zeta_z, zeta_p, period_s)

    def gain(omega: float) -> float:
        z = cmath.exp(1j * omega * period_s)
        return abs((k3 * z * z - k4 * z + k5) / (z * z - k1 * z + k2))

    assert (k3 - k4 + k5) / (1.0 - k1 + k2) == pytest.approx(1.0, abs=1e-12)
    assert math.sqrt(k2) == pytest.approx(math.exp(-zeta_p * 2 * math.pi * freq_hz * period_s))
    assert gain(2 * math.pi * freq_hz) == pytest.approx(zeta_z / zeta_p, rel=0.05)
    assert gain(2 * math.pi * freq_hz * 10) == pytest.approx(1.0, abs=0.05)


def test_fir_fractional_delay_interpolates_linearly() -> None:
    fw = Firmware(ideal())
    fw.mode = MODE_CST
    fw.comp_type, fw.fir_w0, fw.fir_w1 = COMP_FIR, 0.5, 0.5
    fw.fir_delay_s = 2.25 * fw.period_s
    fw.compensator_changed()
    fw.set_operation(1)
    out = demands(fw, [1.0] * 5)
    # x[k - 2.25] = 0.75 x[k-2] + 0.25 x[k-3]: at k = 2 the step is three quarters in.
    assert out == pytest.approx([0.5, 0.5, 0.5 + 0.5 * 0.75, 1.0, 1.0])


def test_torque_offset_is_added_after_the_compensator() -> None:
    fw = Firmware(ideal())
    fw.mode = MODE_CST
    fw.comp_type, fw.fir_delay_s = COMP_FIR, 10 * 125e-6
    fw.compensator_changed()
    fw.set_operation(1)
    fw.torque_offset_nm = 0.2
    assert demands(fw, [1.0])[0] == pytest.approx(0.5 + 0.2)


def test_notch_by_k_coefficients_equals_notch_by_frequency() -> None:
    runs = []
    for kind in (COMP_NOTCH_K, COMP_NOTCH_FREQ):
        fw = Firmware(ideal())
        fw.mode = MODE_CST
        fw.notch_frequency_hz, fw.notch_zeta_z, fw.notch_zeta_p = 120.0, 0.01, 0.4
        fw.notch_k = notch_coefficients(120.0, 0.01, 0.4, fw.period_s)
        fw.comp_type = kind
        fw.compensator_changed()
        fw.set_operation(1)
        runs.append(demands(fw, [1.0] * 40))
    assert runs[0] == runs[1]
    assert runs[0][0] != runs[0][-1]  # the filter did shape the step


def test_incremental_pi_on_a_stalled_axis() -> None:
    heavy = dataclasses.replace(ideal(), jm=1e3, jl=1e3)
    fw = Firmware(heavy)
    fw.kp, fw.ki = 0.2, 40.0
    fw.set_operation(1)
    error = 2.0
    out = demands(fw, [error] * 50, attr="target_velocity_rad_s")
    for n, value in enumerate(out):
        expected = fw.kp * error + fw.ki * fw.period_s * error * (n + 1)
        assert value == pytest.approx(expected, rel=1e-3)


def test_computation_delay_shifts_the_response_by_whole_periods() -> None:
    speeds = []
    for delay in (0, 3):
        fw = Firmware(dataclasses.replace(ideal(), computation_delay_samples=delay))
        fw.mode = MODE_CST
        fw.set_operation(1)
        trace = []
        for _ in range(30):
            fw.target_torque_nm = 1.0
            fw.begin_cycle()
            fw.finish_cycle(1)
            trace.append(fw.plant.x[2])
        speeds.append(trace)
    assert speeds[1][3:] == pytest.approx(speeds[0][:-3], rel=1e-12)
    assert speeds[1][:3] == [0.0, 0.0, 0.0]


def _one_period_at_a_time(fw: Firmware, periods: int) -> None:
    """The cycle as the general path runs it: control, then apply, period by period."""
    fw._apply()
    for _ in range(periods - 1):
        fw._control()
        fw._apply()


def _observed(fw: Firmware) -> tuple[object, ...]:
    return (
        tuple(fw.plant.x),
        fw.demand_nm,
        fw.speed_meas_rad_s,
        fw.time_s,
        fw.trip_code,
        fw.operation,
        fw.limit_active,
    )


@pytest.mark.parametrize(
    ("case", "mode", "comp"),
    [
        ("speed step", MODE_CSV, COMP_NONE),
        ("speed step", MODE_CSV, COMP_FIR),
        ("speed step", MODE_CSV, COMP_NOTCH_K),
        ("speed step", MODE_CSV, COMP_NOTCH_FREQ),
        ("torque", MODE_CST, COMP_FIR),
        ("quick stop", MODE_CST, COMP_NOTCH_FREQ),
        ("torque limit trip", MODE_CST, COMP_NONE),
        ("overspeed trip", MODE_CST, COMP_FIR),
        ("diverging notch", MODE_CST, COMP_NOTCH_K),
    ],
)
def test_a_sync_cycle_is_bit_for_bit_the_periods_run_one_at_a_time(
    case: str, mode: int, comp: int
) -> None:
    # finish_cycle runs an enabled drive's periods in one fused loop (the emulated VM's hot
    # path): the axis must not tell, to the last bit, with the sensor's noise and quantum.
    runs = []
    for fused in (True, False):
        fw = Firmware(dataclasses.replace(default_plant(), noise_rad_s=0.3))
        fw.mode = mode
        fw.comp_type, fw.fir_delay_s = comp, 9.4 * fw.period_s
        fw.notch_frequency_hz, fw.notch_zeta_z, fw.notch_zeta_p = 157.6, 0.01, 0.5
        fw.notch_k = notch_coefficients(140.0, 0.02, 0.4, fw.period_s)
        if case == "diverging notch":
            fw.notch_k = (2.1, 1.2, 1.0, 0.0, 0.0)  # poles outside the unit circle
        fw.compensator_changed()
        fw.torque_offset_nm = 0.1
        if case == "torque limit trip":
            fw.load_torque_nm = 24.0  # holds the axis against the limit (no overspeed first)
        fw.set_operation(1)
        trace = []
        for k in range(150):
            fw.target_velocity_rad_s = 20.0 if k >= 3 else 0.0
            fw.target_torque_nm = {"torque limit trip": 50.0, "overspeed trip": 20.0}.get(
                case, 2.0 * math.sin(0.3 * k)
            )
            if case == "quick stop" and k == 20:
                fw.set_operation(2)
            fw.begin_cycle()
            if fused:
                fw.finish_cycle(8)
            else:
                _one_period_at_a_time(fw, 8)
            trace.append(_observed(fw))
        runs.append(trace)
    assert runs[0] == runs[1]
    trips = {
        "torque limit trip": ERR_TORQUE_LIMIT,
        "overspeed trip": ERR_OVERSPEED,
        "diverging notch": ERR_PARAMETER,
    }
    assert runs[0][-1][4] == trips.get(case)  # the case did what it is named after
    assert len({row[0] for row in runs[0]}) > 100  # and the axis moved all along


def _cycles_by_period(fw: Firmware, cycles: int, periods: int) -> list[tuple[float, ...]]:
    """What :meth:`Firmware.finish_cycle` must equal: one ``_control``/``_apply`` a period."""
    out = []
    for _ in range(cycles):
        fw.begin_cycle()
        fw._apply()
        for _ in range(periods - 1):
            fw._control()
            fw._apply()
        out.append((*fw.plant.x, fw.speed_meas_rad_s, fw.demand_nm, fw.time_s, fw.trip_code or 0))
    return out


def _cycles(fw: Firmware, cycles: int, periods: int) -> list[tuple[float, ...]]:
    out = []
    for _ in range(cycles):
        fw.begin_cycle()
        fw.finish_cycle(periods)
        out.append((*fw.plant.x, fw.speed_meas_rad_s, fw.demand_nm, fw.time_s, fw.trip_code or 0))
    return out


@pytest.mark.parametrize(
    ("comp_type", "mode", "load_nm", "trip"),
    [
        (COMP_NONE, MODE_CSV, 0.0, None),
        (COMP_FIR, MODE_CSV, 0.0, None),
        (COMP_NOTCH_K, MODE_CSV, 0.0, None),
        (COMP_FIR, MODE_CST, 0.0, None),
        # Stalled against a load beyond the torque limit: the saturation trip mid-cycle.
        (COMP_FIR, MODE_CSV, 25.0, ERR_TORQUE_LIMIT),
        # A diverging K1..K5 filter (poles outside the unit circle).
        (COMP_NOTCH_K, MODE_CSV, 0.0, ERR_PARAMETER),
    ],
)
def test_a_sync_cycle_is_its_control_periods_one_by_one(
    comp_type: int, mode: int, load_nm: float, trip: int | None
) -> None:
    # The cycle's periods run on local variables: the samples must be bit-identical
    # to stepping _control/_apply, with noise, quantisation and a computation delay.
    cfg = dataclasses.replace(
        default_plant(), noise_rad_s=0.02, quantum_rad_s=0.001, computation_delay_samples=2
    )
    runs = []
    for run in (_cycles_by_period, _cycles):
        fw = Firmware(cfg)
        fw.mode, fw.comp_type, fw.load_torque_nm = mode, comp_type, load_nm
        fw.fir_delay_s = 26.6 * fw.period_s
        unstable = (2.5, 1.2, 1.0, 0.0, 0.0)
        fw.notch_k = (
            unstable
            if trip == ERR_PARAMETER
            else notch_coefficients(157.0, 0.005, 0.5, fw.period_s)
        )
        fw.compensator_changed()
        fw.set_operation(1)
        fw.target_velocity_rad_s, fw.target_torque_nm, fw.torque_offset_nm = 50.0, 0.5, 0.1
        runs.append(run(fw, 300, 8))
    assert runs[0] == runs[1]
    assert runs[1][-1][-1] == (trip or 0)
