"""``servotune status``: what the drive is doing and what it is set to."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from drivers.cia402 import Drive
from drivers.codes import emcy_text
from drivers.errors import DriveError
from drivers.profile import COMPENSATOR_PARAMETERS
from tuner.cli.axes import for_each_axis
from tuner.cli.formatting import emit_table, fmt
from tuner.cli.options import archive_option, bus_options, json_option
from tuner.commissioning.options import BusOptions
from tuner.commissioning.run import connect

_COMPENSATORS = {0: "none", 1: "FIR", 2: "notch (K1..K5)", 3: "notch (frequency/damping)"}
_SETTINGS = ("speed_kp", "speed_ki", "feedback_side", "max_torque_nm", "max_speed_rad_s")


def _optional(drive: Drive, names: tuple[str, ...]) -> dict[str, float | None]:
    """Read what the profile has; ``None`` where a read is refused."""
    out: dict[str, float | None] = {}
    for name in names:
        if drive.has(name):
            try:
                out[name] = drive.read(name)
            except DriveError:
                out[name] = None
    return out


def _torque_filter(drive: Drive) -> list[dict[str, Any]]:
    """A biquad drive's stages as it holds them (type by name), ``[]`` for other drives."""
    spec = drive.profile.torque_filter
    if spec is None or spec.kind != "biquad":
        return []
    stages = []
    for stage in spec.stages:
        values = _optional(drive, (stage.type, stage.frequency_hz, stage.q, stage.gain_db))
        code = values[stage.type]
        stages.append(
            {
                "type": None if code is None else stage.type_name(round(code)) or str(code),
                "frequency_hz": values[stage.frequency_hz],
                "q": values[stage.q],
                "gain_db": values[stage.gain_db],
            }
        )
    return stages


def collect_status(drive: Drive) -> dict[str, Any]:
    """Everything ``status`` shows, as one JSON-ready dict."""
    error_code = int(drive.read_raw("error_code"))
    loop = drive.loop
    return {
        "node": drive.node_id,
        "channel": drive.channel_label,
        "profile": drive.profile.name,
        "identity": drive.identity.to_dict(),
        "nmt_state": drive.nmt_state,
        "cia402_state": drive.cia402_state,
        "statusword": drive.statusword,
        "mode": drive.mode,
        "rated_torque_nm": drive.rated_torque_nm,
        "sample_period_s": drive.sample_period_s,
        "loop": {
            "control_period_s": loop.control_period_s,
            "current_loop_pole_rad_s": loop.current_loop_pole_rad_s,
            "computation_delay_samples": loop.computation_delay_samples,
            "fir_realisation": loop.fir_realisation,
        },
        "settings": _optional(drive, _SETTINGS),
        "compensator": _optional(drive, COMPENSATOR_PARAMETERS),
        "torque_filter": _torque_filter(drive),
        "error_code": error_code,
        "error": emcy_text(error_code) if error_code else None,
        "faults": [f.to_dict() for f in drive.faults],
    }


def _print(status: dict[str, Any]) -> None:
    ident = status["identity"]

    def hex_or_dash(value: int | None) -> str:
        return "-" if value is None else f"0x{value:08X}"

    emit_table(
        [
            ("node", f"{status['node']} on {status['channel']} (profile {status['profile']})"),
            (
                "vendor / product",
                f"{hex_or_dash(ident['vendor_id'])} / {hex_or_dash(ident['product_code'])}",
            ),
            (
                "revision / serial",
                f"{hex_or_dash(ident['revision'])} / "
                f"{ident['serial_number'] if ident['serial_number'] is not None else '-'}",
            ),
            ("device type", hex_or_dash(ident["device_type"])),
            ("NMT state", status["nmt_state"]),
            (
                "CiA 402 state",
                f"{status['cia402_state']} (statusword 0x{status['statusword']:04X})",
            ),
            ("mode", status["mode"]),
            ("rated torque", fmt(status["rated_torque_nm"], ".3g", "N m")),
            ("SYNC period", fmt(status["sample_period_s"] * 1e3, ".4g", "ms")),
        ],
        title="drive",
    )
    loop = status["loop"]
    emit_table(
        [
            ("control period", fmt(loop["control_period_s"] * 1e6, ".4g", "us")),
            ("current-loop pole", fmt(loop["current_loop_pole_rad_s"], ".4g", "rad/s")),
            ("computation delay", f"{loop['computation_delay_samples']} samples"),
            ("FIR realisation", loop["fir_realisation"]),
        ],
        title="loop structure",
    )
    units = {
        "speed_kp": "N m s/rad",
        "speed_ki": "N m/rad",
        "max_torque_nm": "N m",
        "max_speed_rad_s": "rad/s",
        "fir_delay_s": "s",
        "notch_frequency_hz": "Hz",
    }
    settings = status["settings"]
    if settings:
        rows = [(k, fmt(v, ".5g", units.get(k, ""))) for k, v in settings.items()]
        side = settings.get("feedback_side")
        rows = [
            ("feedback_side", {0: "motor", 1: "load"}.get(round(side), str(side)))
            if k == "feedback_side" and side is not None
            else (k, v)
            for k, v in rows
        ]
        emit_table(rows, title="settings")
    comp = dict(status["compensator"])
    if comp:
        kind = comp.pop("compensator_type", None)
        rows = [("type", "-" if kind is None else _COMPENSATORS.get(int(kind), str(kind)))]
        rows += [(k, fmt(v, ".6g", units.get(k, ""))) for k, v in comp.items()]
        emit_table(rows, title="compensator")
    elif status["torque_filter"]:
        rows = []
        for i, st in enumerate(status["torque_filter"], start=1):
            text = str(st["type"])
            if st["type"] not in ("off", None):
                text += (
                    f" {fmt(st['frequency_hz'], '.6g', 'Hz')}, Q {fmt(st['q'], '.4g')}, "
                    f"{fmt(st['gain_db'], '.4g', 'dB')}"
                )
            rows.append((f"biquad {i}", text))
        emit_table(rows, title="torque-reference filter")
    else:
        click.echo(f"compensator\n  (profile {status['profile']} has no torque-reference filter)")
    faults = status["faults"]
    rows = [("error code", status["error"] or "none")]
    rows += [("EMCY", f["text"]) for f in faults]
    emit_table(rows, title="faults")


@click.command("status")
@bus_options
@archive_option
@json_option
def status(bus: list[BusOptions], archive: Path, as_json: bool) -> int:
    """Show the drive: identity, NMT and CiA 402 state, mode, gains, compensator, faults."""

    def run_one(axis: BusOptions) -> tuple[int, dict[str, Any]]:
        with connect(axis, archive) as drive:
            return 0, collect_status(drive)

    return for_each_axis(bus, as_json, run_one, _print)
