"""Real faults injected into the running cell by the fault bench's own machinery (lab.faults):
every service a process, mTLS, plc-red's host in a network namespace, the incident log on a
1 MiB tmpfs. Needs root (namespaces, mounts).

- SIGKILL of plc-blue's driver: workstation A's robots come to rest, no stop of workstation B's
  is laid to it, the supervisor's restart brings A back (auto resume), no incident lost;
- the incident log's disk full while stops happen: every incident the arbiter published is in
  the log once space returns.
"""

from __future__ import annotations

import os
import signal
import subprocess

import pytest

from lab.faults.bench import A, ALL, B, Bench
from lab.faults.cell import FaultCell
from lab.faults.netns import HostNamespace
from lab.faults.rows import FaultSpec

pytestmark = pytest.mark.subprocess


NO_NAMESPACES = HostNamespace.available()  # None where namespaces can be made (root, ip netns)


@pytest.mark.skipif(NO_NAMESPACES is not None, reason=NO_NAMESPACES or "")
def test_driver_kill_and_a_full_incident_disk(tmp_path):
    with FaultCell(tmp_path / "cell", subnet="10.231.78.0") as fc:
        bench = Bench(fc, hold_s=1.0, recover_s=60.0)
        spec = FaultSpec("SIGKILL driver", A, bench.b.stop(bench.b.detections_s), "stale detections")
        row = bench.trial(spec, lambda: fc.signal("driver-plc-blue", signal.SIGKILL), None)
        assert row["all_moving_before"]
        assert all(v is not None for v in row["at_rest_ms"].values()), row  # A came to rest ...
        # ... and the fault did not reach B: no stop of B's robots is laid to plc-blue. (That B
        # kept moving throughout is the bench's figure, not this test's: on two cores the
        # simulated controllers of all four robots, under the SCHED_FIFO services, now and then
        # miss a joint or permit deadline of their own, with no fault at all; docs/reliability.md.)
        b_stops_for_blue = [s for s in row["stops_logged"] if s.split(":")[0] in B and "plc-blue" in s]
        assert row["others_kept_moving"] is True or not b_stops_for_blue, row
        assert row["recovered"] and row["incidents_lost"] == 0 and row["incidents_on_bus"] >= 2, row
        assert row["sim_run_queue_wait_s_per_s"] is not None and row["sim_run_queue_wait_s_per_s"] >= 0, row

        bench.disk_full()
        row = bench.rows[-1]
        assert row["arbiter_writes_failed"] > 0, row  # the full disk was hit ...
        assert row["arbiter_held_records_written"], row
        assert row["incidents_on_bus"] >= 2 and row["incidents_lost"] == 0, row  # ... and nothing lost
        assert row["recovered"], row
    # nothing left behind
    assert fc.ns.name not in subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert str(fc.tmpfs) not in open("/proc/mounts").read()
    assert not any(p.poll() is None for p in fc.procs.values())
    assert ALL and os.path.exists(tmp_path / "cell" / "incidents.jsonl")
