"""``plcsafe demo`` (what ``make demo`` runs): the simulated testbed end to end.

Every service runs as its own process through a local router on a free loopback port, under
the stack supervisor (``deploy.stack.Supervisor``): the router, the simulated testbed with a
scripted scenario (a person walks in, a hand reaches towards a robot, a cap, a paper ball and
a LEGO brick are thrown across the curtains), a curtain planner and a PLC driver per sensor,
the stop arbiter and the reconstructor. A live terminal view shows per-robot state, per-sensor
curtain rate and planner latency, detections and stops. At the end a report — the paper's
latency table beside ours, detections per object, false stops, curtain rates and a timeline
of one incident — is printed and written to ``runs/<time>/``, every figure from the run.

A 5 s warm-up comes before the scenario's first actor: when it finds a process that does not
keep up on this machine, the stack restarts at a lower load (``deploy.adapt``), and the report
says what was lowered.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

from common.bus import free_loopback_port
from common.bus import loopback
from common.config import load_cell
from common.errors import ConfigError
from common.tomlfile import read_toml

REPO = Path(__file__).resolve().parent.parent
SCENARIOS = REPO / "deploy" / "scenarios"


def _q(v: str) -> str:
    return json.dumps(v)


# SCHED_FIFO priorities of the safety path when the whole cell shares one machine: on the
# real cell each sensor has its own Pi; here the reconstructor and the observer must not delay
# a frame, a plan or a permit (0 = normal scheduling). The planner above the driver: a plan
# takes ~0.3 ms, while a driver images for ~6 ms and, after a stall, works off its buffered
# frames back to back; at the driver's level the planner could not publish the curtain those
# frames need.
REALTIME = {"router": 30, "arbiter": 30, "planner": 28, "driver": 25}
# The simulator (robot controllers and world, ~25-90 % of a core by the machine's speed) runs
# with normal scheduling at this nice level instead: under SCHED_FIFO it took, with the drivers,
# the whole machine on a slow day (a 3 M-iteration loop at normal priority 19.5 s instead of
# 0.95 s: the kernel's 95 % real-time share of both cores); below the SCHED_FIFO services at
# normal priority it starved (4-13 world states/s instead of 100). Nice -10 gets it ~90 % of a
# core shared with normal-priority work, and never all of it. Needs root or CAP_SYS_NICE; else
# ``nice`` says so and it runs at nice 0.
SIM_NICE = -10


def realtime_cpus() -> str | None:
    """The CPUs the SCHED_FIFO services may run on (``taskset -c`` list): every CPU this process
    may use but the lowest, which is left to normal scheduling so that the safety path, however
    loaded, never freezes the machine it runs on; None on a single CPU (there the kernel's
    real-time throttling, 95 % by default, is the only bound)."""
    import os

    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    return ",".join(str(c) for c in cpus[1:]) if len(cpus) > 1 else None
# The recorder's receiving threads (its writer thread drops to normal scheduling): a recorder
# starved of the CPU would stall the router's BLOCK traffic like any slow subscriber.
REALTIME["recorder"] = 20
REALTIME["bridge"] = REALTIME["planner"]  # a ROS 2 robot's joints feed the planners through it


def demo_stack_text(*, cell: str, router: str, scenario: str, sim_args: list[str], planner_args: dict[str, list[str]],
                    driver_args: dict[str, list[str]], arbiter_args: list[str], sensors: list[str], with_reconstructor: bool = True,
                    realtime: bool = True, rt_cpus: str | None = None, tls_dir: str | None = None, record: str | None = None,
                    bridges: tuple[str, ...] = ()) -> str:
    """A stack file running the whole cell on this machine (written into the run directory, so
    the run can be repeated with ``plcsafe up RUN/stack.toml --host all``). With realtime, the
    safety path runs under SCHED_FIFO (REALTIME), confined to the CPUs rt_cpus when given
    (``taskset``), and the simulator at nice SIM_NICE. With ``tls_dir`` the router is tls/ and
    every service has its identity there (see ``Run``). ``record``: an MCAP file the recorder
    (``plcsafe record``) writes the whole run to; it starts before the drivers, which publish
    their raw frames for it (docs/recording.md)."""

    def rt(role: str) -> list[str]:
        return ["--realtime-priority", str(REALTIME[role])] if realtime else []

    if tls_dir:
        router = "tls/" + router.split("/", 1)[1]
    tls = [f"tls_dir = {_q(tls_dir)}"] if tls_dir else []
    # A wrapped command names this interpreter itself: the stack resolves only a leading "python".
    def launcher(role: str) -> list[str]:
        return ["taskset", "-c", rt_cpus, sys.executable] if realtime and rt_cpus and role in REALTIME else ["python"]

    lines = [
        "# Generated by plcsafe demo: the whole simulated cell on this machine.",
        "[stack]", 'name = "demo"', f"cell = {_q(cell)}", f"router = {_q(router)}", *tls, "",
        "[hosts.local]", 'address = "127.0.0.1"', "",
        "[[services]]", 'name = "router"', 'host = "local"',
        "command = " + json.dumps([*launcher("router"), "-m", "plcsafe", "router", "--listen", "{router}", "--no-multicast-scouting", *rt("router")]),
        "zenoh_client = false", 'ready = "{router}"', "ready_timeout_s = 30", 'identity = "router.main"', "",
        "[[services]]", 'name = "arbiter"', 'host = "local"',
        "command = " + json.dumps([*launcher("arbiter"), "-m", "services.stop_arbiter", "--cell", "{cell}", "--id", "main", *arbiter_args, *rt("arbiter")]),
        'ready = "alive/stop_arbiter/main"', 'depends_on = ["router"]', "ready_timeout_s = 60", 'identity = "arbiter.main"', "",
    ]
    deps = ["arbiter"]
    if record:
        lines += recorder_service(record, rt("recorder"), launcher=launcher("recorder"))
        deps.append("recorder")
    for s in sensors:
        lines += [
            "[[services]]", f'name = "planner-{s}"', 'host = "local"',
            "command = " + json.dumps([*launcher("planner"), "-m", "services.curtain_planner", "--cell", "{cell}", "--sensor", s, *planner_args.get(s, []), *rt("planner")]),
            f'ready = "alive/curtain_planner/{s}"', 'depends_on = ["router"]', "ready_timeout_s = 60", f'identity = "planner.{s}"', "",
            "[[services]]", f'name = "driver-{s}"', 'host = "local"',
            "command = " + json.dumps([*launcher("driver"), "-m", "services.plc_driver", "--cell", "{cell}", "--sensor", s, "--device", "sim",
                                       *driver_args.get(s, []), *(["--publish-raw"] if record else []), *rt("driver")]),
            f'ready = "alive/plc_driver/{s}"', "depends_on = " + json.dumps(["router", f"planner-{s}", *(["recorder"] if record else [])]),
            "ready_timeout_s = 60", f'identity = "driver.{s}"', "",
        ]
        deps += [f"planner-{s}", f"driver-{s}"]
    for robot in bridges:  # a robot on ROS 2: its joints come through plcsafe ros2-bridge
        lines += [
            "[[services]]", f'name = "bridge-{robot}"', 'host = "local"',
            "command = " + json.dumps([*launcher("bridge"), "-m", "services.ros2_bridge", "--cell", "{cell}", "--robot", robot, *rt("bridge")]),
            f'ready = "alive/robot_bridge/{robot}"', 'depends_on = ["router"]', "ready_timeout_s = 60", f'identity = "bridge.{robot}"', "",
        ]
        deps.append(f"bridge-{robot}")
    if with_reconstructor:
        lines += [
            "[[services]]", 'name = "reconstructor"', 'host = "local"',
            'command = ["python", "-m", "services.reconstructor", "--cell", "{cell}", "--id", "main"]',
            'ready = "alive/reconstructor/main"', 'depends_on = ["router"]', "ready_timeout_s = 90", 'identity = "reconstructor.main"', "",
        ]
    # the simulator starts last, so that the scenario's clock starts with every guard up
    lines += [
        "[[services]]", 'name = "sim"', 'host = "local"',
        "command = " + json.dumps([*(["nice", "-n", str(SIM_NICE), sys.executable] if realtime else ["python"]), "-m", "services.testbed_sim", "--cell", "{cell}", "--scenario", scenario, *sim_args]),
        'ready = "alive/testbed_sim/main"', "depends_on = " + json.dumps(deps), "ready_timeout_s = 60", "restart = \"no\"", 'identity = "sim.main"', "",
    ]
    return "\n".join(lines)


def recorder_service(path: str, extra_args: list[str] | None = None, launcher: list[str] | None = None) -> list[str]:
    """The stack-file lines of a recorder writing the whole cell to path (started by launcher:
    ``python``, or what confines it to the real-time CPUs)."""
    return [
        "[[services]]", 'name = "recorder"', 'host = "local"',
        "command = " + json.dumps([*(launcher or ["python"]), "-m", "plcsafe", "record", "--cell", "{cell}", "--id", "main", "--out", path, *(extra_args or [])]),
        'ready = "alive/recorder/main"', 'depends_on = ["router"]', "ready_timeout_s = 60",
        'identity = "observer.recorder"',
        "stop_timeout_s = 30", "",  # SIGTERM: it writes what is queued and the file's index
    ]


# Watchdog budgets for a cell simulated whole on one 2-core machine: three sensor hosts' worth of
# processes share two cores, and even under SCHED_FIFO a frame or a joint message is now and
# then 60-90 ms late, which the real cell's budgets (3 frames, 100 ms) would turn into stops.
# Runs that use them say so in their report.
ONE_MACHINE_SAFETY = {"detection_deadline_frames": 6, "joint_timeout_s": 0.15}


def derive_cell(src: Path, out_dir: Path, **safety: object) -> Path:
    """A copy of a cell file with some [safety] values replaced (written into the run dir)."""
    import re

    text = src.read_text()
    for key, value in safety.items():
        lit = str(value).lower() if isinstance(value, bool) else repr(value)
        text, n = re.subn(rf"(?m)^{key} = [^#\n]*", f"{key} = {lit} ", text)
        if n != 1:
            raise ConfigError(src, f"safety.{key}", "<missing>", "the cell file to set it explicitly so a run can override it")
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{src.stem}-run.toml"
    path.write_text(text)
    return path


def scenario_duration_s(path: Path) -> float:
    return float(read_toml(path, "scenario TOML file").get("duration_s", 30.0))


def resolve_scenario(name: str) -> Path:
    p = Path(name)
    if p.is_file():
        return p.resolve()
    q = SCENARIOS / f"{name}.toml"
    if q.is_file():
        return q
    raise ConfigError(name, "--scenario", name, f"a scenario file or a name in {SCENARIOS}")


class Run:
    """One supervised run of a stack with an observer attached; used by the demo and the
    experiments (``deploy.experiments``). A TLS stack gets a throwaway CA and identities in its
    tls_dir, made for this run only."""

    def __init__(self, stack_text: str, run_dir: Path, port: int):
        from deploy.certs import throwaway_pki
        from deploy.stack import Supervisor
        from deploy.stackfile import load_stack

        self.run_dir = run_dir
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "stack.toml").write_text(stack_text)
        self.stack = load_stack(run_dir / "stack.toml")
        self.port = port
        # the tools beside the cell (the view, the observer) connect as observers
        self.observer_tls = str(throwaway_pki(self.stack, "observer.view", "observer.demo")) if self.stack.tls else None
        self.view_tls = str(Path(self.stack.identity_dir("observer.view"))) if self.stack.tls else None
        self.supervisor = Supervisor(self.stack, "all", run_dir / "run", cwd=REPO)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self.supervisor.run, args=(self._stop,), name="supervisor", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def status(self) -> dict[str, str]:
        return {c.name: c.status for c in self.supervisor.children}

    def all_ready(self) -> bool:
        return all(getattr(c, "ready", False) for c in self.supervisor.children)

    def failed(self) -> list[str]:
        return [c.name for c in self.supervisor.children if c.status == "failed"]

    def wait_ready(self, timeout_s: float = 180.0) -> float:
        """Block until every service is ready; returns the seconds it took. RuntimeError naming
        the services' states and the log folder when one failed or the deadline passed."""
        t0 = time.monotonic()
        while not self.all_ready():
            if self.failed() or time.monotonic() - t0 > timeout_s:
                raise RuntimeError(f"services failed to start: {self.status()} (logs in {self.run_dir / 'run' / 'logs'})")
            time.sleep(0.2)
        return time.monotonic() - t0

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=60)


WARMUP_S = 5.0  # the warm-up: services and simulator running, no actor out yet (deploy.adapt)
MAX_WARMUPS = 4  # checks (each a restart when it fails) before the demo reports the last load tried, saying so
WORLD_RATE_HZ = 100.0  # the simulator's world snapshots (its default)


def _stack_for(load, *, args, cell, scenario_text: str, run_dir: Path, port: int, duration_s: float,
               rt_cpus: str | None) -> tuple[Path, dict[str, str], str]:
    """The run directory's cell and scenario files for one load (deploy.adapt.Load); returns the
    cell file, the sensors' curtain modes and the stack text."""
    from deploy.adapt import with_fps

    cell_path = derive_cell(cell.path, run_dir, **({} if args.cell_budgets else ONE_MACHINE_SAFETY))
    cell_path.write_text(with_fps(cell_path.read_text(), load.fps, cell.path))
    if args.ros2:  # those robots on ROS 2: the run's cell says so, a bridge per robot joins the stack
        from deploy.ros2cell import write_ros2_cell

        cell_path = write_ros2_cell(cell_path, args.ros2, run_dir / f"{cell.path.stem}-ros2.toml", services=True).path
    scenario = run_dir / "scenario.toml"
    scenario.write_text(scenario_text)
    modes = {s: ("planar" if s == args.planar else "dynamic") for s in load.sensors}
    return cell_path, modes, demo_stack_text(
        cell=str(cell_path), router=f"tcp/127.0.0.1:{port}", scenario=str(scenario),
        sim_args=["--duration-s", f"{duration_s + 30:.0f}", "--world-rate-hz", f"{WORLD_RATE_HZ:g}"], planner_args={s: (["--planar"] if modes[s] == "planar" else []) for s in load.sensors},
        driver_args={s: (["--decimate", str(load.decimate)] if load.decimate > 1 else []) for s in load.sensors},
        arbiter_args=["--incident-log", str(run_dir / "incidents.jsonl")], sensors=list(load.sensors),
        with_reconstructor=not args.no_reconstructor, realtime=not args.no_realtime, rt_cpus=rt_cpus,
        tls_dir=None if args.insecure else str(run_dir / "pki"), record=str(run_dir / "recording.mcap") if args.record else None,
        bridges=tuple(args.ros2))


def main(argv: list[str]) -> int:
    """Run the simulated testbed end to end and write a report."""
    ap = argparse.ArgumentParser(prog="plcsafe demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--cell", default="testbed")
    ap.add_argument("--scenario", default="demo", help="scenario file or name in deploy/scenarios (default: demo)")
    ap.add_argument("--duration-s", type=float, default=None, help="how long to observe (default: the scenario's duration + 4 s)")
    ap.add_argument("--out", default="runs", help="reports go to OUT/<time>/ (default: runs)")
    ap.add_argument("--planar", default="plc-red", help="sensor imaging fixed planar curtains, for the paper's planar column ('none': all dynamic)")
    ap.add_argument("--decimate", type=int, default=2, help="simulated image decimation (default 2: 320 x 256; 1 = full 640 x 512, which costs ~11 ms a frame to simulate and does not leave two sensors at camera rate room on 2 cores)")
    ap.add_argument("--no-live", action="store_true", help="no live view (also when stdout is not a terminal)")
    ap.add_argument("--no-reconstructor", action="store_true")
    ap.add_argument("--no-realtime", action="store_true", help="normal scheduling for every service (default: SCHED_FIFO for the safety path, on every CPU but the first)")
    ap.add_argument("--no-record", dest="record", action="store_false", help="no recording (default: the run is recorded to its directory's recording.mcap)")
    ap.add_argument("--cell-budgets", action="store_true", help="keep the cell's own watchdog budgets (default: widened for one machine, see ONE_MACHINE_SAFETY)")
    ap.add_argument("--no-adapt", action="store_true", help="run at the given load even when the warm-up finds the machine does not keep up")
    ap.add_argument("--insecure", action="store_true", help="plain TCP, no certificates or access control (default: mTLS with a CA made for the run)")
    ap.add_argument("--view", action="store_true", help="also show the run live in a spawned Rerun viewer (every run saves view.rrd)")
    ap.add_argument("--ros2", action="append", default=[], metavar="ROBOT", help="play ROBOT as a ROS 2 robot on rmw_zenoh, through plcsafe ros2-bridge, with the stop/enable Trigger services (repeatable)")
    args = ap.parse_args(argv)

    from rich.console import Console

    from deploy.adapt import Load, decide, intrusions_lost_to_watchdogs, ladder, measure_warmup, shifted_scenario, summary
    from lab.probe import machine_speed_s

    console = Console()
    try:
        cell = load_cell(args.cell)
        scenario = resolve_scenario(args.scenario)
    except ConfigError as exc:
        console.print(f"[red]error:[/] {exc}")
        return 2
    robot_ids = [r.id for r in cell.robots]
    unknown = [r for r in args.ros2 if r not in robot_ids]
    if unknown:
        console.print(f"[red]error:[/] --ros2: no robot {unknown} in cell {cell.name}; robots are {robot_ids}")
        return 2
    duration_s = (args.duration_s if args.duration_s is not None else scenario_duration_s(scenario) + 4.0) + WARMUP_S
    sensors = [s.id for s in cell.sensors]
    args.planar = args.planar if args.planar in sensors else None
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out_dir = (Path(args.out) / stamp).resolve()
    rt_cpus = None if args.no_realtime else realtime_cpus()
    # the warm-up runs before the scenario's first actor: every actor starts WARMUP_S later
    scenario_text = shifted_scenario(scenario.read_text(), WARMUP_S)
    from deploy.observe import Observer, scenario_actor_kinds
    from deploy.report import render_markdown, write_report
    from deploy.view.cli import start_process, stop_process

    if args.insecure:
        from common.tls import INSECURE_WARNING

        console.print(f"[yellow]WARNING: {INSECURE_WARNING}[/]")

    probe_s = machine_speed_s(repeats=1)
    base = Load(min(s.fps for s in cell.sensors), args.decimate, tuple(sensors))
    loads = ladder(base, keep_sensor=next((s for s in sensors if s != args.planar), None))
    load, attempts = base, []
    live_view = not args.no_live and console.is_terminal
    console.print(f"plcsafe demo: cell {cell.name}, scenario {scenario.name}, {duration_s:.0f} s (warm-up {WARMUP_S:g} s), run {out_dir}; "
                  f"machine probe (3 M-iteration loop) {probe_s:.2f} s; SCHED_FIFO " + ("off" if args.no_realtime else f"on CPUs {rt_cpus or 'all'}"))
    schedule = cell.sensors[0].schedule
    safety_share = schedule.count("safety") / len(schedule)
    joint_budget_s = cell.safety.joint_timeout_s if args.cell_budgets else ONE_MACHINE_SAFETY["joint_timeout_s"]
    def check(phase: str, at, from_ns: int):
        """Measure what the observer saw since from_ns at load ``at``, decide, and keep the attempt."""
        measured = measure_warmup(obs.rec, from_ns, time.time_ns(), world_wanted_hz=WORLD_RATE_HZ, safety_share=safety_share,
                                  fps=at.fps, joint_budget_s=joint_budget_s)
        decision = decide(at, measured, loads)
        attempts.append((phase, decision, measured))
        return decision

    def lower(decision) -> bool:
        """Whether to restart at the decision's lower load (adapting, and checks left)."""
        return decision.next is not None and not args.no_adapt and len(attempts) < MAX_WARMUPS

    while True:
        port = free_loopback_port()
        run_dir = out_dir if not attempts else out_dir / f"after-check-{len(attempts)}"
        cell_path, modes, text = _stack_for(load, args=args, cell=cell, scenario_text=scenario_text, run_dir=run_dir,
                                            port=port, duration_s=duration_s, rt_cpus=rt_cpus)
        run = Run(text, run_dir, port)
        console.print(f"starting at {load.text()} (router {run.stack.router})")
        run.start()
        view = None  # the plcsafe view process writing this run's view.rrd
        try:
            # the view starts with the router, so that it is up (imports, robot models) before the scenario
            t0 = time.monotonic()
            while not any(c.name == "router" and getattr(c, "ready", False) for c in run.supervisor.children) and not run.failed() and time.monotonic() - t0 < 60:
                time.sleep(0.1)
            view = start_process(cell_path, run.stack.router, run_dir / "view.rrd", run_dir / "run" / "logs" / "view.log", spawn=args.view,
                                 tls_dir=run.view_tls)
            try:
                console.print(f"all services ready after {run.wait_ready():.1f} s")
            except RuntimeError as exc:
                console.print(f"[red]{exc}[/]")
                return 1
            obs = Observer(load_cell(cell_path), loopback(port, tls_dir=run.observer_tls), sensor_modes=modes,
                           actor_kinds=scenario_actor_kinds(str(run_dir / "scenario.toml")))
            with obs:
                t0_ns = time.time_ns()
                t_end = time.monotonic() + duration_s
                _watch(obs, console, live_view, time.monotonic() + WARMUP_S, "warm-up")
                obs.catch_up(time.time_ns())
                decision = check("warm-up", load, t0_ns + int(1e9))
                console.print(f"warm-up at {load.text()}: {decision.why}")
                if lower(decision):
                    load = decision.next
                    continue
                warm_end_ns = time.time_ns()
                _watch(obs, console, live_view, t_end, "plcsafe demo")
                behind_s = obs.catch_up(time.time_ns())
                # the run kept up where it mattered unless an intrusion found its robot stopped by a watchdog
                lost = intrusions_lost_to_watchdogs(obs.rec)
                if lost:
                    decision = check("run", load, warm_end_ns)
                    console.print(f"the run at {load.text()}: intrusions of {', '.join(lost)} found their robots stopped by watchdogs; {decision.why}")
                    if lower(decision):
                        load = decision.next
                        continue
                obs.rec.notes.append("observer: " + (f"caught up {behind_s:.1f} s after the observation window" if behind_s is not None
                                                     else "did not catch up with the world snapshots: the end of the run may be missing"))
        finally:
            view_rc = stop_process(view) if view is not None else 0
            run.stop()
        break
    lowered = load != base
    obs.rec.adaptation = {"machine_probe_loop_3m_s": round(probe_s, 4), "base": base.text(), "final": load.text(), "lowered": lowered,
                          **summary(attempts)}
    obs.rec.notes.append(f"machine probe (3 M-iteration loop) {probe_s:.2f} s; load " + (f"LOWERED from {base.text()} to {load.text()}" if lowered else f"as asked: {load.text()}")
                         + f"; checks: {', '.join(p for p, _, _ in attempts)} (a warm-up lasts {WARMUP_S:g} s); the last one: {attempts[-1][1].why}")
    if run_dir != out_dir:
        obs.rec.notes.append(f"the run reported on: {run_dir.relative_to(out_dir)}/ (stack file, logs); those the checks dropped beside it")
    if args.record:
        obs.rec.notes.append("the run is recorded in recording.mcap (docs/recording.md: plcsafe play, the driver's --device replay:FILE)")
    if view_rc:
        obs.rec.notes.append(f"view: plcsafe view exited with {view_rc} (log: run/logs/view.log)")
    obs.rec.notes.append(f"cell {cell_path.name}" + ("" if args.cell_budgets else f", watchdog budgets for one machine: {ONE_MACHINE_SAFETY}")
                         + "; SCHED_FIFO: " + ("no" if args.no_realtime else f"yes, on CPUs {rt_cpus or 'all'} (the simulator at nice {SIM_NICE})")
                         + f"; bus: {'plain TCP (--insecure)' if args.insecure else 'mTLS + access control, CA made for the run'}"
                         + (f"; on ROS 2 through plcsafe ros2-bridge: {', '.join(args.ros2)}" if args.ros2 else ""))
    report = write_report(obs.rec, out_dir)
    console.print(render_markdown(report))
    console.print(f"report: {out_dir / 'report.md'} (json: report.json{', timeline: timeline.png' if 'timeline_png' in report else ''})")
    if args.record:
        console.print(f"recording: {run_dir / 'recording.mcap'}; replay it with: plcsafe play {run_dir / 'recording.mcap'} --connect tcp/127.0.0.1:7447 "
                      "(into a router of its own: plcsafe router --listen tcp/127.0.0.1:7447)")
    console.print(f"3D view: plcsafe view --open {run_dir / 'view.rrd'}")
    return 0


def _watch(obs, console, live_view: bool, until_mono: float, title: str) -> None:
    """Take what the observer receives until until_mono, with the live view (or a line every 5 s)."""
    if live_view:
        from rich.live import Live

        with Live(obs.renderable(title), console=console, refresh_per_second=4) as live:
            while time.monotonic() < until_mono:
                obs.pump(0.1)
                live.update(obs.renderable(f"{title} - {until_mono - time.monotonic():4.0f} s left"))
        return
    last = 0.0
    while time.monotonic() < until_mono:
        obs.pump(0.1)
        if time.monotonic() - last > 5:
            last = time.monotonic()
            console.print(f"{title}: {until_mono - last:4.0f} s left; states: {obs.state and {r: s for r, (s, _) in obs.state.items()}}")
