"""``plcsafe bench <name>``: the benchmark programs, one module each (registered in
``plcsafe/cli.py`` BENCHES).

Every one prints :func:`lab.probe.probe_record` as ``"probe"`` in its JSON, so that a figure can
be compared with another run's only in proportion to the machine's speed on the day.
"""
