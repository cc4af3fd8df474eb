"""Frame-level tests against a scripted node: PDO mapping and SDO error paths."""

from __future__ import annotations

import contextlib
import struct
import uuid
from collections.abc import Iterator

import can
import numpy as np
import pytest

from drivers.cia402 import Drive, connect_drive
from drivers.cia402.experiment import Experiment, SafetyLimits
from drivers.errors import NodeNotFoundError, NotADriveError, SdoError

from .fakenode import FakeNode, drive_objects

NODE = 5


@contextlib.contextmanager
def scripted(
    objects: dict[tuple[int, int], bytes] | None = None, **kwargs: object
) -> Iterator[tuple[Drive, FakeNode]]:
    channel = f"scripted-{uuid.uuid4().hex}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    host_bus = can.Bus(interface="virtual", channel=channel)
    fake = FakeNode(node_bus, NODE, objects or drive_objects(), **kwargs)  # type: ignore[arg-type]
    try:
        with connect_drive(
            host_bus, node=NODE, profile="generic-cia402", channel_label="vtest", timeout_s=0.5
        ) as drive:
            yield drive, fake
    finally:
        fake.close()
        host_bus.shutdown()
        node_bus.shutdown()


def mapping(fake: FakeNode, map_index: int) -> list[int]:
    """The final mapping entries written to one PDO mapping record."""
    count = fake.written(map_index, 0)[-1]
    return [fake.written(map_index, sub)[-1] for sub in range(1, count + 1)]


def test_connect_reads_identity_and_sets_the_consumer_heartbeat() -> None:
    with scripted() as (drive, fake):
        assert drive.identity.vendor_id == 0x1234
        assert drive.identity.serial_number is None  # 0x1018:4 not there
        assert drive.rated_torque_nm == pytest.approx(2.0)
        assert fake.written(0x1016, 1) == [(127 << 16) | 500]
    assert fake.written(0x1016, 1)[-1] == 0  # released on close


@pytest.mark.parametrize("lockstep", [True, False])
def test_pdo_mapping_written_over_sdo(lockstep: bool) -> None:
    with scripted() as (drive, fake):
        exp = Experiment(
            drive, "velocity", SafetyLimits(), max_lost_fraction=0.01, lockstep=lockstep
        )
        exp.prepare()
        # RPDO1: target velocity (I32), torque offset (I16), target torque (I16).
        assert mapping(fake, 0x1600) == [0x60FF0020, 0x60B20010, 0x60710010]
        assert fake.written(0x1400, 1)[-1] == 0x200 + NODE
        assert fake.written(0x1400, 2)[-1] == 1  # latched on every SYNC
        tpdo = [
            e for m in range(0x1A00, 0x1A04) if fake.written(m, 0)[-1] for e in mapping(fake, m)
        ]
        assert tpdo[:3] == [0x60410010, 0x606C0020, 0x60740010]
        echoed = {0x60FF0020, 0x60B20010, 0x60710010}
        assert echoed <= set(tpdo) if not lockstep else not echoed & set(tpdo)
        assert 0x60640020 in tpdo  # position, for the travel window
        # Each PDO is disabled (bit 31) while its mapping is rewritten, then enabled.
        assert fake.written(0x1800, 1) == [0x80000180 + NODE, 0x180 + NODE]
        assert fake.written(0x1803, 1)[-1] & 0x80000000  # unused TPDO4 stays off


def test_tpdo_values_are_decoded_and_scaled() -> None:
    def tpdos(k: int) -> list[tuple[int, bytes]]:
        # statusword, velocity (0.001 rad/s), torque demand (per mille of 2 N m) | position
        if k == 20:
            return [(0x180 + NODE, b"\x37\x12")]  # a short frame: this cycle is lost
        return [
            (0x180 + NODE, struct.pack("<Hih", 0x1237, 1500 + k, -250)),
            (0x280 + NODE, struct.pack("<i", 10 * k)),
        ]

    with scripted() as (drive, fake):
        fake.on_sync = tpdos
        exp = Experiment(drive, "velocity", SafetyLimits(), max_lost_fraction=0.05, lockstep=True)
        exp.prepare()
        cap = exp.run(target_velocity_rad_s=1.0, n_cycles=50)
    ok = ~cap.lost
    assert cap.lost_count == 1 and cap.lost[20]
    k = np.arange(50)[ok]
    np.testing.assert_allclose(cap.speed_rad_s[ok], (1500 + k) * 1e-3)
    np.testing.assert_allclose(cap.torque_demand_nm[ok], -0.5)
    assert cap.position_rad is not None
    np.testing.assert_allclose(cap.position_rad[ok], k * 1e-2)
    assert np.all(cap.statusword[ok] == 0x1237)


def test_tpdo_layout_matches_what_the_fake_sends() -> None:
    # Guard for the test above: the generic layout is statusword+speed+torque | position.
    with scripted() as (drive, _):
        exp = Experiment(drive, "velocity", SafetyLimits(), max_lost_fraction=0.01, lockstep=True)
        exp.prepare()
        assert [[n for n, _ in p.signals] for p in exp._tx] == [
            ["statusword", "speed_rad_s", "torque_demand_nm"],
            ["position_rad"],
        ]


@pytest.mark.parametrize(
    ("code", "meaning"),
    [
        (0x06090011, "sub-index does not exist"),
        (0x06010001, "attempt to read a write only object"),
        (0x08000022, "because of the present device state"),
        (0x0BADC0DE, "not a CiA 301 abort code"),
    ],
)
def test_sdo_abort_on_read_names_code_and_meaning(code: int, meaning: str) -> None:
    with (
        scripted(aborts={(0x6080, 0): code}) as (drive, _),
        pytest.raises(SdoError, match=f"0x{code:08X} \\(.*{meaning}") as info,
    ):
        drive.read("max_speed_rad_s")
    assert info.value.abort_code == code
    assert "max_speed_rad_s (0x6080:00) on node 5" in str(info.value)


def test_sdo_abort_on_write() -> None:
    with (
        scripted(aborts={(0x6080, 0): 0x06090031}) as (drive, _),
        pytest.raises(SdoError, match="written too high") as info,
    ):
        drive.write("max_speed_rad_s", 100.0)
    assert info.value.abort_code == 0x06090031


def test_refused_pdo_mapping_is_an_sdo_error() -> None:
    with scripted(aborts={(0x1A00, 2): 0x06040041}) as (drive, _):
        exp = Experiment(drive, "velocity", SafetyLimits(), max_lost_fraction=0.01, lockstep=True)
        with pytest.raises(SdoError, match=r"refused the PDO mapping.*cannot be mapped"):
            exp.prepare()


def test_no_answer_names_node_channel_and_time() -> None:
    channel = f"scripted-{uuid.uuid4().hex}"
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        with (
            pytest.raises(NodeNotFoundError) as info,
            connect_drive(bus, node=9, timeout_s=0.3, channel_label="vtest"),
        ):
            pass
    finally:
        bus.shutdown()
    assert str(info.value) == "no response from node 9 on vtest within 0.3 s"


def test_a_node_that_is_no_cia402_drive_is_refused() -> None:
    with (
        pytest.raises(NotADriveError, match=r"not a CiA 402 drive \(device type 0x00000191"),
        scripted(drive_objects(device_type=0x00000191)),
    ):
        pass
