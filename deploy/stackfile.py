"""Stack files: which plcsafe services run on which host, and how they are supervised.

A stack file is TOML (``deploy/stacks/<name>.toml``), compose-like::

    [stack]
    name = "testbed"
    cell = "testbed"                    # a cell name (deploy/cells) or a path to a cell file
    router = "tls/127.0.0.1:7447"       # the central router every client connects to (tls/: mTLS + access control)
    tls_dir = "pki"                     # where the identity directories are (plcsafe certs)

    [hosts.pi-blue]
    address = "192.168.10.11"           # informational
    # router = "tcp/192.168.10.11:7447" # optional: this host's own router; its clients use it

    [[services]]
    name = "driver-blue"
    host = "pi-blue"
    command = ["python", "-m", "services.plc_driver", "--cell", "{cell}", "--sensor", "plc-blue"]
    ready = "alive/plc_driver/plc-blue" # liveliness key under the cell prefix, "tcp/HOST:PORT", or "none"
    depends_on = ["router", "planner-blue"]
    identity = "driver.plc-blue"        # its certificate's common name: --tls <tls_dir>/driver.plc-blue

With a ``tls/`` router every service runs with ``--tls <tls_dir>/<identity>`` (TLS with client
certificates, the router enforcing the access control of ``deploy/acl.py``); a ``tcp/`` router,
or ``plcsafe up --insecure``, runs without, which ``plcsafe up`` warns about at start.

This module only reads and checks the file, resolves commands and holds the pure restart
policy; it never starts a process and never imports zenoh or a service (``deploy/stack.py``
supervises). Every error is a ConfigError naming the file, the field and the value.
"""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from common.errors import ConfigError
from common.keys import check_id
from common.tomlfile import config_error, read_toml

STACKS_DIR = Path(__file__).resolve().parent / "stacks"

# The flags appended to every Zenoh client service (zenoh_client = true): attach to the
# host's router only, never discover peers by multicast, and wait for the router rather than
# exit when it is not up yet (connect/timeout_ms = -1: retry until connected) — a sensor Pi
# that boots before the workstation must not crash-loop into its start limit.
CLIENT_FLAGS = ("--connect", "{router}", "--no-multicast-scouting", "--cfg", "connect/timeout_ms:-1")

_PLACEHOLDERS = ("cell", "router", "central_router", "host", "stack", "prefix")
_ENDPOINT = re.compile(r"^(?:tcp|tls)/(?:\[(?P<v6>[0-9A-Fa-f:.]+)\]|(?P<host>[A-Za-z0-9_.-]+)):(?P<port>\d{1,5})$")


class _Strict(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


# The identity of the readiness session of 'plcsafe up' (a subscriber only).
SUPERVISOR_IDENTITY = "observer.supervisor"
_IDENTITY = re.compile(r"^[a-z]+\.[A-Za-z0-9][A-Za-z0-9_.-]*$")


def parse_endpoint(endpoint: str) -> tuple[str, int]:
    """(host, port) of a ``tcp/HOST:PORT`` or ``tls/HOST:PORT`` Zenoh endpoint; ValueError for
    anything else."""
    m = _ENDPOINT.match(endpoint)
    if not m or not 0 < int(m["port"]) < 65536:
        raise ValueError(f"{endpoint!r} is not a tcp/HOST:PORT or tls/HOST:PORT endpoint")
    return (m["v6"] or m["host"], int(m["port"]))


class StackSection(_Strict):
    name: str
    cell: str = Field("testbed", description="cell name (deploy/cells/<name>.toml) or path to a cell file, relative to the stack file")
    router: str = Field("tls/127.0.0.1:7447", description="the central router endpoint every client connects to; tls/: mTLS and access control, tcp/: neither")
    tls_dir: str = Field("pki", description="the directory of the identity directories (plcsafe certs), relative to where plcsafe up runs")
    prefix: Optional[str] = Field(None, description="key prefix; default: the cell file's prefix")
    env: dict[str, str] = Field(default_factory=dict, description="environment of every service")
    log_max_mb: float = Field(64.0, gt=0, le=100_000, description="plcsafe up: a service's log is rotated once it grows past this many MB")
    log_keep: int = Field(3, ge=1, le=100, description="plcsafe up: rotated logs kept per service (<service>.log.1 is the newest)")

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        return check_id("stack", v)

    @field_validator("router")
    @classmethod
    def _router(cls, v: str) -> str:
        parse_endpoint(v)
        return v


class HostSection(_Strict):
    address: str = Field("", description="informational: where the host is reached")
    description: str = ""
    router: Optional[str] = Field(None, description="this host's own router: its clients connect here ({router}); it connects to the central one ({central_router})")

    @field_validator("router")
    @classmethod
    def _router(cls, v: Optional[str]) -> Optional[str]:
        if v is not None:
            parse_endpoint(v)
        return v


class SystemdSection(_Strict):
    """How ``plcsafe deploy systemd`` renders the service (ignored by ``plcsafe up``)."""

    unit: Optional[str] = Field(None, description="unit template and instance, e.g. plcsafe-plc-driver@plc-blue")
    devices: list[str] = Field(default_factory=list, description="DeviceAllow= entries (device node or char-<class>), read-write")
    groups: list[str] = Field(default_factory=list, description="SupplementaryGroups= (e.g. video for the camera)")
    realtime_priority: Optional[int] = Field(None, ge=1, le=99, description="run under SCHED_FIFO at this priority (CPUSchedulingPolicy=fifo); set by systemd, no capability needed")

    @field_validator("unit")
    @classmethod
    def _unit(cls, v: Optional[str]) -> Optional[str]:
        if v is not None and not re.match(r"^plcsafe-[a-z0-9-]+(@[A-Za-z0-9_.-]+)?$", v):
            raise ValueError("a unit name plcsafe-<name> or plcsafe-<name>@<instance>, without .service")
        return v


class ServiceSpec(_Strict):
    name: str
    host: str
    command: list[str] = Field(min_length=1, description="argv; 'python' = this interpreter, 'plcsafe' = python -m plcsafe")
    ready: str = Field("none", description="liveliness key under the cell prefix, tcp/HOST:PORT, or none")
    ready_timeout_s: float = Field(30.0, gt=0, le=600)
    depends_on: list[str] = Field(default_factory=list)
    restart: Literal["on-failure", "always", "no"] = "on-failure"
    max_restarts: int = Field(5, ge=0, le=1000, description="restarts allowed within restart_window_s; then it stays down")
    restart_window_s: float = Field(60.0, gt=0, le=86400)
    restart_backoff_s: float = Field(0.5, ge=0, le=600, description="delay before the first restart; doubles per recent restart")
    restart_backoff_max_s: float = Field(10.0, ge=0, le=3600)
    stop_timeout_s: float = Field(5.0, gt=0, le=300, description="SIGTERM, then SIGKILL after this")
    no_restart_exit_codes: list[int] = Field([2], description="exit codes that mean 'restarting will not help' (2: usage or configuration error)")
    zenoh_client: bool = Field(True, description="append --connect {router} --no-multicast-scouting --cfg connect/timeout_ms:-1")
    simulation_only: bool = Field(False, description="run only with --host all (the cell simulated on one machine); never on a named host, never as a systemd unit")
    identity: Optional[str] = Field(None, description="its certificate's common name ROLE.NAME (plcsafe certs); with a tls/ router it runs with --tls <tls_dir>/<identity>")
    env: dict[str, str] = Field(default_factory=dict)
    systemd: SystemdSection = Field(default_factory=SystemdSection)

    @field_validator("name", "host")
    @classmethod
    def _ids(cls, v: str) -> str:
        return check_id("service", v)

    @field_validator("identity")
    @classmethod
    def _identity(cls, v: Optional[str]) -> Optional[str]:
        if v is not None and not _IDENTITY.match(v):
            raise ValueError("a certificate common name ROLE.NAME, e.g. arbiter.main or driver.plc-blue")
        return v

    @field_validator("ready")
    @classmethod
    def _ready(cls, v: str) -> str:
        if v == "none" or v == "{router}":
            return v
        if v.startswith(("tcp/", "tls/")):
            parse_endpoint(v)
            return v
        if v.startswith("/") or v.endswith("/") or not v:
            raise ValueError("a key relative to the cell prefix (e.g. alive/plc_driver/plc-blue), tcp/HOST:PORT or none")
        return v


class StackFile(_Strict):
    stack: StackSection
    hosts: dict[str, HostSection] = Field(default_factory=dict)
    services: list[ServiceSpec] = Field(default_factory=list)


@dataclass(frozen=True)
class Stack:
    """A validated stack: services in dependency order, commands resolved on demand."""

    path: Path
    name: str
    cell: str
    router: str
    prefix: str
    env: dict[str, str]
    hosts: dict[str, HostSection]
    services: tuple[ServiceSpec, ...]  # topological order: every service after its dependencies
    log_max_bytes: int = 64 << 20  # plcsafe up: rotate a service's log past this size
    log_keep: int = 3  # rotated logs kept per service
    tls_dir: str = "pki"  # the identity directories; used when the router endpoint is tls/

    def service(self, name: str) -> ServiceSpec:
        for s in self.services:
            if s.name == name:
                return s
        raise KeyError(f"stack {self.name!r} has no service {name!r}; it has {[s.name for s in self.services]}")

    def on_host(self, host: str) -> tuple[ServiceSpec, ...]:
        """The services of a host, in dependency order. ``all``: every service on this machine
        (simulation); a named host never runs the simulation-only ones (a simulator publishing
        robot joints on a real cell's bus would be dangerous)."""
        if host == "all":
            return self.services
        if host not in self.hosts:
            raise ConfigError(self.path, "--host", host, f"one of {sorted(self.hosts)} or 'all'")
        return tuple(s for s in self.services if s.host == host and not s.simulation_only)

    def router_of(self, host: str) -> str:
        """The router the clients of a host connect to: the host's own, else the central one."""
        own = self.hosts[host].router if host in self.hosts else None
        return own or self.router

    def with_router(self, router: str) -> "Stack":
        """The same stack attached to another central router endpoint (``plcsafe up --router``)."""
        try:
            parse_endpoint(router)
        except ValueError as exc:
            raise ConfigError(self.path, "--router", router, str(exc)) from None
        if router.split("/")[0] != self.router.split("/")[0]:
            raise ConfigError(self.path, "--router", router, f"the stack's scheme ({self.router.split('/')[0]}/); --insecure for tcp/")
        return replace(self, router=router)

    @property
    def tls(self) -> bool:
        """Whether the stack runs with mTLS and access control (its router endpoints are tls/)."""
        return self.router.startswith("tls/")

    def insecure(self) -> "Stack":
        """The same stack over plain TCP, without certificates or access control (development)."""
        def tcp(ep: str | None) -> str | None:
            return "tcp/" + ep.split("/", 1)[1] if ep else ep

        hosts = {n: h.model_copy(update={"router": tcp(h.router)}) for n, h in self.hosts.items()}
        return replace(self, router=tcp(self.router), hosts=hosts)

    def with_tls_dir(self, tls_dir: str | Path) -> "Stack":
        return replace(self, tls_dir=str(tls_dir))

    def identity_dir(self, identity: str, tls_dir: str | None = None) -> str:
        return f"{(tls_dir or self.tls_dir).rstrip('/')}/{identity}"
    def with_recorder(self, host: str, *, out: str | None = None, incidents: str | None = None) -> "Stack":
        """The same stack with a recorder (``plcsafe record``) of the whole cell to the MCAP
        file ``out`` and/or one file per incident in ``incidents`` (``plcsafe up --record``),
        on the host of the stack's router service (on ``host`` when there is none), after it."""
        if "recorder" in {s.name for s in self.services}:
            raise ConfigError(self.path, "services", "recorder", "no service named recorder when plcsafe up adds one")
        routers = [s for s in self.services if s.name == "router"]
        where = routers[0].host if routers else (host if host in self.hosts else next(iter(self.hosts)))
        command = ["plcsafe", "record", "--cell", "{cell}", "--id", "main"]
        command += ["--out", str(Path(out).resolve())] if out else []
        command += ["--incidents", str(Path(incidents).resolve())] if incidents else []
        svc = ServiceSpec(name="recorder", host=where, command=command, ready="alive/recorder/main",
                          depends_on=["router"] if routers else [], ready_timeout_s=60, identity="observer.recorder",
                          stop_timeout_s=30)  # SIGTERM: it writes what is queued and the file's index
        i = self.services.index(routers[0]) + 1 if routers else 0
        return replace(self, services=(*self.services[:i], svc, *self.services[i:]))

    def values(self, host: str) -> dict[str, str]:
        """What the ``{placeholders}`` of a command stand for."""
        return {"cell": self.cell, "router": self.router_of(host), "central_router": self.router, "host": host,
                "stack": self.name, "prefix": self.prefix}

    def argv(self, svc: ServiceSpec, *, python: str | None = None, tls_dir: str | None = None) -> list[str]:
        """The service's command line: placeholders filled, ``python``/``plcsafe`` resolved,
        the client flags and (in a TLS stack) ``--tls <tls_dir>/<identity>`` appended.
        ``python`` defaults to this interpreter, ``tls_dir`` to the stack's."""
        py = python or sys.executable
        words = list(svc.command) + (list(CLIENT_FLAGS) if svc.zenoh_client else [])
        out = [_fill(w, self.values(svc.host)) for w in words]
        if self.tls and svc.identity:
            out += ["--tls", self.identity_dir(svc.identity, tls_dir)]
        if out[0] == "python":
            out[0] = py
        elif out[0] == "plcsafe":
            out[:1] = [py, "-m", "plcsafe"]
        return out

    def environment(self, svc: ServiceSpec) -> dict[str, str]:
        """The stack's and the service's environment (service wins), placeholders filled."""
        vals = self.values(svc.host)
        return {k: _fill(v, vals) for k, v in {**self.env, **svc.env}.items()}

    def ready_target(self, svc: ServiceSpec) -> tuple[str, str] | None:
        """``("tcp", "tcp/HOST:PORT")``, ``("alive", full key)`` or None (no readiness signal)."""
        if svc.ready == "none":
            return None
        ready = _fill(svc.ready, self.values(svc.host))
        if ready.startswith(("tcp/", "tls/")):  # a TLS listener is a TCP port: ready when it accepts
            return ("tcp", ready)
        return ("alive", f"{self.prefix}/{ready}")


def _fill(word: str, values: dict[str, str]) -> str:
    # format_map with a strict mapping: an unknown {name} is an error, "{{" escapes a brace
    return word.format_map(values)


def load_stack(path_or_name: str | Path) -> Stack:
    """Read and validate a stack file (a path, or a name in deploy/stacks). Raises ConfigError."""
    path = Path(path_or_name)
    if not path.exists() and not path.suffix and "/" not in str(path_or_name):
        path = STACKS_DIR / f"{path.name}.toml"
    known = sorted(p.stem for p in STACKS_DIR.glob("*.toml"))
    data = read_toml(path, f"stack file (or one of {known})")
    if isinstance(data.get("services"), dict):
        # [services.<name>] tables: the table name is the service name
        table = data["services"]
        for name, body in table.items():
            if isinstance(body, dict) and "name" in body and body["name"] != name:
                raise ConfigError(path, f"services.{name}.name", body["name"], f"absent, or equal to the table name {name!r}")
        data = {**data, "services": [{"name": n, **b} if isinstance(b, dict) else b for n, b in table.items()]}
    try:
        doc = StackFile.model_validate(data)
    except ValidationError as exc:
        raise config_error(path, exc, data) from None
    return _check(path, doc)


def _check(path: Path, doc: StackFile) -> Stack:
    services = list(doc.services)
    by_name: dict[str, ServiceSpec] = {}
    for s in services:
        if s.name in by_name:
            raise ConfigError(path, f"services[{s.name}].name", s.name, "a name used by one service only")
        by_name[s.name] = s
    if not doc.hosts:
        raise ConfigError(path, "hosts", {}, "at least one [hosts.<name>] table")
    for name in doc.hosts:
        try:
            check_id("host", name)
        except ValueError as exc:
            raise ConfigError(path, f"hosts.{name}", name, str(exc)) from None
    tls = doc.stack.router.startswith("tls/")
    for name, h in doc.hosts.items():
        if h.router and h.router.startswith("tls/") != tls:
            raise ConfigError(path, f"hosts.{name}.router", h.router, f"the scheme of stack.router ({doc.stack.router.split('/')[0]}/): "
                              "a stack runs all TLS or all TCP")
    prefix = doc.stack.prefix or _cell_prefix(path, doc.stack.cell)
    cell = _cell_arg(path, doc.stack.cell)
    probe = {k: "x" for k in _PLACEHOLDERS}
    for s in services:
        f = f"services[{s.name}]"
        if s.host not in doc.hosts:
            raise ConfigError(path, f"{f}.host", s.host, f"one of the [hosts] {sorted(doc.hosts)}")
        for dep in s.depends_on:
            if dep not in by_name:
                raise ConfigError(path, f"{f}.depends_on", dep, f"the name of a service of this stack {sorted(by_name)}")
            if by_name[dep].simulation_only and not s.simulation_only:
                raise ConfigError(path, f"{f}.depends_on", dep, "no simulation-only service (it never runs on a real host)")
        for i, word in enumerate([*s.command, s.ready, *s.env.values(), *doc.stack.env.values()]):
            try:
                _fill(word, probe)
            except (KeyError, ValueError, IndexError) as exc:
                field = f"{f}.command[{i}]" if i < len(s.command) else f"{f}.ready" if i == len(s.command) else f"{f}.env"
                raise ConfigError(path, field, word, f"placeholders only from {{{', '.join(_PLACEHOLDERS)}}} ({exc!r}); write {{{{ for a literal brace") from None
        if s.restart_backoff_max_s < s.restart_backoff_s:
            raise ConfigError(path, f"{f}.restart_backoff_max_s", s.restart_backoff_max_s, f">= restart_backoff_s ({s.restart_backoff_s})")
        if tls and s.zenoh_client and not s.identity:
            raise ConfigError(path, f"{f}.identity", None, "the certificate common name ROLE.NAME it runs with: the router is tls/ "
                              "(or make the router tcp/ for a stack without TLS)")
    order = _topological(path, services)
    return Stack(path.resolve(), doc.stack.name, cell, doc.stack.router, prefix, dict(doc.stack.env), dict(doc.hosts), order,
                 log_max_bytes=int(doc.stack.log_max_mb * (1 << 20)), log_keep=doc.stack.log_keep, tls_dir=doc.stack.tls_dir)


def _cell_arg(path: Path, cell: str) -> str:
    """A cell given as a path is made absolute (relative to the stack file); a name stays a name."""
    if "/" in cell or cell.endswith(".toml"):
        p = Path(cell)
        return str(p if p.is_absolute() else (path.parent / p).resolve())
    return cell


def _cell_prefix(path: Path, cell: str) -> str:
    # common.config is imported here, not at module import: `plcsafe ps` needs no numpy
    from common.config import load_cell

    try:
        return load_cell(_cell_arg(path, cell)).keys.prefix
    except ConfigError as exc:
        raise ConfigError(path, "stack.cell", cell, f"a loadable cell ({exc})") from None


def _topological(path: Path, services: list[ServiceSpec]) -> tuple[ServiceSpec, ...]:
    """Dependency order, stable with respect to the file's order; a cycle is a ConfigError."""
    by_name = {s.name: s for s in services}
    done: dict[str, bool] = {}  # False = on the current path, True = placed
    out: list[ServiceSpec] = []

    def visit(s: ServiceSpec, trail: list[str]) -> None:
        state = done.get(s.name)
        if state is True:
            return
        if state is False:
            cycle = trail[trail.index(s.name):] + [s.name]
            raise ConfigError(path, f"services[{s.name}].depends_on", s.depends_on, f"no dependency cycle (found {' -> '.join(cycle)})")
        done[s.name] = False
        for dep in s.depends_on:
            visit(by_name[dep], trail + [s.name])
        done[s.name] = True
        out.append(s)

    for s in services:
        visit(s, [])
    return tuple(out)


# --------------------------------------------------------------------------- restart policy


@dataclass(frozen=True)
class RestartDecision:
    restart: bool
    delay_s: float
    reason: str


def decide_restart(svc: ServiceSpec, exit_code: int | None, failed: bool, restart_times: list[float], now: float) -> RestartDecision:
    """Whether to restart a service that just exited, and after how long.

    ``exit_code`` is the process's return code (negative: killed by that signal); ``failed``
    forces the exit to count as a failure (e.g. it never became ready). An exit code in
    ``no_restart_exit_codes`` (default 2: bad arguments or configuration) is never restarted. ``restart_times`` are
    the monotonic times of its earlier restarts. A service that used up ``max_restarts``
    within ``restart_window_s`` stays down: for a safety service, down is the safe state.
    """
    failure = failed or exit_code != 0
    if exit_code in svc.no_restart_exit_codes and not failed:
        return RestartDecision(False, 0.0, f"exit {exit_code} is in no_restart_exit_codes (a usage or configuration error: fix it, then start again)")
    if svc.restart == "no" or (svc.restart == "on-failure" and not failure):
        how = "failed" if failure else "exited cleanly"
        return RestartDecision(False, 0.0, f"{how} (exit {exit_code}); restart = {svc.restart}")
    recent = [t for t in restart_times if now - t < svc.restart_window_s]
    if len(recent) >= svc.max_restarts:
        return RestartDecision(False, 0.0, f"restarted {len(recent)} times in {svc.restart_window_s:g} s (max_restarts = {svc.max_restarts}): leaving it down")
    delay = min(svc.restart_backoff_s * 2 ** len(recent), svc.restart_backoff_max_s)
    return RestartDecision(True, delay, f"exit {exit_code}: restart {len(recent) + 1}/{svc.max_restarts} in {delay:g} s")
