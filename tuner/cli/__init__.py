"""The ``servotune`` command line: thin click commands that parse, call the
library and print. Errors are mapped to exit codes in :mod:`tuner.errors`.
"""

from __future__ import annotations

import os

# The identification fits do thousands of tiny matrix operations: a multi-threaded
# BLAS makes each of them many times slower. Set before numpy is first imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import logging
import signal
import sys
import traceback
from collections.abc import Sequence
from types import FrameType

import click

from tuner import __version__
from tuner.cli.apply import apply
from tuner.cli.identify import identify
from tuner.cli.report import report
from tuner.cli.reset import reset
from tuner.cli.runs import runs
from tuner.cli.sim import sim
from tuner.cli.status import status
from tuner.cli.tune import tune
from tuner.cli.verify import verify
from tuner.errors import EXIT_INTERRUPTED, exit_code_for, one_line_message


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, "--version", "-V", prog_name="servotune")
@click.option("--debug", is_flag=True, help="Show tracebacks of errors.")
def cli(debug: bool) -> None:
    """Commission servo drives with compliant mechanics over CANopen.

    Identify the torsional resonance, apply an FIR or notch compensator and
    verify the gain margin, on a CAN bus (--interface/--channel) or against
    the virtual drive (--sim).
    """


# One module per command (tuner/cli/<command>.py), registered here.
cli.add_command(sim)
cli.add_command(runs)
cli.add_command(report)
cli.add_command(status)
cli.add_command(identify)
cli.add_command(apply)
cli.add_command(verify)
cli.add_command(tune)
cli.add_command(reset)


def _raise_interrupt(signum: int, frame: FrameType | None) -> None:
    # SIGTERM ends a run like Ctrl-C: the drive link's context manager disables the drive.
    raise KeyboardInterrupt


def run(argv: Sequence[str] | None = None, group: click.Group = cli) -> int:
    """Run the command line and return its exit code instead of exiting."""
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args or bool(os.environ.get("SERVOTUNE_DEBUG"))
    if not debug:
        # The CAN libraries log what our one-line error says again ("Transfer aborted by
        # client", "An error has caused receiving of messages to stop"): keep stderr to it.
        for name in ("can", "canopen", "can_remote"):
            logging.getLogger(name).setLevel(logging.CRITICAL)
    try:
        result = group.main(args=args, prog_name="servotune", standalone_mode=False)
    except click.exceptions.Exit as exc:
        return int(exc.exit_code)
    except click.exceptions.Abort:  # click turns Ctrl-C at a prompt into Abort
        click.echo("error: interrupted", err=True)
        return EXIT_INTERRUPTED
    except (Exception, KeyboardInterrupt) as exc:
        if debug:
            traceback.print_exc()
        click.echo(one_line_message(exc), err=True)
        return exit_code_for(exc)
    return result if isinstance(result, int) else 0


def main() -> None:
    """Console-script entry point."""
    # SIGHUP (the terminal or ssh session went away) ends a command like SIGTERM.
    for name in ("SIGTERM", "SIGHUP"):
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), _raise_interrupt)
    sys.exit(run())


if __name__ == "__main__":
    main()
