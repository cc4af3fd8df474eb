"""SDO abort texts come from canopen's CiA 301 table, with ours only where clearer."""

from __future__ import annotations

from canopen.sdo.exceptions import SdoAbortedError

from drivers.codes import SDO_ABORT_CODES, sdo_abort_text


def test_every_canopen_abort_code_has_a_text() -> None:
    assert set(SdoAbortedError.CODES) <= set(SDO_ABORT_CODES)
    assert sdo_abort_text(0x06010002) == "0x06010002 (attempt to write a read only object)"


def test_our_clearer_text_wins_and_unknown_codes_say_so() -> None:
    assert sdo_abort_text(0x05040000) == "0x05040000 (SDO protocol timed out)"
    assert "vendor specific" in sdo_abort_text(0x12345678)
