"""The cell under test: the simulated testbed with every service a process, as deployed (mTLS
and the router's access control), plus what the faults need around it.

- workstation A's sensor (plc-blue), the router, the arbiter and the simulator run under the
  stack supervisor (``deploy.stack.Supervisor``, as ``plcsafe up`` runs them: a killed service
  is restarted); the router also listens on the root end of the veth pair;
- workstation B's sensor host (planner and driver of plc-red) runs inside a network namespace
  (``netns.HostNamespace``) and connects to the router over the veth pair, with a test clock
  offset file of its own (``common.bus.TEST_CLOCK_ENV``);
- the arbiter's incident log sits on a 1 MiB tmpfs, so that the disk can be filled;
- a monitoring session (an observer identity) records every robot status, permit and incident.

``FaultCell`` is a context manager: on exit (a failure, an interrupt, SIGTERM) it stops every
process it started, deletes the namespace and unmounts the tmpfs.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import tomlkit

from common.bus import TEST_CLOCK_ENV, ZenohOptions, free_loopback_port, zenoh_config
from common.config import load_cell
from common.messages import Incident, Permit, RobotStatus, decode
from deploy.demo import ONE_MACHINE_SAFETY, REALTIME, REPO, demo_stack_text, derive_cell, realtime_cpus
from lab.faults.netns import HostNamespace
from lab.faults.rows import PermitSeen, Status

TESTBED = REPO / "deploy" / "cells" / "testbed.toml"
SCENARIO = REPO / "deploy" / "scenarios" / "empty.toml"
SUPERVISED_SENSOR, NETNS_SENSOR = "plc-blue", "plc-red"
TMPFS_BYTES = 1 << 20


def manual_cell(src: Path, out_dir: Path, robots: tuple[str, ...]) -> Path:
    """A copy of a cell file whose ``robots`` resume only on an operator's reset (``resume =
    "manual"``, the per-robot override of [safety] resume)."""
    doc = tomlkit.parse(src.read_text())
    missing = set(robots) - {str(r["id"]) for r in doc["robots"]}
    if missing:
        raise ValueError(f"{src}: no robot {sorted(missing)} to put under manual reset")
    for r in doc["robots"]:
        if str(r["id"]) in robots:
            r["resume"] = "manual"
    path = out_dir / f"{src.stem}-manual.toml"
    path.write_text(tomlkit.dumps(doc))
    return path


def _sh(*argv: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(list(argv), capture_output=True, text=True, check=check, timeout=20)


class Monitor:
    """One client session recording statuses, permits and incidents (callbacks only append)."""

    def __init__(self, opts: ZenohOptions, prefix: str):
        import zenoh

        self.prefix = prefix
        self.raw: list[tuple[str, int, bytes]] = []
        self.session = zenoh.open(zenoh_config(opts))
        self._subs = [self.session.declare_subscriber(f"{prefix}/{k}", self._on) for k in ("robot/*/status", "robot/*/permit", "arbiter/incident")]
        self._decoded = 0
        self.statuses: list[Status] = []
        self.permits: list[PermitSeen] = []
        self.incidents: dict[str, int] = {}  # id -> robot_stopped_ns
        self.incident_seen_ns: dict[str, int] = {}
        self.forged_permits_seen = 0
        self.last_status: dict[str, tuple[str, int]] = {}  # robot -> (mode, arrival ns)

    def _on(self, sample: Any) -> None:
        self.raw.append((str(sample.key_expr), time.time_ns(), sample.payload.to_bytes()))

    def update(self) -> None:
        """Decode what arrived since the last call."""
        from lab.faults.tools import FORGED_REASON

        n = len(self.raw)
        for key, recv, payload in self.raw[self._decoded:n]:
            try:
                msg = decode(payload)
            except Exception:
                if key.endswith("/permit"):  # with TLS off a flood's undecodable forgeries arrive too
                    self.forged_permits_seen += 1
                continue
            if isinstance(msg, RobotStatus):
                self.statuses.append(Status(msg.robot, msg.stamp_ns, msg.mode))
                self.last_status[msg.robot] = (msg.mode, recv)
            elif isinstance(msg, Permit):
                if msg.reason == FORGED_REASON:
                    self.forged_permits_seen += 1
                    continue
                self.permits.append(PermitSeen(msg.robot, recv, msg.allowed))
            elif isinstance(msg, Incident):
                self.incidents[msg.incident_id] = max(self.incidents.get(msg.incident_id, 0), msg.robot_stopped_ns)
                self.incident_seen_ns.setdefault(msg.incident_id, recv)
        self._decoded = n

    def moving_now(self, robot: str, fresh_s: float = 0.5) -> bool:
        """The robot's latest status says moving and arrived less than fresh_s ago (a status
        of a simulator that was killed since says nothing about now)."""
        self.update()
        mode, recv = self.last_status.get(robot, ("", 0))
        return mode == "moving" and time.time_ns() - recv < fresh_s * 1e9

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


class FaultCell:
    """The running cell of the fault bench (see the module docstring)."""

    def __init__(self, run_dir: Path, *, cell_budgets: bool = False, subnet: str = "10.231.77.0", decimate: int = 2, realtime: bool = True, router_cfg: tuple[str, ...] = (), host_cfg: tuple[str, ...] = (), tls: bool = True,
                 manual: tuple[str, ...] = ()):
        """``manual``: robots given ``resume = "manual"`` in the cell run (the others keep the testbed's auto)."""
        self.run_dir = run_dir.resolve()
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.cell_path = TESTBED if cell_budgets else derive_cell(TESTBED, self.run_dir, **ONE_MACHINE_SAFETY)
        if manual:
            self.cell_path = manual_cell(self.cell_path, self.run_dir, manual)
        self.cell = load_cell(self.cell_path)
        self.robots = [r.id for r in self.cell.robots]
        self.decimate, self.realtime, self.router_cfg, self.host_cfg, self.tls = decimate, realtime, router_cfg, host_cfg, tls
        # As the demo: the SCHED_FIFO services on every CPU but the lowest, which is left to the
        # simulated robot controllers (nice -10) and the bench's own clients.
        self.rt_cpus = realtime_cpus() if realtime else None
        self.proto = "tls" if tls else "tcp"
        self.observer_tls: str | None = None
        self.operator_tls: str | None = None
        tag = f"pf{os.getpid() % 100000}"
        self.ns = HostNamespace(f"plcsafe-faults-{os.getpid()}", tag, subnet)
        self.port = free_loopback_port()
        self.tmpfs = self.run_dir / "incident-fs"
        self.incident_log = self.tmpfs / "incidents.jsonl"
        self.clock_file = self.run_dir / "clock-offset-ns"
        self.procs: dict[str, subprocess.Popen] = {}  # what this class started itself (the sensor host, tools)
        self.supervisor: Any = None
        self.monitor: Monitor | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._mounted = False

    # ------------------------------------------------------------------ set-up

    def _stack_text(self) -> str:
        text = demo_stack_text(
            cell=str(self.cell_path), router=f"tcp/127.0.0.1:{self.port}", scenario=str(SCENARIO),
            sim_args=["--duration-s", "36000"], planner_args={}, driver_args={SUPERVISED_SENSOR: ["--decimate", str(self.decimate)]},
            arbiter_args=["--incident-log", str(self.incident_log)], sensors=[SUPERVISED_SENSOR], with_reconstructor=False,
            realtime=self.realtime, rt_cpus=self.rt_cpus, tls_dir=str(self.run_dir / "pki") if self.tls else None)
        doc = tomlkit.parse(text)
        for svc in doc["services"]:
            if svc["name"] == "router":  # also on the veth pair, for the sensor host in the namespace
                cmd = list(svc["command"])
                i = cmd.index("{router}")
                extra = [x for c in self.router_cfg for x in ("--cfg", c)]
                svc["command"] = cmd[: i + 1] + ["--listen", f"{self.proto}/{self.ns.root_ip}:{self.port}", *extra] + cmd[i + 1:]
                svc["restart"] = "always"  # "router restart" is a clean exit, then a start
            if svc["name"] == "sim":
                svc["restart"] = "on-failure"  # the robot controllers come back after a kill
        return tomlkit.dumps(doc)

    def __enter__(self) -> "FaultCell":
        try:
            self._start()
        except BaseException:
            self.close()
            raise
        return self

    def _start(self) -> None:
        from deploy.certs import Pki, throwaway_pki
        from deploy.stack import Supervisor
        from deploy.stackfile import load_stack

        why = HostNamespace.available()
        if why:
            raise RuntimeError(f"plcsafe bench faults {why}")
        self.tmpfs.mkdir(exist_ok=True)
        _sh("mount", "-t", "tmpfs", "-o", f"size={TMPFS_BYTES},mode=0755", "tmpfs", str(self.tmpfs))
        self._mounted = True
        self.ns.__enter__()
        (self.run_dir / "stack.toml").write_text(self._stack_text())
        self.stack = load_stack(self.run_dir / "stack.toml")
        pki = None
        if self.tls:
            self.operator_tls = str(throwaway_pki(self.stack, "observer.faults", "operator.faults"))
            pki = Pki(Path(self.stack.tls_dir))
            pki.issue("router", "main", hosts=["127.0.0.1", "localhost", self.ns.root_ip])  # + the veth end
            for role in ("planner", "driver"):
                pki.issue(role, NETNS_SENSOR)
            self.observer_tls = str(pki.identity_dir("observer.faults"))
        self.clock_file.write_text("0")
        self.supervisor = Supervisor(self.stack, "all", self.run_dir / "run", cwd=REPO)
        self._thread = threading.Thread(target=self.supervisor.run, args=(self._stop,), name="supervisor", daemon=True)
        self._thread.start()
        self._wait(lambda: self.child("router").ready, 60, "the router")
        for role, module in (("planner", "services.curtain_planner"), ("driver", "services.plc_driver")):
            argv = [sys.executable, "-m", module, "--cell", str(self.cell_path), "--sensor", NETNS_SENSOR]
            if role == "driver" and self.decimate > 1:
                argv += ["--decimate", str(self.decimate)]
            if self.realtime:
                argv += ["--realtime-priority", str(REALTIME[role])]
            argv += ["--connect", f"{self.proto}/{self.ns.root_ip}:{self.port}", "--no-multicast-scouting", "--cfg", "connect/timeout_ms:-1",
                     *(["--tls", str(pki.identity_dir(f"{role}.{NETNS_SENSOR}"))] if pki else []), *[x for c in self.host_cfg for x in ("--cfg", c)]]
            if self.rt_cpus:
                argv = ["taskset", "-c", self.rt_cpus, *argv]
            self.start_process(f"{role}-{NETNS_SENSOR}", self.ns.exec_argv(argv), env={TEST_CLOCK_ENV: str(self.clock_file)})
        self.monitor = Monitor(self.client_opts(self.observer_tls), self.cell.keys.prefix)
        self._wait(lambda: all(c.ready for c in self.supervisor.children), 180, "every supervised service")
        self._wait(self.host_alive, 90, f"{NETNS_SENSOR}'s planner and driver in the namespace")
        self.wait_moving([r for r in self.robots if self.cell.resume_policy(r) == "auto"], 120)  # a manual robot awaits its first reset

    def client_opts(self, tls_dir: str | None) -> ZenohOptions:
        return ZenohOptions(mode="client", connect=(f"{self.proto}/127.0.0.1:{self.port}",), no_multicast_scouting=True, tls_dir=tls_dir)

    def client_argv(self, tls_dir: str | None) -> list[str]:
        return [*self.client_opts(tls_dir).to_argv(), "--cfg", "connect/timeout_ms:-1"]

    def start_process(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> subprocess.Popen:
        logs = self.run_dir / "logs"
        logs.mkdir(exist_ok=True)
        out = open(logs / f"{name}.log", "ab")
        proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE if name.startswith("tool-") else out, stderr=out,
                                env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}, start_new_session=True)
        out.close()
        self.procs[name] = proc
        return proc

    def stop_process(self, name: str, timeout_s: float = 5.0) -> str:
        """SIGTERM (SIGCONT first, in case it was stopped), SIGKILL after timeout_s; returns its stdout."""
        proc = self.procs.pop(name, None)
        if proc is None:
            return ""
        for sig in (signal.SIGCONT, signal.SIGTERM):
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                pass
        try:
            out, _ = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out, _ = proc.communicate()
        return (out or b"").decode(errors="replace")

    def _wait(self, cond: Any, timeout_s: float, what: str) -> float:
        t0 = time.monotonic()
        while not cond():
            failed = [c.name for c in self.supervisor.children if c.status == "failed"] if self.supervisor else []
            dead = [n for n, p in self.procs.items() if p.poll() is not None and not n.startswith("tool-")]
            if failed or dead or time.monotonic() - t0 > timeout_s:
                raise RuntimeError(f"waiting for {what}: failed {failed + dead}, states "
                                   f"{ {c.name: c.status for c in self.supervisor.children} } (logs in {self.run_dir})")
            time.sleep(0.05)
        return time.monotonic() - t0

    # ------------------------------------------------------------------ handles

    def child(self, name: str) -> Any:
        return next(c for c in self.supervisor.children if c.name == name)

    def pid(self, name: str) -> int:
        """The pid of a service (supervised or started here); RuntimeError when it is not running."""
        if name in self.procs:
            return self.procs[name].pid
        proc = self.child(name).proc
        if proc is None or proc.poll() is not None:
            raise RuntimeError(f"{name} is not running")
        return proc.pid

    def run_queue_wait_s(self, name: str) -> tuple[int, float] | None:
        """(pid, seconds) the service's threads have spent runnable but not running, summed
        (``/proc/PID/task/*/schedstat``, field 2); None when it is not running."""
        try:
            pid = self.pid(name)
            total = 0
            for tid in os.listdir(f"/proc/{pid}/task"):
                try:
                    total += int(open(f"/proc/{pid}/task/{tid}/schedstat").read().split()[1])
                except (OSError, IndexError, ValueError):
                    pass  # a thread that ended meanwhile
            return pid, total / 1e9
        except (RuntimeError, OSError):
            return None

    def signal(self, name: str, sig: int) -> None:
        os.killpg(self.pid(name), sig)  # each runs in its own session: the service and its children

    def host_alive(self) -> bool:
        got = set()
        for reply in self.monitor.session.liveliness().get(f"{self.cell.keys.prefix}/alive/*/{NETNS_SENSOR}", timeout=1.0):
            if reply.ok is not None:
                got.add(str(reply.ok.key_expr).split("/")[-2])
        return {"curtain_planner", "plc_driver"} <= got

    def moving(self, robots: list[str]) -> bool:
        return all(self.monitor.moving_now(r) for r in robots)

    def wait_moving(self, robots: list[str], timeout_s: float) -> bool:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if self.moving(robots):
                return True
            time.sleep(0.05)
        return False

    def sim_log_stops(self, since_ns: int) -> list[Status]:
        """The simulator's own record of its robots' modes (its log lines ``robot R: MODE``), for
        when the bus was down and its statuses reached no one (logging's local time, ms)."""
        out = []
        for t, m in self._sim_log(r"INFO plcsafe\.testbed_sim: robot (\S+): (moving|stopping|stopped)$"):
            if t >= since_ns:
                out.append(Status(m.group(1), t, m.group(2)))
        return out

    def sim_log_refusals(self) -> list[tuple[int, str, str, int]]:
        """The simulator's log lines of refused permits, (ns, robot, reason, refused so far by
        that robot): its verifiers log each reason at most every 5 s, with the robot's total."""
        return [(t, m.group(1), m.group(2), int(m.group(3)))
                for t, m in self._sim_log(r"WARNING \S+: robot (\S+): permit refused \((\w+).*; (\d+) refused so far")]

    def _sim_log(self, pattern: str) -> list[tuple[int, Any]]:
        """(ns, match) of every line of the simulator's log matching pattern after its time
        stamp (logging's local time, ms)."""
        import re
        from datetime import datetime

        out = []
        for path in sorted((self.run_dir / "run" / "logs").glob("sim.log*")):
            for line in path.read_text(errors="replace").splitlines():
                head = re.match(r"(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d),(\d{3}) ", line)
                m = re.match(pattern, line[head.end():]) if head else None
                if m:
                    out.append((int((datetime.strptime(head.group(1), "%Y-%m-%d %H:%M:%S").timestamp() * 1000 + int(head.group(2))) * 1_000_000), m))
        return out

    def set_clock_offset_ms(self, ms: float) -> None:
        tmp = self.clock_file.with_suffix(".tmp")
        tmp.write_text(str(int(ms * 1e6)))
        tmp.replace(self.clock_file)  # atomic: the reader never sees a half-written number

    # ------------------------------------------------------------------ clean-up

    def close(self) -> None:
        for name in list(self.procs):
            try:
                self.stop_process(name)
            except Exception:
                pass
        if self.monitor is not None:
            try:
                self.monitor.close()
            except Exception:
                pass
            self.monitor = None
        if self._thread is not None:
            for c in self.supervisor.children:  # nothing may stay frozen when the supervisor stops it
                if c.proc is not None and c.proc.poll() is None:
                    try:
                        os.killpg(c.proc.pid, signal.SIGCONT)
                    except ProcessLookupError:
                        pass
            self._stop.set()
            self._thread.join(timeout=60)
            self._thread = None
        self.ns.close()
        if self._mounted:
            if self.incident_log.exists():  # kept beside the run: the tmpfs goes with the unmount
                (self.run_dir / "incidents.jsonl").write_bytes(self.incident_log.read_bytes())
            _sh("umount", "-l", str(self.tmpfs), check=False)
            self._mounted = False

    def __exit__(self, *exc: object) -> None:
        self.close()
