"""Tools above the services: benchmarks, the lockstep closed loop, replays and experiments.

They may import services' cores to run them in one process; no service imports this package
(services meet only on the wire). Nothing here is installed on a sensor's Pi for it to run.
"""
