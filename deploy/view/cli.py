"""``plcsafe view``: subscribe to a cell and show it in Rerun — live in a viewer it spawns
(``--spawn``) or one already running (``--connect-viewer``), and/or saved to an .rrd file
(``--save``); ``--open FILE.rrd`` opens a saved view.

A subscriber like any other: its Zenoh callbacks only queue (bounded rings, newest kept), and
the loop decimates (``--max-rate-hz``), so a view that cannot keep up drops messages instead
of stalling the cell's publishers (docs/protocol.md, "Congestion"). It never publishes
anything but its liveliness token ``alive/view/<id>``.
"""

from __future__ import annotations

import argparse
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

from common.cli import UsageError, add_common_args, load_service_cell, service_main, setup_logging, zenoh_options

log = logging.getLogger("plcsafe.view")

# Newest messages kept per key while the loop is busy (older ones are dropped, never queued):
# joints and curtains are latest-value streams; a second of Detections keeps the hits of a
# short stall; states and incidents are rare and all wanted.
DEPTH = {"joints": 2, "curtain": 2, "detections": 64, "health": 4, "cloud": 1, "map": 1, "world": 2, "events": 256}


def rerun_viewer() -> str:
    """The Rerun viewer executable shipped in the rerun-sdk wheel (next to this Python)."""
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.is_file() else "rerun"


def rerun_analytics_off() -> None:
    """Rerun's viewer and SDK send anonymous usage data to Rerun's servers unless the user's
    Rerun config says not to; a cell's network has no business talking to the internet. For a
    user with no Rerun analytics config yet, write one with analytics off (what
    ``rerun analytics disable`` does) before Rerun starts; a choice the user made is kept."""
    config = Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config") / "rerun" / "analytics.json"
    if config.exists():
        return
    try:
        subprocess.run([rerun_viewer(), "analytics", "disable"], check=True, capture_output=True, timeout=60)
        log.info("Rerun's usage analytics switched off for this user (%s)", config)
    except (OSError, subprocess.SubprocessError) as exc:
        log.warning("could not switch off Rerun's usage analytics (%s): run `rerun analytics disable`", exc)


# The viewer listens for SDK connections; only ever on loopback (its default is every interface).
VIEWER_BIND = ["--bind", "127.0.0.1"]


def open_recording(path: Path) -> int:
    """Open a saved view in the native viewer (blocks until it is closed)."""
    if not path.is_file():
        raise UsageError(f"--open {path}: no such file")
    return subprocess.call([rerun_viewer(), *VIEWER_BIND, "--port", "auto", str(path)])


def spawn_viewer(*, headless: bool = False, window_size: str | None = None, detach: bool = True):
    """A native viewer on a free loopback port (``rerun.Viewer``; its ``url`` takes gRPC)."""
    import rerun as rr

    from common.bus import free_loopback_port

    extra = [*VIEWER_BIND, *(["--window-size", window_size] if window_size else [])]
    return rr.Viewer.spawn(headless=headless, port=free_loopback_port(), extra_args=extra, executable_path=rerun_viewer(),
                           detach_process=detach, hide_welcome_screen=True)


def screenshot(path: Path, out: Path, *, at_s: float | None = None, window_size: str = "1600x900", settle_s: float = 5.0) -> int:
    """Render a saved view in a headless viewer (software rendering is enough) and write a PNG
    of the whole window, at at_s seconds after the recording's first stamp (default: wherever
    the viewer puts the time cursor on opening)."""
    import numpy as np

    from deploy.view.log import TIMELINE
    from deploy.view.rrd import entity_stamps

    if not path.is_file():
        raise UsageError(f"--open {path}: no such file")
    viewer = spawn_viewer(headless=True, window_size=window_size, detach=False)
    try:
        viewer.open(str(path))
        if at_s is not None:
            first = min(int(v[0]) for v in entity_stamps(path).values() if len(v))
            viewer.set_time(TIMELINE, timestamp=np.datetime64(first + int(at_s * 1e9), "ns"), play_state="paused")
        time.sleep(settle_s)  # the viewer loads chunks on demand: let it draw the moment asked for
        out.write_bytes(viewer.take_screenshot())
    finally:
        viewer.quit()
    log.info("screenshot of %s%s: %s", path, "" if at_s is None else f" at {at_s:.1f} s", out)
    return 0


def make_recording(cell_name: str, *, save: Path | None, spawn: bool, connect_viewer: str | None, blueprint):
    """A recording stream with the requested sinks (file, spawned viewer, running viewer)."""
    import rerun as rr

    rec = rr.RecordingStream(f"plcsafe_{cell_name}", recording_id=f"plcsafe-{cell_name}-{time.strftime('%Y%m%d-%H%M%S')}")
    sinks = []
    if save is not None:
        save.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(save)))
    if spawn:
        try:
            sinks.append(rr.GrpcSink(spawn_viewer().url))
        except Exception as exc:  # no display, no graphics driver: the file is still worth having
            if save is None:
                raise UsageError(f"--spawn: the Rerun viewer did not start: {exc}") from None
            log.error("the Rerun viewer did not start (%s); saving to %s only", exc, save)
    elif connect_viewer is not None:
        sinks.append(rr.GrpcSink(connect_viewer) if connect_viewer else rr.GrpcSink())
    rec.set_sinks(*sinks, default_blueprint=blueprint)
    rec.send_blueprint(blueprint, make_active=True)
    return rec


def subscribe(bus, cell) -> None:
    """Every key the view draws, with the ring depths of DEPTH."""
    keys = cell.keys
    for r in cell.robots:
        bus.subscribe(keys.joints(r.id), depth=DEPTH["joints"])
    for s in cell.sensors:
        bus.subscribe(keys.curtain(s.id), depth=DEPTH["curtain"])
        bus.subscribe(keys.detections(s.id), depth=DEPTH["detections"])
        bus.subscribe(keys.health(s.id), depth=DEPTH["health"])
        bus.subscribe(keys.cloud(s.id), depth=DEPTH["cloud"])
    bus.subscribe(keys.map, depth=DEPTH["map"])
    bus.subscribe(keys.static_map, depth=DEPTH["map"])
    bus.subscribe(keys.arbiter_state, depth=DEPTH["events"])
    bus.subscribe(keys.arbiter_incident, depth=DEPTH["events"])
    bus.subscribe(keys.sim_world, depth=DEPTH["world"])
    bus.subscribe(keys.sim_intrusion, depth=DEPTH["events"])


@service_main
def main(argv: list[str]) -> int:
    """Show a running cell in Rerun (live and/or saved to an .rrd file)."""
    ap = argparse.ArgumentParser(prog="plcsafe view", description=__doc__.split("\n\n")[0])
    ap.add_argument("--cell", default="testbed", help="cell name or file (default: testbed)")
    ap.add_argument("--id", default=f"{os.getpid()}", help="liveliness id: alive/view/<id> (default: the process id)")
    ap.add_argument("--save", type=Path, default=None, metavar="FILE.rrd", help="write the view to this file (headless)")
    ap.add_argument("--spawn", action="store_true", help="spawn the native Rerun viewer and stream to it")
    ap.add_argument("--connect-viewer", nargs="?", const="", default=None, metavar="URL",
                    help="stream to a running viewer (default URL rerun+http://127.0.0.1:9876/proxy)")
    ap.add_argument("--open", type=Path, default=None, metavar="FILE.rrd", help="open a saved view in the viewer and exit")
    ap.add_argument("--screenshot", type=Path, default=None, metavar="OUT.png", help="with --open: render it headless to a PNG instead")
    ap.add_argument("--at-s", type=float, default=None, help="with --screenshot: the moment, s after the recording's first stamp")
    ap.add_argument("--max-rate-hz", type=float, default=15.0, help="log robots, curtains and rates at most this often per key (default 15)")
    ap.add_argument("--duration-s", type=float, default=0.0, help="stop after this long (default: until SIGINT/SIGTERM)")
    add_common_args(ap, realtime=False)
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    rerun_analytics_off()
    if args.screenshot is not None and args.open is None:
        raise UsageError("--screenshot needs --open FILE.rrd")
    if args.open is not None:
        return screenshot(args.open, args.screenshot, at_s=args.at_s) if args.screenshot else open_recording(args.open)
    if args.save is None and not args.spawn and args.connect_viewer is None:
        raise UsageError("nothing to show the view on: give --save FILE.rrd, --spawn or --connect-viewer (or --open FILE.rrd)")
    if args.max_rate_hz <= 0:
        raise UsageError(f"--max-rate-hz {args.max_rate_hz}: must be > 0")
    opts = zenoh_options(args)
    cell = load_service_cell(args.cell)
    return run(cell, opts, node_id=args.id, save=args.save, spawn=args.spawn, connect_viewer=args.connect_viewer,
               max_rate_hz=args.max_rate_hz, duration_s=args.duration_s)


def run(cell, opts, *, node_id: str, save: Path | None, spawn: bool = False, connect_viewer: str | None = None,
        max_rate_hz: float = 15.0, duration_s: float = 0.0) -> int:
    """The view's loop: take what arrived, log it, until shut down (or duration_s passed)."""
    from common.bus import Bus, Shutdown
    from deploy.view.log import CellView, blueprint

    shutdown = Shutdown()
    rec = make_recording(cell.name, save=save, spawn=spawn, connect_viewer=connect_viewer, blueprint=blueprint(cell))
    view = CellView(cell, rec, max_rate_hz=max_rate_hz)
    view.log_static()
    received = 0
    deadline = time.monotonic() + duration_s if duration_s > 0 else None
    try:
        with Bus(opts, cell.keys, "view", node_id, shutdown=shutdown) as bus:
            subscribe(bus, cell)
            log.info("view of %s up: %s", cell.name, ", ".join(filter(None, [f"saving to {save}" if save else "",
                                                                         "viewer spawned" if spawn else "",
                                                                         f"viewer at {connect_viewer or 'default URL'}" if connect_viewer is not None else ""])))
            while not shutdown.is_set() and (deadline is None or time.monotonic() < deadline):
                for item in bus.poll(0.1):
                    if item.message is not None:
                        received += 1
                        try:
                            view.on_message(item.message)
                        except Exception:  # a visualiser logs and carries on (STYLE 9)
                            log.exception("could not draw %s from %s", type(item.message).__name__, item.key)
            undecodable = sum(s.errors for s in bus.inbox.subs)
    finally:
        rec.flush(timeout_sec=10.0)
        rec.disconnect()
    log.info("view of %s done: %d messages taken, %d drawn, %d undecodable, %.1f s of CPU%s", cell.name, received, view.logged, undecodable,
             time.process_time(), f"; saved {save}" if save else "")
    return 0


def start_process(cell_path: Path, router: str, save: Path, log_path: Path, *, spawn: bool = False, node_id: str = "demo",
                  tls_dir: str | None = None) -> subprocess.Popen:
    """``plcsafe view`` as a child process on a local router, saving to save (and showing in a
    spawned viewer when spawn): what ``plcsafe demo`` runs beside the cell. ``tls_dir``: its
    identity directory on a tls/ router."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    argv = [sys.executable, "-m", "plcsafe", "view", "--cell", str(cell_path), "--id", node_id, "--save", str(save),
            "--connect", router, "--no-multicast-scouting", *(["--tls", tls_dir] if tls_dir else []), *(["--spawn"] if spawn else [])]
    with open(log_path, "ab") as out:
        return subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, cwd=Path(__file__).resolve().parents[2])


def stop_process(proc: subprocess.Popen, timeout_s: float = 30.0) -> int:
    """SIGTERM the view and wait for it to close its file; its exit code (killed after timeout_s)."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode
