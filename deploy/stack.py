"""``plcsafe up | down | ps | logs``: run a stack's services on this host as supervised processes.

``up`` starts the host's services in dependency order, each once its dependencies are ready,
waits for each one's ready condition (its liveliness token, seen through a Zenoh client
session on the stack's router, or a TCP port that accepts connections) within a deadline,
restarts a service that fails (``restart = "on-failure"``) with exponential backoff up to
``max_restarts`` within ``restart_window_s`` and then leaves it down — the arbiter's
watchdogs turn a missing driver or planner into a stop, so down is the safe state. Each
service logs to ``<run-dir>/logs/<service>.log`` (stdout and stderr, appended, with a header
line per start). A log that grows past the stack's ``log_max_mb`` is rotated in place
(copied to ``<service>.log.1``, older ones shifted up to ``log_keep``, then truncated: the
service keeps writing to the same open file, so it is never blocked and needs no signal; a
line written during the copy may be lost). ``<run-dir>/state.json`` and ``<run-dir>/supervisor.pid`` let ``ps`` and
``down`` find the supervisor from another shell.

The supervisor starts services as processes and never imports one. It opens its Zenoh
session only after forking (``--detach``) and only once the router accepts connections.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import IO, Any

from common.errors import ConfigError
from common.tls import CERT_FILE, INSECURE_WARNING
from deploy.stackfile import SUPERVISOR_IDENTITY, ServiceSpec, Stack, decide_restart, load_stack, parse_endpoint

log = logging.getLogger("plcsafe.stack")

STEP_S = 0.05  # supervision loop period
STATE_PERIOD_S = 1.0  # state.json is rewritten at least this often (and on every change)
LOG_CHECK_S = 5.0  # the services' log sizes are checked this often


def rotate_log(path: Path, keep: int) -> None:
    """Rotate a log another process appends to: shift ``path.1..`` up (the oldest beyond keep is
    dropped), copy path to ``path.1``, truncate path. The writer keeps its descriptor (opened
    with O_APPEND, so its next write lands at the new end)."""
    oldest = path.with_name(f"{path.name}.{keep}")
    oldest.unlink(missing_ok=True)
    for i in range(keep - 1, 0, -1):
        older = path.with_name(f"{path.name}.{i}")
        if older.exists():
            older.rename(path.with_name(f"{path.name}.{i + 1}"))
    shutil.copyfile(path, path.with_name(f"{path.name}.1"))
    os.truncate(path, 0)


def _iso(t: float) -> str:
    return datetime.fromtimestamp(t, timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


# --------------------------------------------------------------------------- readiness


def tcp_accepts(endpoint: str, timeout_s: float = 0.2) -> bool:
    """True when a TCP connection to a ``tcp/HOST:PORT`` endpoint succeeds."""
    host, port = parse_endpoint(endpoint)
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


class Readiness:
    """Answers "is this service ready?" for TCP and liveliness targets.

    Liveliness tokens are followed with one liveliness subscriber (history included) on
    ``<prefix>/alive/**``; its callback only records (key, present, monotonic time) under a
    lock. The session is opened lazily, once the router's port accepts connections.
    """

    def __init__(self, router: str, prefix: str, tls_dir: str | None = None):
        self.router, self.prefix, self.tls_dir = router, prefix, tls_dir
        self._lock = threading.Lock()
        self._tokens: dict[str, tuple[bool, float]] = {}
        self._session: Any = None
        self._sub: Any = None
        self._next_try = 0.0
        self._tcp_cache: dict[str, tuple[float, bool]] = {}

    def _on_token(self, sample: Any) -> None:
        import zenoh

        with self._lock:
            self._tokens[str(sample.key_expr)] = (sample.kind == zenoh.SampleKind.PUT, time.monotonic())

    def _ensure_session(self) -> bool:
        if self._session is not None:
            return True
        now = time.monotonic()
        if now < self._next_try:
            return False
        self._next_try = now + 1.0
        if not tcp_accepts(self.router):
            return False
        import zenoh

        from common.bus import ZenohOptions, zenoh_config

        try:
            session = zenoh.open(zenoh_config(ZenohOptions(mode="client", connect=(self.router,), no_multicast_scouting=True, tls_dir=self.tls_dir)))
        except Exception as exc:  # the router went away between the TCP probe and the open
            log.warning("readiness session to %s failed: %s (retrying)", self.router, exc)
            return False
        self._sub = session.liveliness().declare_subscriber(f"{self.prefix}/alive/**", self._on_token, history=True)
        self._session = session
        log.info("readiness: watching liveliness under %s/alive via %s", self.prefix, self.router)
        return True

    def tcp(self, endpoint: str, *, max_age_s: float = 0.0) -> bool:
        now = time.monotonic()
        cached = self._tcp_cache.get(endpoint)
        if cached and now - cached[0] < max_age_s:
            return cached[1]
        ok = tcp_accepts(endpoint)
        self._tcp_cache[endpoint] = (now, ok)
        return ok

    def alive(self, key: str, since_mono: float | None = None) -> bool:
        """A token matching key (wildcards allowed) is present and appeared after since_mono."""
        if not self._ensure_session():
            return False
        import zenoh

        pattern = zenoh.KeyExpr(key)
        with self._lock:
            items = list(self._tokens.items())
        for k, (present, t) in items:
            if present and (since_mono is None or t >= since_mono) and pattern.intersects(zenoh.KeyExpr(k)):
                return True
        return False

    def check(self, target: tuple[str, str] | None, since_mono: float | None = None, *, max_age_s: float = 0.0) -> bool:
        if target is None:
            return True
        kind, what = target
        return self.tcp(what, max_age_s=max_age_s) if kind == "tcp" else self.alive(what, since_mono)

    def close(self) -> None:
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:
                pass
            self._sub = None
        if self._session is not None:
            self._session.close()
            self._session = None


# --------------------------------------------------------------------------- supervisor


@dataclass
class Child:
    """The runtime state of one supervised service."""

    spec: ServiceSpec
    argv: list[str]
    env: dict[str, str]
    log_path: Path
    target: tuple[str, str] | None
    status: str = "waiting"  # waiting starting running backoff stopping failed exited stopped
    proc: subprocess.Popen | None = None
    log_file: IO[bytes] | None = None
    starts: int = 0
    restarts: int = 0
    restart_times: list[float] = field(default_factory=list)
    started_at: float | None = None  # wall clock
    started_mono: float = 0.0
    ready: bool = False
    ready_at: float | None = None
    exit_code: int | None = None
    next_start: float = 0.0
    ready_deadline: float = 0.0
    stop_deadline: float = 0.0
    stop_reason: str | None = None
    note: str = ""

    @property
    def name(self) -> str:
        return self.spec.name

    def state(self) -> dict[str, Any]:
        return {
            "host": self.spec.host,
            "pid": self.proc.pid if self.proc is not None and self.proc.returncode is None else None,
            "status": self.status,
            "ready": self.ready,
            "restarts": self.restarts,
            "started_at": _iso(self.started_at) if self.started_at else None,
            "started_at_s": self.started_at,
            "ready_at_s": self.ready_at,
            "exit_code": self.exit_code,
            "note": self.note,
            "argv": self.argv,
            "log": str(self.log_path),
        }


class Supervisor:
    """Starts, watches, restarts and stops the services of one host of a stack."""

    def __init__(self, stack: Stack, host: str, run_dir: Path, *, cwd: Path | None = None):
        self.stack, self.host = stack, host
        self.run_dir = run_dir.resolve()
        self.cwd = (cwd or Path.cwd()).resolve()
        self.logs_dir = self.run_dir / "logs"
        self.state_path = self.run_dir / "state.json"
        # one watcher per router this host's services use (each host's own, or the central one)
        self._readiness: dict[str, Readiness] = {}
        base_env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.children: list[Child] = [
            Child(s, stack.argv(s), {**base_env, **stack.environment(s)}, self.logs_dir / f"{s.name}.log", stack.ready_target(s))
            for s in stack.on_host(host)
        ]
        self._by_name = {c.name: c for c in self.children}
        self._dirty = True
        self._last_state = 0.0
        self._next_log_check = 0.0
        self.started_at = time.time()

    # ------------------------------------------------------------------ loop

    def run(self, stop: threading.Event, kill_now: threading.Event | None = None) -> None:
        """Supervise until stop is set, then stop every service in reverse dependency order
        (kill_now set: SIGKILL what is left at once)."""
        self.logs_dir.mkdir(parents=True, exist_ok=True)
        log.info("stack %s (%s), host %s: %s", self.stack.name, self.stack.path, self.host, ", ".join(c.name for c in self.children) or "no services")
        if not self.stack.tls:
            log.warning(INSECURE_WARNING)
        self.write_state(force=True)
        try:
            while not stop.is_set():
                self.step()
                self.write_state()
                stop.wait(STEP_S)
        finally:
            self.stop_all(kill_now)
            self.write_state(force=True)
            self.close()

    def step(self) -> None:
        """One pass over every service: reap, start, check readiness, escalate stops (and, every
        LOG_CHECK_S, rotate the logs grown past the stack's limit)."""
        now = time.monotonic()
        if now >= self._next_log_check:
            self._next_log_check = now + LOG_CHECK_S
            self.rotate_logs()
        for c in self.children:
            if c.proc is not None and c.proc.poll() is not None:
                self._on_exit(c, now)
            if c.status == "stopping" and c.proc is not None and now >= c.stop_deadline:
                log.warning("%s: still running %.1f s after SIGTERM: SIGKILL", c.name, c.spec.stop_timeout_s)
                self._signal(c, signal.SIGKILL)
                c.stop_deadline = now + 3600
            if c.status in ("waiting", "backoff") and now >= c.next_start:
                missing = self._missing_deps(c)
                if not missing:
                    self._start(c, now)
                else:
                    self._set(c, "waiting", f"waiting for {', '.join(missing)}")
            if c.status == "starting":
                if self.readiness(c.spec.host).check(c.target, c.started_mono):
                    c.ready, c.ready_at = True, time.time()
                    self._set(c, "running", "")
                    log.info("%s: ready after %.2f s (pid %d)", c.name, c.ready_at - (c.started_at or c.ready_at), c.proc.pid if c.proc else -1)
                elif now >= c.ready_deadline:
                    msg = f"not ready within ready_timeout_s = {c.spec.ready_timeout_s:g} s ({c.target[1] if c.target else ''})"
                    log.error("%s: %s: stopping it (counts as a failure)", c.name, msg)
                    self._log_line(c, msg)
                    self._terminate(c, "ready-timeout")
            elif c.status == "running" and c.target is not None:
                ready = self.readiness(c.spec.host).check(c.target, c.started_mono, max_age_s=1.0)
                if ready != c.ready:
                    c.ready = ready
                    self._dirty = True
                    (log.info if ready else log.warning)("%s: %s", c.name, "ready again" if ready else f"lost its ready signal ({c.target[1]})")

    def readiness(self, host: str) -> Readiness:
        """The readiness watcher on the router the clients of host use."""
        router = self.stack.router_of(host)
        r = self._readiness.get(router)
        if r is None:
            tls_dir = self.stack.identity_dir(SUPERVISOR_IDENTITY) if self.stack.tls else None
            r = self._readiness[router] = Readiness(router, self.stack.prefix, tls_dir)
        return r

    def close(self) -> None:
        """Close the readiness sessions."""
        for r in self._readiness.values():
            r.close()
        self._readiness.clear()

    def _missing_deps(self, c: Child) -> list[str]:
        """The dependencies of c that are not ready (a service of another host is ready when
        its signal is seen from here)."""
        missing = []
        for dep in c.spec.depends_on:
            local = self._by_name.get(dep)
            if local is not None:
                if not (local.status == "running" and local.ready):
                    missing.append(dep)
            elif not self.readiness(c.spec.host).check(self.stack.ready_target(self.stack.service(dep)), max_age_s=1.0):
                missing.append(dep)
        return missing

    def _set(self, c: Child, status: str, note: str) -> None:
        if c.status != status or c.note != note:
            c.status, c.note = status, note
            self._dirty = True

    def rotate_logs(self) -> None:
        """Rotate every service log (and the detached supervisor's own) larger than the stack's
        ``log_max_bytes``."""
        for c, path in [(c, c.log_path) for c in self.children] + [(None, self.logs_dir / "supervisor.log")]:
            try:
                size = path.stat().st_size
            except OSError:
                continue
            if size <= self.stack.log_max_bytes:
                continue
            try:
                rotate_log(path, self.stack.log_keep)
            except OSError as exc:
                log.warning("cannot rotate the log %s: %s", path, exc)
                continue
            if c is not None:
                self._log_line(c, f"log rotated at {size} bytes (previous: {path.name}.1)")
            log.info("log %s rotated at %d bytes", path.name, size)

    def _log_line(self, c: Child, text: str) -> None:
        line = f"==== {_iso(time.time())} plcsafe up: {text}\n".encode()
        try:
            if c.log_file is not None and not c.log_file.closed:
                c.log_file.write(line)
                c.log_file.flush()
            else:
                with open(c.log_path, "ab") as f:
                    f.write(line)
        except OSError as exc:
            log.warning("%s: cannot write its log %s: %s", c.name, c.log_path, exc)

    def _start(self, c: Child, now: float) -> None:
        if c.starts > 0:
            c.restarts += 1
            c.restart_times = [t for t in c.restart_times if now - t < c.spec.restart_window_s] + [now]
        c.starts += 1
        c.ready, c.exit_code, c.stop_reason = False, None, None
        c.log_file = open(c.log_path, "ab")
        what = f"start {c.starts} of {c.name}" + (f" (restart {c.restarts})" if c.restarts else "")
        self._log_line(c, f"{what}: {shlex.join(c.argv)}")
        try:
            c.proc = subprocess.Popen(c.argv, stdin=subprocess.DEVNULL, stdout=c.log_file, stderr=subprocess.STDOUT,
                                      cwd=self.cwd, env=c.env, start_new_session=True)
        except OSError as exc:
            log.error("%s: cannot start %s: %s", c.name, c.argv[0], exc)
            self._log_line(c, f"cannot start: {exc}")
            c.log_file.close()
            c.proc = None
            self._after_exit(c, 127, now, failed=True)
            return
        c.started_at, c.started_mono = time.time(), now
        c.ready_deadline = now + c.spec.ready_timeout_s
        log.info("%s: %s, pid %d", c.name, what, c.proc.pid)
        self._set(c, "starting", "")

    def _signal(self, c: Child, sig: int) -> None:
        if c.proc is None or c.proc.returncode is not None:
            return
        try:
            os.killpg(c.proc.pid, sig)  # its own session: the service and anything it spawned
        except ProcessLookupError:
            pass

    def _terminate(self, c: Child, reason: str) -> None:
        c.stop_reason = reason
        c.stop_deadline = time.monotonic() + c.spec.stop_timeout_s
        self._signal(c, signal.SIGTERM)
        self._set(c, "stopping", reason)

    def _on_exit(self, c: Child, now: float) -> None:
        assert c.proc is not None
        code = c.proc.returncode
        self._log_line(c, f"{c.name} exited with {_describe(code)}")
        if c.log_file is not None:
            c.log_file.close()
        c.log_file = None
        c.proc = None
        c.ready = False
        if c.stop_reason == "down":
            c.exit_code = code
            self._set(c, "stopped", "")
            return
        self._after_exit(c, code, now, failed=c.stop_reason == "ready-timeout")

    def _after_exit(self, c: Child, code: int, now: float, *, failed: bool) -> None:
        c.exit_code = code
        d = decide_restart(c.spec, code, failed, c.restart_times, now)
        if d.restart:
            log.warning("%s: %s; %s", c.name, _describe(code), d.reason)
            c.next_start = now + d.delay_s
            self._set(c, "backoff", d.reason)
        else:
            terminal = "failed" if (failed or code != 0) else "exited"
            (log.error if terminal == "failed" else log.info)("%s: %s; %s", c.name, _describe(code), d.reason)
            self._log_line(c, d.reason)
            self._set(c, terminal, d.reason)

    # ------------------------------------------------------------------ stop

    def stop_all(self, kill_now: threading.Event | None = None) -> None:
        """SIGTERM each service, dependents first; SIGKILL one that outlives its stop_timeout_s."""
        for c in reversed(self.children):
            if c.proc is None or c.proc.poll() is not None:
                if c.proc is not None:
                    self._on_exit(c, time.monotonic())
                if c.status not in ("failed", "exited"):
                    self._set(c, "stopped", "")
                continue
            log.info("%s: stopping (pid %d)", c.name, c.proc.pid)
            self._terminate(c, "down")
            self.write_state(force=True)
            deadline = time.monotonic() + c.spec.stop_timeout_s
            while c.proc.poll() is None and time.monotonic() < deadline and not (kill_now and kill_now.is_set()):
                time.sleep(0.02)
            if c.proc.poll() is None:
                log.warning("%s: still running after %.1f s: SIGKILL", c.name, c.spec.stop_timeout_s)
                self._signal(c, signal.SIGKILL)
                c.proc.wait()
            self._on_exit(c, time.monotonic())
            self.write_state(force=True)

    # ------------------------------------------------------------------ state

    def write_state(self, force: bool = False) -> None:
        now = time.monotonic()
        if not (force or self._dirty or now - self._last_state >= STATE_PERIOD_S):
            return
        doc = {
            "stack": self.stack.name,
            "stack_file": str(self.stack.path),
            "host": self.host,
            "router": self.stack.router,
            "supervisor_pid": os.getpid(),
            "started_at": _iso(self.started_at),
            "updated_at": _iso(time.time()),
            "services": {c.name: c.state() for c in self.children},
        }
        tmp = self.state_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(doc, indent=1))
        os.replace(tmp, self.state_path)
        self._dirty, self._last_state = False, now


def _describe(code: int | None) -> str:
    if code is None:
        return "no exit code"
    if code < 0:
        try:
            return f"signal {signal.Signals(-code).name}"
        except ValueError:
            return f"signal {-code}"
    return f"exit code {code}"


# --------------------------------------------------------------------------- processes


def _proc_stat(pid: int) -> list[str] | None:
    """The fields of /proc/<pid>/stat after the command name (None: no such process)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()


def pid_alive(pid: int) -> bool:
    """A running (not zombie) process with this pid exists."""
    fields = _proc_stat(pid)
    return fields is not None and fields[0] not in ("Z", "X")


def _start_ticks(pid: int) -> int | None:
    """When the process started (clock ticks since boot): with the pid, its identity."""
    fields = _proc_stat(pid)
    return int(fields[19]) if fields is not None else None


def _cmdline(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")[:-1]
    except OSError:
        return []


def supervisor_pid(run_dir: Path) -> int | None:
    """The pid of the live supervisor of run_dir, or None. The pid file holds the pid and the
    process's start time, so a stale file whose pid was reused is recognised as stale."""
    try:
        pid_text, ticks_text = (run_dir / "supervisor.pid").read_text().split()[:2]
        pid, ticks = int(pid_text), int(ticks_text)
    except (OSError, ValueError):
        return None
    return pid if pid_alive(pid) and _start_ticks(pid) == ticks else None


def read_state(run_dir: Path) -> dict[str, Any] | None:
    try:
        return json.loads((run_dir / "state.json").read_text())
    except (OSError, ValueError):
        return None


# --------------------------------------------------------------------------- commands


def _default_host(stack: Stack) -> str:
    name = socket.gethostname().split(".")[0]
    if name in stack.hosts:
        return name
    raise ConfigError(stack.path, "--host", f"<unset> (this machine is {name!r})",
                      f"--host one of {sorted(stack.hosts)}, or --host all to run every service here (simulation)")


def check_identities(stack: Stack, services: tuple[ServiceSpec, ...]) -> None:
    """In a TLS stack, every identity this host's services and its supervisor need must be
    issued into the stack's tls_dir: a ConfigError saying how, before anything starts."""
    if not stack.tls:
        return
    needed = [SUPERVISOR_IDENTITY] + [s.identity for s in services if s.identity]
    missing = [cn for cn in needed if not (Path(stack.identity_dir(cn)) / CERT_FILE).is_file()]
    if missing:
        sim = " --simulation" if any(s.simulation_only and s.identity in missing for s in services) else ""
        raise ConfigError(stack.path, "stack.tls_dir", stack.tls_dir,
                          f"the identities {', '.join(missing)} (the router is {stack.router}: TLS with client certificates). "
                          f"Issue them with 'plcsafe certs init --dir {stack.tls_dir} --stack {stack.path}{sim}' (a new CA) or "
                          f"'plcsafe certs issue --dir {stack.tls_dir} --stack {stack.path}{sim}' (the CA exists), or run without TLS for development: plcsafe up --insecure")


def _print_plan(stack: Stack, host: str) -> None:
    tls = f"TLS, identities in {stack.tls_dir}" if stack.tls else "NO TLS"
    print(f"stack {stack.name} ({stack.path}), host {host}, router {stack.router} ({tls}), key prefix {stack.prefix}")
    for s in stack.on_host(host):
        target = stack.ready_target(s)
        ready = f"{target[0]} {target[1]}" if target else "none"
        deps = ", ".join(s.depends_on) or "-"
        print(f"\n{s.name}  (host {s.host}; after: {deps}; ready: {ready}; restart {s.restart}, max {s.max_restarts} in {s.restart_window_s:g} s)")
        print("  " + shlex.join(stack.argv(s)))
        for k, v in stack.environment(s).items():
            print(f"  env {k}={v}")


def up_main(argv: list[str]) -> int:
    """``plcsafe up [STACK] [--host H|all]``: start and supervise a host's services."""
    ap = argparse.ArgumentParser(prog="plcsafe up", description="Start a stack's services on this host as supervised processes.")
    ap.add_argument("stack", nargs="?", default="testbed", help="stack file, or a name in deploy/stacks (default: testbed)")
    ap.add_argument("--host", default=None, help="which host's services to run ('all': every service; default: this machine's hostname)")
    ap.add_argument("--run-dir", default="run", type=Path, help="state, pid file and logs (default: run)")
    ap.add_argument("--router", default=None, metavar="ENDPOINT", help="override the stack's router endpoint")
    ap.add_argument("--tls-dir", default=None, metavar="DIR", help="the identity directories (plcsafe certs; default: the stack's tls_dir)")
    ap.add_argument("--insecure", action="store_true", help="development only: plain TCP, no certificates, no access control")
    ap.add_argument("--detach", action="store_true", help="run the supervisor in the background; return once every service is ready")
    ap.add_argument("--wait-timeout", type=float, default=None, metavar="S", help="--detach: how long to wait for readiness (default: the sum of the ready timeouts)")
    ap.add_argument("--dry-run", action="store_true", help="print what would run, start nothing")
    ap.add_argument("--record", default=None, metavar="FILE", help="also run a recorder of the whole cell to this MCAP file (docs/recording.md)")
    ap.add_argument("--record-incidents", default=None, metavar="DIR", help="also run a recorder writing one MCAP file per incident into DIR")
    ap.add_argument("--log-level", default="INFO")
    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s plcsafe up: %(message)s")
    try:
        stack = load_stack(args.stack)
        if args.insecure:
            stack = stack.insecure()
        if args.router:
            stack = stack.with_router(args.router)
        stack = stack.with_tls_dir(Path(args.tls_dir or stack.tls_dir).resolve())
        host = args.host or _default_host(stack)
        if args.record or args.record_incidents:
            stack = stack.with_recorder(host, out=args.record, incidents=args.record_incidents)
        services = stack.on_host(host)
        if not args.dry_run:
            check_identities(stack, services)
    except ConfigError as exc:
        print(f"plcsafe up: {exc}", file=sys.stderr)
        return 2
    if not stack.tls:
        print(f"plcsafe up: WARNING: {INSECURE_WARNING}", file=sys.stderr)
    if args.dry_run:
        _print_plan(stack, host)
        return 0
    run_dir: Path = args.run_dir.resolve()
    running = supervisor_pid(run_dir)
    if running is not None:
        print(f"plcsafe up: a supervisor (pid {running}) already runs in {run_dir}; 'plcsafe down --run-dir {args.run_dir}' first", file=sys.stderr)
        return 1
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    for stale in ("supervisor.pid", "state.json"):
        (run_dir / stale).unlink(missing_ok=True)
    if args.detach:
        wait_s = args.wait_timeout if args.wait_timeout is not None else sum(s.ready_timeout_s for s in services) + 5
        if not _daemonize(run_dir):
            return _wait_ready(run_dir, [s.name for s in services], wait_s)
    return _serve(stack, host, run_dir, detached=args.detach)


def _serve(stack: Stack, host: str, run_dir: Path, *, detached: bool) -> int:
    """Run the supervisor in this process until SIGTERM/SIGINT."""
    stop, kill_now = threading.Event(), threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        if stop.is_set():
            log.warning("second %s: killing every service now", signal.Signals(signum).name)
            kill_now.set()
        else:
            log.info("%s: stopping the stack", signal.Signals(signum).name)
            stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, on_signal)
    pid_file = run_dir / "supervisor.pid"
    pid_file.write_text(f"{os.getpid()} {_start_ticks(os.getpid())}\n")
    try:
        Supervisor(stack, host, run_dir).run(stop, kill_now)
    finally:
        pid_file.unlink(missing_ok=True)
    log.info("stack %s stopped", stack.name)
    if detached:
        logging.shutdown()
        os._exit(0)  # never return into the caller's frames from a forked daemon
    return 0


def _daemonize(run_dir: Path) -> bool:
    """Double fork. Returns False in the original process, True in the daemon (whose stdout
    and stderr go to <run-dir>/logs/supervisor.log). No Zenoh session exists yet."""
    pid = os.fork()
    if pid > 0:
        os.waitpid(pid, 0)
        return False
    os.setsid()
    if os.fork() > 0:
        os._exit(0)
    devnull = os.open(os.devnull, os.O_RDONLY)
    out = os.open(run_dir / "logs" / "supervisor.log", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(devnull, 0)
    os.dup2(out, 1)
    os.dup2(out, 2)
    os.close(devnull)
    os.close(out)
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    logging.basicConfig(level=root.level or logging.INFO, format="%(asctime)s %(levelname)s plcsafe up: %(message)s", stream=sys.stderr, force=True)
    return True


def _wait_ready(run_dir: Path, names: list[str], timeout_s: float) -> int:
    """In the process that detached: wait until every service is ready, or one failed."""
    start = time.monotonic()
    seen = False
    while time.monotonic() < start + timeout_s:
        pid = supervisor_pid(run_dir)
        state = read_state(run_dir)
        seen = seen or pid is not None
        if pid is None and (seen or time.monotonic() > start + 10.0):
            print(f"plcsafe up: the supervisor exited; see {run_dir / 'logs' / 'supervisor.log'}", file=sys.stderr)
            return 1
        if state is not None and pid is not None:
            svcs = state["services"]
            if any(svcs[n]["status"] == "failed" for n in names):
                _print_table(state, True)
                print(f"plcsafe up: a service failed; see plcsafe logs SERVICE --run-dir {run_dir}", file=sys.stderr)
                return 1
            if all(svcs[n]["ready"] or svcs[n]["status"] == "exited" for n in names):
                _print_table(state, True)
                return 0
        time.sleep(0.1)
    state = read_state(run_dir)
    if state is not None:
        _print_table(state, supervisor_pid(run_dir) is not None)
    print(f"plcsafe up: not every service was ready within {timeout_s:g} s (the supervisor keeps trying; 'plcsafe ps')", file=sys.stderr)
    return 1


def down_main(argv: list[str]) -> int:
    """``plcsafe down``: stop the supervisor of a run directory and every service it runs."""
    ap = argparse.ArgumentParser(prog="plcsafe down", description="Stop the services started by 'plcsafe up'.")
    ap.add_argument("--run-dir", default="run", type=Path)
    ap.add_argument("--timeout", type=float, default=None, metavar="S", help="how long to wait (default: the sum of the stop timeouts + 10 s)")
    args = ap.parse_args(argv)
    run_dir: Path = args.run_dir.resolve()
    state = read_state(run_dir)
    pid = supervisor_pid(run_dir)
    if pid is None:
        left = _reap_orphans(state)
        (run_dir / "supervisor.pid").unlink(missing_ok=True)
        print(f"plcsafe down: no supervisor running in {run_dir}" + (f"; stopped {left} leftover service process(es)" if left else ""))
        return 0
    timeout_s = args.timeout
    if timeout_s is None:
        timeout_s = 10.0 + sum(5.0 for _ in (state or {}).get("services", {}))
    os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    while pid_alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    if pid_alive(pid):
        print(f"plcsafe down: supervisor {pid} still running after {timeout_s:g} s: killing it and its services", file=sys.stderr)
        os.kill(pid, signal.SIGKILL)
        _reap_orphans(read_state(run_dir))
        return 1
    print(f"plcsafe down: stopped {(state or {}).get('stack', 'the stack')} (supervisor {pid})")
    return 0


def _reap_orphans(state: dict[str, Any] | None) -> int:
    """SIGTERM (then SIGKILL) service processes a dead supervisor left behind; only pids whose
    command line is still the recorded one (a reused pid is left alone)."""
    victims = []
    for svc in (state or {}).get("services", {}).values():
        pid = svc.get("pid")
        if pid and pid_alive(pid) and _cmdline(pid) == svc.get("argv"):
            victims.append(pid)
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in victims:
            if pid_alive(pid):
                try:
                    os.killpg(pid, sig)
                except (ProcessLookupError, PermissionError):
                    pass
        deadline = time.monotonic() + 5.0
        while any(pid_alive(p) for p in victims) and time.monotonic() < deadline:
            time.sleep(0.05)
    return len(victims)


def _uptime(svc: dict[str, Any]) -> str:
    t = svc.get("started_at_s")
    if not t or svc.get("status") not in ("starting", "running", "stopping"):
        return "-"
    s = int(time.time() - t)
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def _print_table(state: dict[str, Any], alive: bool) -> None:
    from rich.console import Console
    from rich.table import Table

    title = f"stack {state['stack']} - host {state['host']} - supervisor {state['supervisor_pid']}" + ("" if alive else " (not running)")
    table = Table(title=title)
    for col in ("service", "host", "pid", "status", "restarts", "ready", "uptime", "note"):
        table.add_column(col)
    colour = {"running": "green", "starting": "yellow", "backoff": "yellow", "stopping": "yellow", "failed": "red"}
    for name, svc in state["services"].items():
        st = svc["status"]
        table.add_row(name, svc["host"], str(svc["pid"] or "-"), f"[{colour.get(st, 'white')}]{st}[/]", str(svc["restarts"]),
                      "yes" if svc["ready"] else "no", _uptime(svc), svc.get("note", ""))
    Console(width=160).print(table)


def ps_main(argv: list[str]) -> int:
    """``plcsafe ps``: the services of a run directory, from its state.json."""
    ap = argparse.ArgumentParser(prog="plcsafe ps", description="List the services started by 'plcsafe up'.")
    ap.add_argument("--run-dir", default="run", type=Path)
    ap.add_argument("--json", action="store_true", help="print state.json as is")
    args = ap.parse_args(argv)
    run_dir: Path = args.run_dir.resolve()
    state = read_state(run_dir)
    if state is None:
        print(f"plcsafe ps: nothing started in {run_dir} (no state.json)", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(state, indent=1))
        return 0
    _print_table(state, supervisor_pid(run_dir) is not None)
    return 0


def logs_main(argv: list[str]) -> int:
    """``plcsafe logs SERVICE [-f] [-n N]``: print (and follow) a service's log."""
    ap = argparse.ArgumentParser(prog="plcsafe logs", description="Print a service's log (run/logs/<service>.log).")
    ap.add_argument("service", help="service name (or 'supervisor' for a detached supervisor's own log)")
    ap.add_argument("-n", "--lines", type=int, default=50, help="how many of the last lines (default 50; 0: all)")
    ap.add_argument("-f", "--follow", action="store_true", help="keep printing what is appended (Ctrl-C to stop)")
    ap.add_argument("--run-dir", default="run", type=Path)
    args = ap.parse_args(argv)
    logs_dir = args.run_dir.resolve() / "logs"
    path = logs_dir / f"{args.service}.log"
    if not path.exists():
        have = sorted(p.stem for p in logs_dir.glob("*.log"))
        print(f"plcsafe logs: no log for {args.service!r} in {logs_dir}; logs exist for: {', '.join(have) or 'none'}", file=sys.stderr)
        return 1
    with open(path, "rb") as f:
        lines = f.read().splitlines(keepends=True)
        out = sys.stdout.buffer
        out.writelines(lines[-args.lines:] if args.lines > 0 else lines)
        out.flush()
        if not args.follow:
            return 0
        try:
            while True:
                chunk = f.read()
                if chunk:
                    out.write(chunk)
                    out.flush()
                elif path.stat().st_size < f.tell():
                    f.seek(0)  # truncated or replaced
                else:
                    time.sleep(0.2)
        except KeyboardInterrupt:
            return 0
