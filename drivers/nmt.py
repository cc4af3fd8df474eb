"""NMT commands sent on their own (CiA 301 7.2.8.3.1), outside a drive link."""

from __future__ import annotations

import can

from drivers.bus import open_bus, shutdown_quietly
from drivers.errors import BusError

#: NMT command specifier: enter PRE-OPERATIONAL (a node's PDOs stop, SDO still answers).
NMT_ENTER_PRE_OPERATIONAL = 0x80


def enter_pre_operational(
    interface: str | None, channel: str | None, bitrate: int | None, node: int
) -> None:
    """Put ``node`` into NMT PRE-OPERATIONAL: it stops sending its PDOs.

    A drive an experiment left OPERATIONAL keeps sending its TPDOs on every
    SYNC; with several axes on one bus those frames would load the bus (and
    the host) during the next axis's experiment.

    Raises
    ------
    BusError
        The bus could not be opened or the frame not sent.
    """
    bus = open_bus(interface, channel, bitrate)
    try:
        bus.send(
            can.Message(
                arbitration_id=0x000,
                data=bytes([NMT_ENTER_PRE_OPERATIONAL, node]),
                is_extended_id=False,
            ),
            timeout=1.0,
        )
    except can.CanError as exc:
        raise BusError(f"sending NMT pre-operational to node {node} failed: {exc}") from None
    finally:
        shutdown_quietly(bus)
