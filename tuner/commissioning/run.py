"""One command's session with the drive: connect, open the run file, archive every frame.

:func:`drive_run` is what ``identify``, ``apply``, ``verify`` and ``tune`` run
inside: the drive link's context disables the drive however the block is left, and
the run file is closed readable (status ``interrupted`` or ``error`` on an exception).
"""

from __future__ import annotations

import contextlib
import hashlib
import sys
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path

import can

from drivers.cia402 import Drive, open_drive
from tuner.archive import RunWriter
from tuner.archive.format import clean_name
from tuner.commissioning import drive_state
from tuner.commissioning.options import BusOptions


class FrameBuffer(can.Listener):
    """Holds the frames of the connection until the run file exists, then forwards them."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: list[can.Message] = []
        self._run: RunWriter | None = None

    def on_message_received(self, msg: can.Message) -> None:
        run = self._run
        if run is None:
            with self._lock:
                if self._run is None:
                    self._pending.append(msg)
                    return
                run = self._run
        run.add_frame(msg)

    def attach(self, run: RunWriter) -> None:
        """Forward the frames held so far and every later one to ``run``."""
        with self._lock:
            pending, self._pending = self._pending, []
            self._run = run
        for msg in pending:
            run.add_frame(msg)


def sim_state_file(bus: BusOptions, archive: Path) -> Path | None:
    """Where the in-process virtual drive keeps its "flash" (``None`` off ``--sim``).

    It lives in the archive, so that ``apply --sim --store`` and a later
    ``verify --sim`` (or ``status --sim``) see the same drive; one per node and
    plant file, so that a drive set up on one plant never leaks into another's.
    """
    if not bus.sim:
        return None
    archive.mkdir(parents=True, exist_ok=True)
    if bus.sim_plant is None:
        plant = "default"
    else:
        try:
            digest = hashlib.sha256(Path(bus.sim_plant).read_bytes()).hexdigest()[:12]
        except OSError:  # the drive's own loader names the problem
            digest = "unreadable"
        plant = f"{clean_name(Path(bus.sim_plant).stem)}-{digest}"
    family = f"-{clean_name(bus.sim_emulate)}" if bus.sim_emulate else ""
    return archive / f".sim-state-node{bus.node}-{plant}{family}.json"


@contextlib.contextmanager
def connect(
    bus: BusOptions, archive: Path, listeners: Sequence[can.Listener] = ()
) -> Iterator[Drive]:
    """Open the drive the options name (with ``--sim``: the archive's virtual drive).

    Without ``--profile`` the profile comes from the drive's identity; when none of
    the shipped ones matches, one ``warning:`` line on stderr says what is lost.
    """
    with open_drive(
        **bus.drive_kwargs(), sim_state_file=sim_state_file(bus, archive), listeners=listeners
    ) as drive:
        if drive.profile_warning:
            print(f"warning: {drive.profile_warning}", file=sys.stderr, flush=True)
        yield drive


@contextlib.contextmanager
def drive_run(
    command: str, bus: BusOptions, archive: Path, argv: Sequence[str] = ()
) -> Iterator[tuple[Drive, RunWriter]]:
    """Connect to the drive, then open this command's run file; close both on exit.

    Parameters
    ----------
    command : str
        Command name recorded in the run (``identify``, ``apply``, ...).
    bus : BusOptions
        Where the drive is.
    archive : pathlib.Path
        Archive directory of the run file.
    argv : sequence of str
        Command line recorded in the run.
    """
    frames = FrameBuffer()
    with (
        connect(bus, archive, listeners=[frames]) as drive,
        RunWriter.create(archive, command, bus.node, list(argv)) as run,
    ):
        frames.attach(run)
        run.write_identity(drive_state.identity_dict(drive))
        yield drive, run
