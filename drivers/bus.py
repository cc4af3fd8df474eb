"""Open a python-can bus from the shared options, python-can's configuration filling gaps."""

from __future__ import annotations

from typing import Any

import can

from drivers.errors import BusError

NO_BUS_MESSAGE = (
    "no CAN bus given: pass --interface and --channel (or set CAN_INTERFACE/CAN_CHANNEL "
    "or ~/.canrc), or use --sim for the virtual drive"
)


def resolve_bus_config(
    interface: str | None, channel: str | None, bitrate: int | None
) -> dict[str, Any]:
    """Merge the given values with python-can's configuration (env, ~/.canrc).

    Raises
    ------
    BusError
        Nothing configured, or an interface python-can does not know.
    """
    given: dict[str, Any] = {}
    if interface:
        given["interface"] = interface
    if channel:
        given["channel"] = channel
    if bitrate:
        given["bitrate"] = bitrate
    try:
        config = dict(can.util.load_config(config=given))
    except (can.CanInterfaceNotImplementedError, ValueError) as exc:
        if not interface:
            raise BusError(NO_BUS_MESSAGE) from None
        raise BusError(f"cannot use CAN interface {interface!r}: {exc}") from None
    if not config.get("interface"):
        raise BusError(NO_BUS_MESSAGE)
    if config.get("channel") is None and config["interface"] not in ("virtual",):
        raise BusError(
            f"no CAN channel for interface {config['interface']!r}: pass --channel "
            "(e.g. vcan0, PCAN_USBBUS1, ws://127.0.0.1:54701/)"
        )
    return config


def describe(config: dict[str, Any]) -> str:
    """``interface=... channel=...`` for messages."""
    text = f"interface={config.get('interface')} channel={config.get('channel')}"
    if config.get("bitrate"):
        text += f" bitrate={config['bitrate']}"
    return text


def open_bus(
    interface: str | None, channel: str | None, bitrate: int | None, **extra: Any
) -> can.BusABC:
    """Open a CAN bus.

    Parameters
    ----------
    interface, channel : str or None
        python-can interface and channel; ``None`` defers to python-can's configuration.
    bitrate : int or None
        Bit rate in bit/s.
    **extra
        Further keyword arguments for :class:`can.Bus`.

    Raises
    ------
    BusError
        Nothing configured, an unknown interface, or the bus could not be opened
        (the message names what was tried).
    """
    config = resolve_bus_config(interface, channel, bitrate)
    config.update(extra)
    try:
        return can.Bus(**config)
    except Exception as exc:  # interfaces raise anything from CanError to OSError
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise BusError(f"cannot open CAN bus ({describe(config)}): {reason}") from None
