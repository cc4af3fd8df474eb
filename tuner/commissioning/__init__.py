"""The commissioning procedures over one connected drive, and what they take and give.

:mod:`.options` (typed, checked options), :mod:`.results` (result dataclasses with
``as_dict()``), :mod:`.run` (connect and open the run file), :mod:`.identify`,
:mod:`.apply` (and ``--raise-gain``), :mod:`.verify`, :mod:`.tune`, with
:mod:`.drive_state` (what they read and write of the drive) and :mod:`.analysis`
(captures to numbers). No click here: the command line is :mod:`tuner.cli`.
"""
