"""The virtual two-mass drive: a CiA 402 servo node on a python-can bus.

:class:`~drivers.virtual.node.VirtualDrive` is the node,
:func:`~drivers.virtual.plant.load_plant` / :func:`~drivers.virtual.plant.default_plant`
read its plant file; the object dictionary is ``servotune-virtual.eds``
(OBJECTS.md). Host code must not import the plant to learn about the axis.
"""
