"""``plcsafe view``: the cell in 3D with Rerun, live or saved to an .rrd file (a workstation tool).

``geometry`` turns messages into arrays (pure numpy, tested without Rerun); ``log`` sends those
arrays to Rerun; ``cli`` subscribes to a cell and drives both. No service imports this package,
and only ``log`` and ``cli`` import rerun, lazily from ``plcsafe view``.
"""
