"""Exceptions of the drive side, in the manner of python-can's ``CanError`` tree.

Every exception raised on purpose by :mod:`drivers` derives from
:class:`DriveError`. The CLI maps them to exit codes in one place
(:mod:`tuner.errors`).
"""

from __future__ import annotations


class DriveError(Exception):
    """Base of all drive and bus errors (exit code 3)."""


class BusError(DriveError):
    """The CAN bus could not be opened, or it stopped working."""


class NodeNotFoundError(DriveError):
    """A node did not answer within the time allowed."""


class NotADriveError(DriveError):
    """The node answered but is not a CiA 402 drive."""


class SdoError(DriveError):
    """An SDO transfer failed; ``abort_code`` holds the CiA 301 abort code if any."""

    def __init__(self, message: str, abort_code: int | None = None) -> None:
        super().__init__(message)
        self.abort_code = abort_code


class DriveFaultError(DriveError):
    """The drive entered its fault state (CiA 402), e.g. after an EMCY."""


class SafetyAbortError(DriveError):
    """An experiment was stopped because a safety window was left."""


class RunawayError(SafetyAbortError):
    """The measured speed or torque demand left its window: what a loop that runs away does."""


class DriveStateUnknownError(DriveError):
    """Stopping the drive could not be confirmed: it may still produce torque (exit 3)."""


class SecondMasterError(DriveError):
    """Another SDO client or NMT master talks to the node: refused before enabling (exit 3)."""


class LimitsError(DriveError, ValueError):
    """Safety limits that are not positive finite numbers (an input error, exit code 2)."""


class ExperimentError(DriveError):
    """An experiment did not produce usable data (e.g. too many lost cycles)."""


class ProfileError(DriveError):
    """A drive profile or a parameter request is invalid (an input error, exit code 2)."""


class DriveStateFileError(ProfileError):
    """The virtual drive's stored-parameter file is corrupt (an input error, exit code 2)."""


class PlantFileError(ProfileError):
    """A virtual-drive plant file is invalid (an input error, exit code 2)."""
