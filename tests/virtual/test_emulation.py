"""The virtual drive emulating real families, seen only over the bus: the host picks
the family's profile from the identity, reads and writes gains in the family's units,
identifies the axis, and Ingenia's two biquads really filter the torque reference."""

from __future__ import annotations

import math
import struct
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import canopen
import numpy as np
import pytest
from scipy import signal

from drivers.cia402 import connect_drive
from drivers.cia402.experiment import SafetyLimits
from drivers.profile import biquad_coefficients
from drivers.virtual.node import VirtualDrive
from tests.commissioning.conftest import CliRunner, Result
from tuner.cli import run

FAMILIES = ("ingenia-everest", "maxon-epos4", "nanotec-c5e")
#: Speed-loop gains each emulated family comes with (N m s/rad, N m/rad).
DEFAULT_GAINS = {
    "ingenia-everest": (0.5, 5.0),
    "maxon-epos4": (0.15, 1.5),
    "nanotec-c5e": (0.15, 1.5),
}


@pytest.fixture
def cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> CliRunner:
    """``servotune ARGS --archive <tmp>`` in this process (as tests/commissioning's)."""

    def invoke(*args: str, with_archive: bool = True) -> Result:
        argv = [*args, "--archive", str(tmp_path / "runs")] if with_archive else list(args)
        capsys.readouterr()
        code = run(argv)
        captured = capsys.readouterr()
        return Result(code, captured.out, captured.err)

    return invoke


class Bench:
    """An emulated node on a private virtual channel, a host link to it, and a bare SDO
    client that knows nothing of profiles (to read objects independently)."""

    def __init__(self, family: str | None) -> None:
        self.channel = f"emulation-{uuid.uuid4().hex}"
        self.node_bus = can.Bus(interface="virtual", channel=self.channel)
        self.virtual = VirtualDrive(self.node_bus, node_id=1, emulate=family).start()
        self.host_bus = can.Bus(interface="virtual", channel=self.channel)
        self.sdo_net = canopen.Network(can.Bus(interface="virtual", channel=self.channel))
        self.sdo_net.NOTIFIER_CYCLE = 0.05
        self.sdo_net.connect()
        self.sdo = self.sdo_net.add_node(canopen.RemoteNode(1, canopen.ObjectDictionary())).sdo

    def upload(self, index: int, sub: int, fmt: str) -> float | int:
        value: float | int = struct.unpack(fmt, self.sdo.upload(index, sub))[0]
        return value

    def download(self, index: int, sub: int, fmt: str, value: float | int) -> None:
        self.sdo.download(index, sub, struct.pack(fmt, value))

    def close(self) -> None:
        self.sdo_net.disconnect()
        self.virtual.stop()
        self.host_bus.shutdown()
        self.node_bus.shutdown()


@pytest.fixture
def bench(request: pytest.FixtureRequest) -> Iterator[Bench]:
    b = Bench(getattr(request, "param", None))
    try:
        yield b
    finally:
        b.close()


@pytest.mark.parametrize("bench", FAMILIES, indirect=True)
def test_host_picks_the_family_profile_and_speaks_its_units(bench: Bench) -> None:
    family = bench.virtual.family
    assert family is not None
    with connect_drive(bench.host_bus, node=1, lockstep=True) as drive:
        assert drive.profile.name == family.name and drive.profile_warning is None
        assert drive.identity.vendor_id == family.vendor_id
        assert drive.identity.product_code == family.product_code
        kp0, ki0 = DEFAULT_GAINS[family.name]
        assert drive.read("speed_kp") == pytest.approx(kp0, rel=2e-3)
        assert drive.read("speed_ki") == pytest.approx(ki0, rel=2e-3)
        drive.write_many({"speed_kp": 0.12, "speed_ki": 2.0})
        assert drive.read("speed_kp") == pytest.approx(0.12, rel=2e-3)
        assert drive.read("speed_ki") == pytest.approx(2.0, rel=2e-3)
        # The per-mille torque base: 0x6076, or for Nanotec (no 0x6076) 0x6075 * Kt.
        assert drive.rated_torque_nm == pytest.approx(5.7, rel=1e-3)
        kp_name, i_name = drive.profile.speed_gain_objects
        kp_param, i_param = drive.profile.parameter(kp_name), drive.profile.parameter(i_name)
    # The raw objects, read without any profile, hold the family's units.
    fmt = {"REAL32": "<f", "U32": "<I"}
    kp_raw = bench.upload(kp_param.index, kp_param.subindex, fmt[kp_param.type])
    i_raw = bench.upload(i_param.index, i_param.subindex, fmt[i_param.type])
    if family.name == "ingenia-everest":  # A/(rev/s) with Kt 1.9 N m/A; Ki in Hz = Ki/Kp
        assert kp_raw == pytest.approx(0.12 * 2 * math.pi / 1.9, rel=1e-6)
        assert i_raw == pytest.approx(2.0 / 0.12, rel=1e-6)
    elif family.name == "maxon-epos4":  # uA s/rad and uA/rad with Kt 0.25 N m/A
        assert (kp_raw, i_raw) == (480_000, 8_000_000)
    else:  # mA/Hz (Hz = rev/s) with Kt 1.0 N m/A; Ti = Kp/Ki in us
        assert kp_raw == round(0.12 * 2 * math.pi * 1e3)
        assert i_raw == pytest.approx(0.12 / 2.0 * 1e6, abs=1000)
    if family.name == "nanotec-c5e":
        assert bench.upload(0x6075, 0, "<I") == 5700  # mA
        with pytest.raises(canopen.SdoAbortedError):
            bench.upload(0x6076, 0, "<I")
    # ... and the firmware runs the SI gains they stand for.
    assert bench.virtual.fw.kp == pytest.approx(0.12, rel=2e-3)
    assert bench.virtual.fw.ki == pytest.approx(2.0, rel=2e-3)


@pytest.mark.parametrize("bench", ["ingenia-everest"], indirect=True)
def test_ingenia_biquads_filter_the_torque_reference(bench: Bench) -> None:
    # An independent SDO read of the filter objects: their reset values.
    assert bench.upload(0x2580, 0, "<H") == 0  # filter 1 off
    assert bench.upload(0x2581, 0, "<I") == 1000
    assert bench.upload(0x2582, 0, "<f") == pytest.approx(0.7071, rel=1e-6)
    assert bench.upload(0x2588, 0, "<H") == 0  # filter 2 off
    f_hz, q, gain_db = 100, 1.0, -12.0
    bench.download(0x2580, 0, "<H", 4)  # peak
    bench.download(0x2581, 0, "<I", f_hz)
    bench.download(0x2582, 0, "<f", q)
    bench.download(0x2583, 0, "<f", gain_db)
    with connect_drive(bench.host_bus, node=1, lockstep=True) as drive:
        assert drive.read("filter1_frequency_hz") == f_hz
        rate_hz = drive.read("current_loop_rate_hz")
        period = drive.sample_period_s
        t = np.arange(round(0.6 / period)) * period
        torque = 1.0 * np.sin(2 * math.pi * f_hz * t)
        limits = SafetyLimits(torque_nm=2.0, speed_rad_s=50.0)
        with drive.experiment("torque", limits) as ex:
            cap = ex.run(target_torque_nm=torque)
    b, a = biquad_coefficients("peak", f_hz, q, gain_db, rate_hz)
    _, h = signal.freqz(b, a, worN=[f_hz], fs=rate_hz)
    assert abs(h[0]) == pytest.approx(10 ** (gain_db / 20), rel=1e-6)
    # The target torque is held for a SYNC cycle (n filter periods) and the demand is
    # sampled at each cycle's first period: the same biquad on that staircase, by scipy.
    n = round(period * rate_hz)
    expected = signal.lfilter(b, a, np.repeat(torque, n))[::n]
    half = slice(t.size // 2, None)
    measured = _amplitude(np.asarray(cap.torque_demand_nm)[half], t[half], f_hz)
    wanted = _amplitude(expected[half], t[half], f_hz)
    assert wanted < 0.5 * _amplitude(torque[half], t[half], f_hz)  # the filter matters
    # 0x6074 is per mille of 5.7 N m: 5.7 mN m steps on a ~0.3 N m amplitude.
    assert measured == pytest.approx(wanted, rel=0.03)


def _amplitude(x: np.ndarray, t: np.ndarray, f_hz: float) -> float:
    basis = np.column_stack([np.sin(2 * math.pi * f_hz * t), np.cos(2 * math.pi * f_hz * t)])
    coef = np.linalg.lstsq(basis, x, rcond=None)[0]
    return float(np.hypot(*coef))


@pytest.mark.parametrize("bench", [None], indirect=True)
def test_unknown_drive_falls_back_to_generic_with_one_warning(bench: Bench, cli: CliRunner) -> None:
    # A drive of a vendor no shipped profile knows (its 0x1018:01 as the node holds it).
    bench.virtual.local.data_store.setdefault(0x1018, {})[1] = struct.pack("<I", 0x4242)
    status = cli("status", "-i", "virtual", "-c", bench.channel, "--json", with_archive=False)
    assert status.code == 0, status.err
    assert status.json()["profile"] == "generic-cia402"
    warnings = [line for line in status.err.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1, status.err
    assert "vendor id 0x00004242" in warnings[0]
    assert "open loop in CST unless you give --kp/--ki" in warnings[0]
    assert "no compensator" in warnings[0]


@pytest.mark.parametrize("family", FAMILIES)
def test_status_and_identify_pick_the_profile(family: str, cli: CliRunner) -> None:
    status = cli("status", "--sim", "--sim-emulate", family, "--json")
    assert status.code == 0, status.err
    assert status.json()["profile"] == family
    assert status.json()["settings"]["speed_kp"] == pytest.approx(
        DEFAULT_GAINS[family][0], rel=2e-3
    )
    ident = cli("identify", "--sim", "--sim-emulate", family, "--json")
    assert ident.code == 0, ident.err
    result = ident.json()
    # The paper plant rings at 157.6 Hz whatever the drive family.
    assert result["resonance_hz"] == pytest.approx(157.65, rel=0.01)
    assert result["closed_loop"] is True
    # The experiment ran at the safe start's share of the drive's own gains.
    share = result["experiment"]["loop_gain"]
    assert 0.0 < share <= 1.0
    assert result["gains"]["kp"] == pytest.approx(share * DEFAULT_GAINS[family][0], rel=2e-3)


def test_generic_profile_identifies_open_loop_by_default(cli: CliRunner) -> None:
    ident = cli("identify", "--sim", "--profile", "generic-cia402", "--json")
    assert ident.code == 0, ident.err
    result = ident.json()
    assert result["closed_loop"] is False
    assert result["experiment"]["reason"].startswith(
        "open loop in cyclic synchronous torque (0x6071)"
    )
    assert result["resonance_hz"] == pytest.approx(157.65, rel=0.01)
    text = cli("identify", "--sim", "--profile", "generic-cia402", "--duration", "1")
    assert text.code == 0, text.err
    assert "open loop (open loop in cyclic synchronous torque (0x6071)" in text.out


def test_generic_profile_closed_loop_with_the_gains_given(cli: CliRunner) -> None:
    # The virtual drive runs 0.5 / 5.0: stated on the command line, not read.
    ident = cli(
        "identify", "--sim", "--profile", "generic-cia402", "--kp", "0.5", "--ki", "5", "--json"
    )
    assert ident.code == 0, ident.err
    result = ident.json()
    assert result["closed_loop"] is True
    assert result["gains"] == {"kp": 0.5, "ki": 5.0}
    assert result["resonance_hz"] == pytest.approx(157.65, rel=0.01)
    assert any("not read from the drive" in w for w in result["warnings"])
    assert any("apply can neither restore nor change them" in w for w in result["warnings"])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--ki", "5"), "--ki needs --kp"),
        (("--kp", "0.5", "--ki", "5", "--open-loop"), "drop --open-loop"),
        (("--profile", "virtual", "--kp", "0.5", "--ki", "5"), "reads them from the drive"),
        (("--sim-emulate", "nosuch"), "cannot emulate 'nosuch'"),
    ],
)
def test_bad_loop_choices_are_input_errors(
    args: tuple[str, ...], message: str, cli: CliRunner
) -> None:
    res = cli("identify", "--sim", *args)
    assert res.code == 2, res.out + res.err
    assert res.err.startswith("error: ") and message in res.err
    assert "Traceback" not in res.err
