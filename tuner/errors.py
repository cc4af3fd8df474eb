"""The tuner's exceptions and the one place where every error becomes an exit code.

Exit codes (docs/architecture.md): 0 done/passed, 1 verification failed,
2 usage or input error, 3 drive or bus error, 130 interrupted. An exception
nobody expected is a bug: it exits with 70 (EX_SOFTWARE) and asks for
``--debug``.
"""

from __future__ import annotations

from drivers.errors import DriveError, LimitsError, ProfileError
from identification.errors import IdentificationError

EXIT_OK = 0
EXIT_VERIFICATION_FAILED = 1
EXIT_USAGE = 2
EXIT_DRIVE = 3
EXIT_INTERNAL = 70
EXIT_INTERRUPTED = 130


class TuningError(Exception):
    """Base of the tuner's own errors (exit code 2 unless a subclass says otherwise)."""


class InputError(TuningError):
    """Bad user input found after parsing: a missing run, a bad option combination."""


class ArchiveError(TuningError):
    """A run file is missing, truncated or unreadable."""


class DesignError(TuningError):
    """No compensator or gain could be designed for the model at hand."""


class VerificationFailedError(TuningError):
    """Verification ran and the drive did not pass (exit code 1)."""


# Most specific first: ProfileError is a DriveError but an input problem.
_EXIT_CODES: tuple[tuple[type[BaseException], int], ...] = (
    (VerificationFailedError, EXIT_VERIFICATION_FAILED),
    (ProfileError, EXIT_USAGE),
    (LimitsError, EXIT_USAGE),
    (DriveError, EXIT_DRIVE),
    (IdentificationError, EXIT_USAGE),
    (TuningError, EXIT_USAGE),
    (KeyboardInterrupt, EXIT_INTERRUPTED),
)


def _command_line_error(exc: BaseException) -> bool:
    # click's UsageError, BadParameter and FileError, known without importing click
    # (only tuner.cli does): they carry format_message(); Exit and Abort do not.
    return type(exc).__module__.split(".")[0] == "click" and hasattr(exc, "format_message")


def exit_code_for(exc: BaseException) -> int:
    """Return the exit code of docs/architecture.md for an exception."""
    if _command_line_error(exc):
        return EXIT_USAGE
    for cls, code in _EXIT_CODES:
        if isinstance(exc, cls):
            return code
    return EXIT_INTERNAL


def one_line_message(exc: BaseException) -> str:
    """Return ``error: ...`` on one line for an exception."""
    if isinstance(exc, KeyboardInterrupt):
        return "error: interrupted"
    text = (
        exc.format_message()  # type: ignore[attr-defined]
        if _command_line_error(exc)
        else str(exc) or type(exc).__name__
    )
    text = " ".join(text.split())
    if exit_code_for(exc) == EXIT_INTERNAL:
        text = f"internal error ({type(exc).__name__}): {text} (run with --debug for the traceback)"
    return f"error: {text}"
