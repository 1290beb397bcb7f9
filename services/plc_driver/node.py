"""The driver's Zenoh adapter: a wall-clock paced frame loop around DriverCore.

Subscribes (depth 1, latest value wins) to the sensor's curtain, the simulated world (for the
SimDevice) and the reconstructor's static map. Publishes per frame: the Detection of every
safety frame on ``sensor/<id>/detections`` (SAFETY QoS), sparse sweep/random Frames and a
decimated full image about once a second on ``sensor/<id>/frame`` (BULK), and Health on
``sensor/<id>/health`` (STATE QoS) at 1 Hz and whenever it changes. Liveliness: service
``plc_driver``, id = the sensor id.

Each frame is imaged when its exposure has ended (start = now - one frame period), so its
capture stamp (mid-exposure) lies in the past, as a camera's would; messages are stamped at
publication. A curtain that fails to decode (or has the wrong type or sensor) is "no valid curtain": the
previous one is kept and its age keeps growing, so the arbiter stops when it goes stale. When a
frame takes longer than the frame period the loop does not try to catch up: the effective rate
drops, and a log line every 10 s reports it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass

from common.realtime import settle_heap
from common.bus import BULK, SAFETY, STATE, Bus, Shutdown, ZenohOptions, now_ns
from common.config import Cell
from common.messages import SafetyCurtain, StaticMap, WorldState
from services.plc_driver.core import DriverCore
from services.plc_driver.devices.base import Device

log = logging.getLogger("plcsafe.plc_driver")

SERVICE = "plc_driver"
HEALTH_PERIOD_S = 1.0
RATE_LOG_PERIOD_S = 10.0


@dataclass(frozen=True)
class FaultPlan:
    """A fault to inject into a simulated device some seconds after start (``galvo_stuck@5.0``)."""

    kind: str
    after_s: float
    factor: float = 0.5

    @classmethod
    def parse(cls, text: str) -> "FaultPlan":
        kind, sep, when = text.partition("@")
        factor = 0.5
        if ":" in kind:
            kind, f = kind.split(":", 1)
            factor = float(f)
        return cls(kind, float(when) if sep else 0.0, factor)


def run_driver(
    cell: Cell,
    sensor_id: str,
    device: Device,
    opts: ZenohOptions,
    *,
    seed: int = 0,
    faults: tuple[FaultPlan, ...] = (),
    shutdown: Shutdown | None = None,
    ready: threading.Event | None = None,
    max_frames: int | None = None,
) -> int:
    """Run the driver for one sensor until shutdown (or max_frames); returns the exit code."""
    shutdown = shutdown or Shutdown(install=False)
    keys = cell.keys
    start_ns = now_ns()
    core = DriverCore(cell, sensor_id, device, seed=seed, start_ns=start_ns)
    with Bus(opts, keys, SERVICE, sensor_id, shutdown=shutdown) as bus:
        det_pub = bus.publisher(keys.detections(sensor_id), SAFETY)
        frame_pub = bus.publisher(keys.frame(sensor_id), BULK)
        health_pub = bus.publisher(keys.health(sensor_id), STATE)
        curtain_sub = bus.subscribe(keys.curtain(sensor_id), depth=4)
        arrived: deque[tuple[int, SafetyCurtain]] = deque(maxlen=8)  # (receive time, curtain) not yet loaded
        world_sub = bus.subscribe(keys.sim_world, depth=1)
        map_sub = bus.subscribe(keys.static_map, depth=1)
        can_world = hasattr(device, "set_world")
        pending_faults = sorted(faults, key=lambda f: f.after_s)
        world: WorldState | None = None
        period_ns = int(device.frame_period_s * 1e9)
        next_ns = now_ns()
        last_health_ns = 0
        frames = 0
        overruns = 0
        window_start, window_frames, window_render_s = time.monotonic(), 0, 0.0
        settle_heap()
        if ready is not None:
            ready.set()
        log.info("driver %s up: %dx%d at %.0f fps, schedule %s", sensor_id, device.cols, device.rows, 1e9 / period_ns, core.config.schedule)
        while not shutdown.is_set():
            wait_s = max(0.0, (next_ns - now_ns()) / 1e9)
            for item in bus.poll(wait_s):
                if item.sub is curtain_sub:
                    if item.error is not None or not isinstance(item.message, SafetyCurtain):
                        core.curtains_rejected += 1
                        continue  # no valid curtain: the previous one ages and goes stale
                    arrived.append((item.recv_ns, item.message))
                elif item.sub is world_sub and can_world and isinstance(item.message, WorldState):
                    world = item.message  # the newest only; taken once per frame
                elif item.sub is map_sub and isinstance(item.message, StaticMap):
                    core.on_static_map(item.message)
                    log.info("static map: %d voxels of %.3f m", item.message.occupied_world.shape[0], item.message.voxel_m)
            t = now_ns()
            if t < next_ns:
                continue
            while pending_faults and (t - start_ns) / 1e9 >= pending_faults[0].after_s:
                f = pending_faults.pop(0)
                log.warning("injecting fault %s (factor %.2f) into %s", f.kind, f.factor, sensor_id)
                device.inject_fault(f.kind, factor=f.factor)  # type: ignore[attr-defined]
            t0 = time.perf_counter()
            # the frame whose exposure has just ended (a camera delivers a frame after its
            # exposure); it images the curtain that had arrived when that exposure began
            start = t - period_ns
            while arrived and arrived[0][0] <= start:
                core.on_curtain(arrived.popleft()[1])
            if world is not None:
                device.set_world(world)  # type: ignore[attr-defined]
                world = None
            out = core.step(start)
            window_render_s += time.perf_counter() - t0
            t = now_ns()
            if out.detection is not None:
                det_pub.put(out.detection.model_copy(update={"stamp_ns": t}))
            if out.frame is not None:
                frame_pub.put(out.frame.model_copy(update={"stamp_ns": t}))
            if out.health is not None or t - last_health_ns >= HEALTH_PERIOD_S * 1e9:
                health_pub.put(out.health if out.health is not None else core.health_message(t))
                last_health_ns = t
            frames += 1
            window_frames += 1
            next_ns += period_ns
            if t > next_ns:  # behind: drop the missed slots rather than burst
                overruns += 1
                next_ns = t
            elapsed = time.monotonic() - window_start
            if elapsed >= RATE_LOG_PERIOD_S:
                log.info(
                    "driver %s: %.1f fps (target %.0f), frame work %.1f ms mean, %d late frames, %d curtains rejected",
                    sensor_id, window_frames / elapsed, 1e9 / period_ns, 1e3 * window_render_s / max(1, window_frames), overruns, core.curtains_rejected,
                )
                window_start, window_frames, window_render_s, overruns = time.monotonic(), 0, 0.0, 0
            if max_frames is not None and frames >= max_frames:
                break
    return 0
