"""The node runtime: a service is a pure core that declares inputs and timers; this runs it.

Layers (nothing here imports zenoh except :mod:`common.runtime.zenoh`, loaded by ``run``):

    api.py     Input, Liveliness, Timer, QoS, Outputs, Service, RateLimitedLog (declarations)
    loop.py    Runtime (dispatch, timers, publishing, counters), clocks, ``run`` (the entry point)
    zenoh.py   the Zenoh transport: a Bus and one sender per QoS class
    memory.py  an in-memory transport and ``lockstep``: the same services on a virtual clock

See docs/architecture.md for the picture and a worked example.
"""

from common.runtime.api import Input, Liveliness, Outputs, QoS, RateLimitedLog, Service, Timer
from common.runtime.loop import Delivery, Runtime, VirtualClock, WallClock, run

__all__ = ["Input", "Liveliness", "Outputs", "QoS", "RateLimitedLog", "Service", "Timer",
           "Delivery", "Runtime", "VirtualClock", "WallClock", "run"]
