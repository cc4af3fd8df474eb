"""The ``servotune`` command line: thin click commands that parse, call the
library and print. Errors are mapped to exit codes in :mod:`tuner.errors`.
"""

from __future__ import annotations

import os

# The identification fits do thousands of tiny matrix operations: a multi-threaded
# BLAS makes each of them many times slower. Set before numpy is first imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import importlib
import logging
import signal
import sys
import traceback
from collections.abc import Sequence
from types import FrameType

import click

from tuner import __version__
from tuner.errors import EXIT_INTERRUPTED, exit_code_for, one_line_message

#: One module per command (tuner/cli/<command>.py), imported only when that command
#: runs, so that --version, --help and shell completion answer at once (the commands
#: pull in scipy). The one-line help shown by ``servotune --help`` is the command's
#: own (tests/test_cli_frame.py checks that they agree).
COMMANDS: dict[str, str] = {
    "identify": "Excite the axis, log speed and torque, find the resonance.",
    "apply": "Design the FIR or notch compensator and write it into the drive.",
    "verify": "Measure the loop with the compensator in; check gain and phase margin.",
    "tune": "Identify, apply, set the gains that keep the margins, verify, in one run.",
    "status": "Show the drive: identity, NMT and CiA 402 state, mode, gains, compensator, faults.",
    "scan": "List the nodes on the bus: identity, NMT state and matched profile.",
    "params": "Save the drive's tuning objects to a TOML file, or load them back.",
    "profile": "Profiles of drives: write a skeleton from an EDS/XDF file.",
    "reset": "Show the drive's fault (error code 0x603F, EMCYs seen), then clear it.",
    "sim": "Run the virtual two-mass CiA 402 drive on a CAN bus until Ctrl-C.",
    "runs": "The archive of run files: list, show, export, recover.",
    "report": "Bode plots (FRF, model, compensator, loop with margins) and step responses of RUN.",
}


class _LazyGroup(click.Group):
    """A click group whose commands are imported when they are looked up to run."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(set(super().list_commands(ctx)) | set(COMMANDS))

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in self.commands and cmd_name in COMMANDS:
            module = importlib.import_module(f"tuner.cli.{cmd_name}")
            self.add_command(getattr(module, cmd_name), cmd_name)
        return super().get_command(ctx, cmd_name)

    def shell_complete(
        self, ctx: click.Context, incomplete: str
    ) -> list[click.shell_completion.CompletionItem]:
        # click's own asks every matching command for its help, importing it: the
        # table has the help, so a TAB on a command name imports nothing.
        from click.shell_completion import CompletionItem

        names = [n for n in self.list_commands(ctx) if n.startswith(incomplete)]
        items = [CompletionItem(n, help=COMMANDS.get(n)) for n in names]
        return items + click.Command.shell_complete(self, ctx, incomplete)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        # The listing from the table above: importing every command to ask it would
        # cost the second the lazy import saves.
        rows = [(name, COMMANDS[name]) for name in self.list_commands(ctx) if name in COMMANDS]
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


@click.group(cls=_LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, "--version", "-V", prog_name="servotune")
@click.option("--debug", is_flag=True, help="Show tracebacks of errors.")
def cli(debug: bool) -> None:
    """Commission servo drives with compliant mechanics over CANopen.

    Identify the torsional resonance, apply an FIR or notch compensator and
    verify the gain margin, on a CAN bus (--interface/--channel) or against
    the virtual drive (--sim).
    """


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
