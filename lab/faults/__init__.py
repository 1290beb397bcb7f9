"""``plcsafe bench faults``: faults injected into the running cell (every service a process,
through a loopback router), each scored by the robots' own status reports.

- ``rows``: the pure scoring of one fault from recorded timelines (what the tests pin down);
- ``netns``: a network namespace with a veth pair, the sensor host that can be cut off;
- ``cell``: the cell under test (the stack supervisor, the cut-off sensor host, the tmpfs of
  the incident log, the monitoring session) and its clean-up;
- ``tools``: the misbehaving clients run as their own processes (a flood, a slow subscriber);
- ``bench``: the faults, in order, and the JSON.
"""
