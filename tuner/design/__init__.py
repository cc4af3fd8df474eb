"""Pure control maths of the speed loop: loop model, margins, gains, compensators, metrics.

Imports only :mod:`identification` and :mod:`tuner.errors` (no bus, no archive, no CLI).
"""
