"""The node as a CANopen device: NMT, SDO, CiA 402, PDOs, heartbeat, EMCY, store."""

from __future__ import annotations

import socket
import struct
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import can
import pytest
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.virtual.node import VirtualDrive
from drivers.virtual.plant import default_plant
from tests.virtual.conftest import (
    NODE_ID,
    RPDO3,
    TPDO1,
    TPDO2,
    Bench,
    ideal,
)

SAVE = 0x65766173
LOAD = 0x64616F6C


def abort_code(action: Callable[[], object]) -> int:
    with pytest.raises(SdoAbortedError) as info:
        action()
    return int(info.value.code)


def test_boot_up_message_then_pre_operational_without_pdos(
    make_bench: Callable[..., Bench],
) -> None:
    bench = make_bench()
    boot = bench.host.raw.recv(1.0)
    assert boot is not None
    assert (boot.arbitration_id, bytes(boot.data)) == (0x700 + NODE_ID, b"\x00")
    assert bench.drive.nmt_state == "PRE-OPERATIONAL"
    assert bench.host.sync(expect=()) == {}
    assert not [m for m in bench.host.frames if m.arbitration_id in (TPDO1, TPDO2)]


def test_nmt_start_stop_and_pre_operational_switch_the_tpdos(bench: Bench) -> None:
    host = bench.host
    assert set(host.sync()) == {TPDO1, TPDO2}
    host.node.nmt.send_command(0x80)  # pre-operational
    host.frames.clear()
    host.sync(expect=())
    host.node.nmt.send_command(0x02)  # stopped: no PDO, no SDO
    host.raw.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
    host.node.sdo.RESPONSE_TIMEOUT = 0.1
    with pytest.raises(SdoCommunicationError):
        host.node.sdo.upload(0x1000, 0)
    host.node.sdo.RESPONSE_TIMEOUT = 1.0
    while (msg := host.raw.recv(0.0)) is not None:
        host.frames.append(msg)
    assert not [m for m in host.frames if m.arbitration_id in (TPDO1, TPDO2)]
    host.operational()
    assert set(host.sync()) == {TPDO1, TPDO2}


def test_heartbeat_producer_sends_the_nmt_state(bench: Bench) -> None:
    bench.host.node.sdo[0x1017].raw = 10
    states: list[int] = []
    deadline = time.monotonic() + 1.0
    while len(states) < 3 and time.monotonic() < deadline:
        msg = bench.host.raw.recv(0.1)
        if msg is not None and msg.arbitration_id == 0x700 + NODE_ID:
            states.append(msg.data[0])
    assert states == [0x05, 0x05, 0x05]


def test_sdo_expedited_and_segmented_transfers(bench: Bench) -> None:
    sdo = bench.host.node.sdo
    assert sdo[0x1000].raw == 0x00020192
    assert sdo[0x1008].raw == "servotune virtual two-mass drive"  # segmented upload
    sdo.download(0x2000, 1, struct.pack("<f", 0.75), force_segment=True)
    assert sdo[0x2000][1].raw == pytest.approx(0.75)
    sdo[0x60FF].raw = -12345
    assert sdo[0x60FF].raw == -12345
    assert sdo[0x6076].raw == round(default_plant().rated_torque_nm * 1000)
    assert sdo[0x2001].raw == 125000


def test_sdo_abort_codes(bench: Bench) -> None:
    sdo = bench.host.node.sdo
    assert abort_code(lambda: sdo.upload(0x5555, 0)) == 0x06020000
    assert abort_code(lambda: sdo.upload(0x2000, 9)) == 0x06090011
    assert abort_code(lambda: sdo.download(0x6041, 0, b"\x00\x00")) == 0x06010002
    assert abort_code(lambda: sdo.download(0x1008, 0, b"abc")) == 0x06010002
    assert abort_code(lambda: sdo.download(0x6060, 0, b"\x03")) == 0x06090030
    assert abort_code(lambda: sdo.download(0x2100, 0, b"\x07")) == 0x06090031
    assert abort_code(lambda: sdo.download(0x2000, 1, struct.pack("<f", -1.0))) == 0x06090032
    assert abort_code(lambda: sdo.download(0x2101, 1, struct.pack("<f", 5.0))) == 0x06090031
    assert abort_code(lambda: sdo.download(0x1006, 0, struct.pack("<I", 1100))) == 0x06090030
    assert abort_code(lambda: sdo.download(0x6080, 0, b"\x01\x00")) == 0x06070010
    assert abort_code(lambda: sdo.download(0x1010, 1, struct.pack("<I", 1))) == 0x08000020
    # A refused value leaves the object as it was.
    assert sdo[0x2100].raw == 0


def test_plant_is_not_readable_over_the_bus(bench: Bench) -> None:
    plant = bench.drive.plant
    secrets = {plant.jm, plant.jl, plant.ks, plant.kv}
    for index in bench.host.node.object_dictionary:
        obj = bench.host.node.object_dictionary[index]
        subs = [obj] if not hasattr(obj, "values") else list(obj.values())
        for var in subs:
            if not var.readable or var.data_type != 0x08:
                continue
            value = bench.host.node.sdo.upload(index, var.subindex)
            assert struct.unpack("<f", value)[0] not in {
                struct.unpack("<f", struct.pack("<f", s))[0] for s in secrets
            }


def statusword(bench: Bench) -> int:
    return int(bench.host.node.sdo[0x6041].raw)


def test_state_machine_sequences(bench: Bench) -> None:
    sdo = bench.host.node.sdo
    assert statusword(bench) & 0x4F == 0x40  # switch on disabled
    sdo[0x6040].raw = 0x06
    assert statusword(bench) & 0x6F == 0x21  # ready to switch on
    sdo[0x6040].raw = 0x07
    assert statusword(bench) & 0x6F == 0x23  # switched on
    sdo[0x6040].raw = 0x0F
    assert statusword(bench) & 0x6F == 0x27  # operation enabled
    sdo[0x6040].raw = 0x07
    assert statusword(bench) & 0x6F == 0x23  # disable operation
    sdo[0x6040].raw = 0x0F
    sdo[0x6040].raw = 0x00
    assert statusword(bench) & 0x4F == 0x40  # disable voltage
    sdo[0x6040].raw = 0x0F
    assert statusword(bench) & 0x4F == 0x40  # enable operation needs shutdown first
    sdo[0x6040].raw = 0x06
    sdo[0x6040].raw = 0x0F  # ready -> operation enabled directly (3 + 4)
    assert statusword(bench) & 0x6F == 0x27


def test_quick_stop_brakes_the_axis_then_disables(bench: Bench) -> None:
    host, sdo = bench.host, bench.host.node.sdo
    host.enable(mode=9)
    sdo[0x60FF].raw = 20000
    host.run(100)
    sdo[0x6040].raw = 0x0B  # quick stop
    assert statusword(bench) & 0x6F == 0x07
    data = host.run(300)
    assert abs(data["speed"][-1]) < 1.0
    assert data["status"][-1] & 0x4F == 0x40


def test_overspeed_trips_to_fault_with_emcy_and_torque_off(bench: Bench) -> None:
    host, sdo = bench.host, bench.host.node.sdo
    sdo[0x6080].raw = 5000  # 5 rad/s
    host.enable(mode=10)
    sdo[0x6071].raw = 200
    data = host.run(30)
    assert data["status"][-1] & 0x4F == 0x08
    assert data["demand"][-1] == 0.0
    assert 0x8400 in host.emcy_codes()
    assert sdo[0x603F].raw == 0x8400
    assert sdo[0x1001].raw & 0x01
    sdo[0x6040].raw = 0x80  # fault reset
    assert statusword(bench) & 0x4F == 0x40
    host.drain()
    assert host.emcy_codes()[-1] == 0x0000


def test_torque_limit_clamps_then_trips(bench: Bench) -> None:
    host, sdo = bench.host, bench.host.node.sdo
    sdo[0x6072].raw = 100  # 10 % of rated torque
    host.enable(mode=10)
    sdo[0x6071].raw = 300
    data = host.run(150)
    limit_nm = 0.1 * bench.drive.plant.rated_torque_nm
    assert data["demand"][1] == pytest.approx(limit_nm, abs=1e-6)
    assert data["status"][1] & 0x0800  # internal limit active
    assert data["status"][-1] & 0x4F == 0x08
    assert 0x8311 in host.emcy_codes()


def test_host_heartbeat_lost_faults_the_drive(bench: Bench) -> None:
    host, sdo = bench.host, bench.host.node.sdo
    host_id = 0x7F
    sdo[0x1016][1].raw = host_id << 16 | 200  # 200 ms
    host.enable(mode=10)
    sdo[0x6071].raw = 10
    beat = can.Message(arbitration_id=0x700 + host_id, data=b"\x05", is_extended_id=False)
    for _ in range(5):
        host.raw.send(beat)
        time.sleep(0.02)
    assert statusword(bench) & 0x6F == 0x27  # beats arriving: still enabled
    time.sleep(0.5)
    data = host.run(2)
    assert data["status"][-1] & 0x4F == 0x08
    assert data["demand"][-1] == 0.0
    assert 0x8130 in host.emcy_codes()


def test_time_advances_by_the_cycle_period_on_sync(bench: Bench) -> None:
    host, sdo = bench.host, bench.host.node.sdo
    sdo[0x1006].raw = 2000
    host.enable(mode=10)
    host.run(3)
    before = bench.drive.time_s
    host.run(10)
    assert bench.drive.time_s - before == pytest.approx(10 * 2e-3, abs=1e-12)
    time.sleep(0.05)
    assert bench.drive.time_s - before == pytest.approx(10 * 2e-3, abs=1e-12)


def test_rpdo_setpoints_are_latched_at_the_next_sync(bench: Bench) -> None:
    host, sdo = bench.host, bench.host.node.sdo
    host.enable(mode=10)
    host.run(2)
    per_mille = 150
    host.raw.send(
        can.Message(
            arbitration_id=RPDO3, data=struct.pack("<hh", per_mille, 0), is_extended_id=False
        )
    )
    host.drain()
    assert sdo[0x6074].raw == 0  # received, not yet latched
    data = host.run(1)
    rated = bench.drive.plant.rated_torque_nm
    assert data["demand"][0] == pytest.approx(per_mille * rated / 1000.0, abs=1e-6)
    assert sdo[0x6071].raw == per_mille  # written into the object dictionary


def test_tpdo_mapping_is_configurable_over_sdo(bench: Bench) -> None:
    host = bench.host
    host.map_tpdo(1, [(0x6041, 0), (0x6074, 0), (0x6061, 0)])
    host.node.tpdo.read()
    assert [(v.index, v.subindex) for v in host.node.tpdo[1].map] == [
        (0x6041, 0),
        (0x6074, 0),
        (0x6061, 0),
    ]
    host.operational()
    frames = host.sync()
    assert len(frames[TPDO1]) == 5
    assert struct.unpack("<Hhb", frames[TPDO1])[2] == 9
    sdo = host.node.sdo
    sdo[0x1A01][0].raw = 0
    sdo[0x1A01][1].raw = 0x60760020  # rated torque: not mappable
    assert abort_code(lambda: sdo.download(0x1A01, 0, b"\x01")) == 0x06040041
    for sub in range(1, 4):
        sdo[0x1A01][sub].raw = 0x606C0020
    assert abort_code(lambda: sdo.download(0x1A01, 0, b"\x03")) == 0x06040042


def test_store_and_restore_across_a_restart(
    make_bench: Callable[..., Bench], tmp_path: Path
) -> None:
    state = tmp_path / "drive.json"
    bench = make_bench(state_file=state)
    sdo = bench.host.node.sdo
    sdo[0x2000][1].raw = 1.25
    sdo[0x2101][1].raw = 0.003
    sdo[0x2100].raw = 1
    sdo[0x60FF].raw = 777  # a setpoint: not stored
    sdo[0x1010][1].raw = SAVE
    assert state.exists()

    again = make_bench(state_file=state).host.node.sdo
    assert again[0x2000][1].raw == pytest.approx(1.25)
    assert again[0x2101][1].raw == pytest.approx(0.003)
    assert again[0x2100].raw == 1
    assert again[0x60FF].raw == 0

    again[0x1011][1].raw = LOAD
    assert not state.exists()
    fresh = make_bench(state_file=state).host.node.sdo
    assert fresh[0x2000][1].raw == pytest.approx(0.5)
    assert fresh[0x2100].raw == 0


def test_same_inputs_give_an_identical_tpdo_stream(make_bench: Callable[..., Bench]) -> None:
    streams = []
    for _ in range(2):
        bench = make_bench(default_plant())  # with noise and quantisation
        host, sdo = bench.host, bench.host.node.sdo
        host.operational()
        host.enable(mode=9)
        sdo[0x60FF].raw = 10000
        streams.append([host.sync() for _ in range(200)])
    assert streams[0] == streams[1]
    speeds = {struct.unpack("<Hi", f[TPDO1])[1] for f in streams[0]}
    assert len(speeds) > 10


def test_sensor_quantisation_and_noise(make_bench: Callable[..., Bench]) -> None:
    plant = default_plant()
    bench = make_bench(plant)
    bench.host.operational()
    data = bench.host.run(400)
    speed = data["speed"]
    steps = speed / plant.quantum_rad_s
    assert abs(steps - steps.round()).max() < 0.01
    assert 0.5 * plant.noise_rad_s < speed.std() < 2.0 * plant.noise_rad_s
    ideal_bench = make_bench(ideal(plant))
    ideal_bench.host.operational()
    assert not ideal_bench.host.run(50)["speed"].any()


def test_controlword_by_rpdo_and_short_rpdo_gives_emcy(bench: Bench) -> None:
    host = bench.host
    rpdo1 = 0x200 + NODE_ID
    for word in (0x06, 0x07, 0x0F):
        host.raw.send(
            can.Message(
                arbitration_id=rpdo1, data=struct.pack("<Hb", word, 10), is_extended_id=False
            )
        )
        host.sync()
    assert statusword(bench) & 0x6F == 0x27
    assert host.node.sdo[0x6061].raw == 10
    host.raw.send(can.Message(arbitration_id=rpdo1, data=b"\x06", is_extended_id=False))
    host.sync()
    assert 0x8210 in host.emcy_codes()
    assert statusword(bench) & 0x6F == 0x27  # the short PDO was not applied


def test_nmt_reset_node_reloads_defaults_and_boots_again(bench: Bench) -> None:
    host, sdo = bench.host, bench.host.node.sdo
    sdo[0x2000][1].raw = 2.5
    host.enable()
    host.frames.clear()
    host.node.nmt.send_command(0x81)
    host.recv_until(lambda m: m.arbitration_id == 0x700 + NODE_ID)
    assert bytes(host.frames[-1].data) == b"\x00"
    assert sdo[0x2000][1].raw == pytest.approx(0.5)
    assert statusword(bench) & 0x4F == 0x40
    assert bench.drive.nmt_state == "PRE-OPERATIONAL"


def test_tpdo_transmission_type_n_sends_on_every_nth_sync(bench: Bench) -> None:
    host = bench.host
    host.node.sdo[0x1801][2].raw = 3
    host.frames.clear()
    for _ in range(9):
        host.sync(expect=(TPDO1,))
    host.drain()
    assert sum(m.arbitration_id == TPDO1 for m in host.frames) == 9
    assert sum(m.arbitration_id == TPDO2 for m in host.frames) == 3


class SocketcanBus(can.BusABC):
    """Stands in for python-can's SocketCAN bus (the drive tells it by its name)."""

    def __init__(self, sock: socket.socket) -> None:
        super().__init__(channel="vcan-stub")
        self.socket = sock
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        time.sleep(min(timeout if timeout is not None else 0.01, 0.01))
        return None, False


def test_on_socketcan_the_tpdos_are_the_frames_python_can_would_send() -> None:
    # The TPDOs of a SYNC go straight into the raw socket (the VM's hot path): the kernel
    # must get the very struct can_frame python-can's own send builds.
    from can.interfaces.socketcan.socketcan import build_can_frame

    ours, kernel = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    bus = SocketcanBus(ours)
    with ours, kernel, VirtualDrive(bus, node_id=1) as drive:
        drive._on_nmt_command(0, b"\x01\x01", 0.0)  # NMT start: TPDOs on SYNC
        drive.on_message(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        kernel.settimeout(1.0)
        frames = [kernel.recv(64) for _ in drive._tpdos]
        assert not [m for m in bus.sent if m.arbitration_id in (TPDO1, TPDO2)]
    bus.shutdown()
    assert {int.from_bytes(f[:4], "little") for f in frames} == {TPDO1, TPDO2}
    for frame in frames:
        cob_id, length = int.from_bytes(frame[:4], "little"), frame[4]
        assert length == next(p.length for p in drive._tpdos if p.cob_id == cob_id)
        msg = can.Message(arbitration_id=cob_id, data=frame[8 : 8 + length], is_extended_id=False)
        assert frame == build_can_frame(msg)


@pytest.mark.parametrize(("control_period_s", "cycle_us"), [(2e-3, 2000), (3e-4, 1200)])
def test_the_default_sync_period_is_one_the_drive_accepts(
    make_bench: Callable[..., Bench], control_period_s: float, cycle_us: int
) -> None:
    # The EDS's 1 ms is no whole number of a 2 ms or a 0.3 ms control period: the drive
    # starts at the next one that is, so a host that restores it after an experiment can.
    plant = replace(default_plant(), control_period_s=control_period_s)
    bench = make_bench(ideal(plant))
    sdo = bench.host.node.sdo
    assert sdo[0x1006].raw == cycle_us
    sdo[0x1006].raw = 3 * cycle_us
    sdo[0x1006].raw = cycle_us  # what the host's restore writes
    assert sdo[0x1006].raw == cycle_us
