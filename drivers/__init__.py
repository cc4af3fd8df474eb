"""Everything that talks CAN: the bus, the CiA 402 drive link, profiles, captures
and the virtual two-mass drive.

Imports nothing of :mod:`tuner` or :mod:`identification` (architecture rule).
"""
