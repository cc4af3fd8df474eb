"""Exceptions of the identification package.

Every exception raised on purpose by :mod:`identification` derives from
:class:`IdentificationError`; the message says what the user can do about it.
"""

from __future__ import annotations


class IdentificationError(Exception):
    """Base of all identification errors (exit code 2: the data cannot support a result)."""


class InvalidSignalError(IdentificationError):
    """NaN/inf values, non-uniform time, mismatched lengths, constant or saturated signals."""


class InsufficientDataError(IdentificationError):
    """Too short a record, or too few samples, for the requested band or resolution."""


class NoResonanceError(IdentificationError):
    """No resonance with enough coherence in the searched band."""


class GroundedAxisError(NoResonanceError):
    """The speed does not integrate the torque: the axis is held to the ground.

    Friction or a voltage drive's back-EMF dominates the inertia at the record's
    lowest frequencies; the two-mass model (a free rigid body plus one mode) cannot
    describe such an axis, so no mode is reported, whatever the axis has.
    """


class UnresolvedModeError(NoResonanceError):
    """The model search found a compliant mode but the record does not pin it down.

    Its frequency or damping interval is too wide to vouch for it (a closed loop
    that suppresses the torque at the mode, or a mode ringing longer than the
    record): a record with more torque at the mode (lower loop gains) may show it.
    """


class ExcitationError(IdentificationError):
    """An excitation request outside the Nyquist band or over a limit."""


class DataFileError(IdentificationError):
    """A recorded data file (e.g. CSV) is malformed."""


class NyquistLimitError(IdentificationError):
    """A resonance (or requested band) too close to the Nyquist frequency to be trusted."""


class FitFailedError(IdentificationError):
    """No two-mass model fits the data inside the physical range."""
