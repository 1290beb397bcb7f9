"""The router keeps forwarding while the links of a cut-off host close (docs/reliability.md).

zenoh 1.10 closes an expired link with SO_LINGER 10 s inside a worker of its RX runtime: with
the host unreachable and bytes unsent, close(2) blocks that thread. Two clients in a network
namespace made here (a sensor host's planner and driver) subscribe to a busy key; their veth is
taken down; while two of the router's threads sit in close(2), a subscriber on loopback must
still receive what a publisher on loopback sends. With zenoh's default 2 RX workers it received
nothing until the link came back in 1 of 4 runs here (in the others zenoh had already handed a
worker over to a spare thread). Needs root; traffic only on loopback and the namespace.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from common.bus import free_loopback_port, loopback, zenoh_config
from common.router import ROUTER_RX_WORKERS
from lab.faults.netns import HostNamespace

pytestmark = pytest.mark.subprocess

REPO = Path(__file__).resolve().parent.parent
NO_NAMESPACES = HostNamespace.available()
CLOSE = "3"  # x86-64 syscall number of close(2), as /proc/PID/task/TID/syscall shows it
HOST_CLIENT = """
import sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"client"'); c.insert_json5("connect/endpoints", '["tcp/%s"]' % sys.argv[1])
c.insert_json5("scouting/multicast/enabled", "false"); c.insert_json5("transport/link/tx/lease", "1000")
with zenoh.open(c) as s:
    sub = s.declare_subscriber("cut/busy", lambda sample: None)
    print("ready", flush=True)
    sys.stdin.read()
"""


def _threads_in_close(pid: int) -> int:
    n = 0
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            n += open(f"/proc/{pid}/task/{tid}/syscall").read().split()[0] == CLOSE
        except (OSError, IndexError):
            pass
    return n


def _rx_threads(pid: int) -> set[str]:
    names = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            names.add(open(f"/proc/{pid}/task/{tid}/comm").read().strip())
        except OSError:
            pass
    return {n for n in names if n.startswith("rx-")}


@pytest.mark.skipif(NO_NAMESPACES is not None, reason=NO_NAMESPACES or "")
def test_router_forwards_while_a_cut_hosts_links_close():
    port = free_loopback_port()
    procs: list[subprocess.Popen] = []
    with HostNamespace(f"plcsafe-cut-{os.getpid()}", f"ct{os.getpid() % 100000}", "10.231.79.0") as ns:
        try:
            router = subprocess.Popen([sys.executable, "-m", "plcsafe", "router", "--listen", f"tcp/127.0.0.1:{port}",
                                       "--listen", f"tcp/{ns.root_ip}:{port}", "--no-multicast-scouting"],
                                      cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            procs.append(router)
            assert "router listening on" in router.stdout.readline(), router.stderr.read()
            for _ in range(2):
                host = subprocess.Popen(ns.exec_argv([sys.executable, "-c", HOST_CLIENT, f"{ns.root_ip}:{port}"]), cwd=REPO,
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
                procs.append(host)
                assert host.stdout.readline().strip() == "ready"
            got: list[int] = []
            stop = threading.Event()
            with zenoh.open(zenoh_config(loopback(port))) as pub_s, zenoh.open(zenoh_config(loopback(port))) as sub_s:
                sub = sub_s.declare_subscriber("cut/busy", lambda sample: got.append(time.monotonic_ns()))
                pub = pub_s.declare_publisher("cut/busy", congestion_control=zenoh.CongestionControl.DROP)

                def publish() -> None:  # fills the host's socket buffers once it is cut off
                    while not stop.is_set():
                        pub.put(b"x" * 20000)
                        time.sleep(0.005)

                t = threading.Thread(target=publish, daemon=True)
                t.start()
                try:
                    deadline = time.monotonic() + 10
                    while not got and time.monotonic() < deadline:
                        time.sleep(0.01)
                    assert got, "nothing forwarded before the cut"
                    assert len(_rx_threads(router.pid)) >= ROUTER_RX_WORKERS  # (zenoh may add one when it hands a worker over)
                    before = time.time_ns()
                    stamp = ns.cut()
                    assert before <= stamp <= time.time_ns()  # the cut's own instant
                    link = subprocess.run(["ip", "-n", ns.name, "-br", "link", "show", ns.host_if], capture_output=True, text=True).stdout
                    assert link.split()[1] in ("DOWN", "LOWERLAYERDOWN"), link
                    deadline = time.monotonic() + 8  # the host's leases (1 s) expire, the links close
                    while _threads_in_close(router.pid) < 2 and time.monotonic() < deadline:
                        time.sleep(0.005)
                    assert _threads_in_close(router.pid) >= 2, "the host's links never blocked in close(2): nothing exercised"
                    since = time.monotonic_ns()
                    deadline = time.monotonic() + 5
                    while not any(g > since for g in got) and time.monotonic() < deadline:
                        time.sleep(0.005)
                    still_closing = _threads_in_close(router.pid)
                    assert any(g > since for g in got), "the router forwarded nothing while the cut host's links closed"
                    assert still_closing >= 2  # it was forwarded while both closes still blocked (10 s linger)
                finally:
                    stop.set()
                    t.join()
                    sub.undeclare()
        finally:
            ns.restore()
            for p in procs:
                p.kill()
                p.communicate(timeout=10)
