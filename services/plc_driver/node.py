"""The driver's Zenoh adapter: a wall-clock paced frame loop around DriverCore.

Subscribes to the sensor's curtains (the last few: each slot images the one that had arrived
when its exposure began), every snapshot of the simulated world (for the SimDevice) and the
reconstructor's static map (latest only). Publishes per frame: the Detection of every
safety frame on ``sensor/<id>/detections`` (SAFETY QoS), sparse sweep/random Frames and a
decimated full image about once a second on ``sensor/<id>/frame`` (BULK), and Health on
``sensor/<id>/health`` (STATE QoS) at 1 Hz and whenever it changes; with ``publish_raw`` also
every frame as imaged on ``sensor/<id>/raw`` (BULK: a recorder's copy, never worth a stall of
the loop; docs/recording.md). Liveliness: service ``plc_driver``, id = the sensor id.

Frames follow the camera's clock: a fixed grid of slots one frame period long. Each slot is
imaged once its exposure has ended, so its capture stamp (mid-exposure) lies in the past, as a
camera's would; messages are stamped at publication. A curtain that fails to decode (or has the
wrong type or sensor) is "no valid curtain": the previous one is kept and its age keeps growing,
so the arbiter stops when it goes stale.

When the loop falls behind (a frame took longer than a period, or the machine stalled), the
slots that ended meanwhile wait as a camera's buffers hold them, up to ``BACKLOG_FRAMES``, and
are imaged one after the other, each with the curtain that had arrived when its exposure began
and the simulated world of its own exposure (the SimDevice keeps the world's recent history);
older slots are dropped, the oldest first, as a camera overwrites its oldest buffer, and so is
a buffered slot whose curtain was already older than the cell's ``curtain_max_age_s`` (the
planner stalled too: imaged, it could only report the curtain stale). The newest slot is always
imaged, stale or not, and a gap in Detections is the arbiter's detection deadline's to judge. A
log line every 10 s reports the rate, late (imaged from the buffer) and dropped frames.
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
BACKLOG_FRAMES = 3  # ended slots held while the loop catches up (a camera's spare buffers)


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
    publish_raw: bool = False,
) -> int:
    """Run the driver for one sensor until shutdown (or max_frames); returns the exit code."""
    shutdown = shutdown or Shutdown(install=False)
    keys = cell.keys
    start_ns = now_ns()
    core = DriverCore(cell, sensor_id, device, seed=seed, start_ns=start_ns, publish_raw=publish_raw)
    with Bus(opts, keys, SERVICE, sensor_id, shutdown=shutdown) as bus:
        det_pub = bus.publisher(keys.detections(sensor_id), SAFETY)
        frame_pub = bus.publisher(keys.frame(sensor_id), BULK)
        health_pub = bus.publisher(keys.health(sensor_id), STATE)
        raw_pub = bus.publisher(keys.raw_frame(sensor_id), BULK) if publish_raw else None
        curtain_sub = bus.subscribe(keys.curtain(sensor_id), depth=4)
        arrived: deque[tuple[int, SafetyCurtain]] = deque(maxlen=8)  # (receive time, curtain) not yet loaded
        world_sub = bus.subscribe(keys.sim_world, depth=16)  # every snapshot: a late frame needs its own
        map_sub = bus.subscribe(keys.static_map, depth=1)
        can_world = hasattr(device, "set_world")
        pending_faults = sorted(faults, key=lambda f: f.after_s)
        period_ns = int(device.frame_period_s * 1e9)
        next_ns = now_ns()  # end of the next slot to image
        last_health_ns = 0
        frames = 0
        late = dropped = 0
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
                    device.set_world(item.message)  # type: ignore[attr-defined]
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
            behind = (t - next_ns) // period_ns  # slots that have also ended since
            if behind > BACKLOG_FRAMES:  # more than the camera holds: the oldest are gone
                dropped += behind - BACKLOG_FRAMES
                next_ns += (behind - BACKLOG_FRAMES) * period_ns
            if behind > 0:
                late += 1
            t0 = time.perf_counter()
            # the slot whose exposure has ended; it images the curtain that had arrived when that
            # exposure began
            start = next_ns - period_ns
            while arrived and arrived[0][0] <= start:
                core.on_curtain(arrived.popleft()[1])
            if behind > 0 and core.curtain_stale_at(start):
                # a buffered slot whose curtain was already stale could only report it so; the
                # live slot and the arbiter's detection deadline speak for that time
                dropped += 1
                next_ns += period_ns
                continue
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
            if raw_pub is not None and out.raw is not None:
                raw_pub.put(out.raw.model_copy(update={"stamp_ns": t}))
            frames += 1
            window_frames += 1
            next_ns += period_ns
            elapsed = time.monotonic() - window_start
            if elapsed >= RATE_LOG_PERIOD_S:
                log.info(
                    "driver %s: %.1f fps (target %.0f), frame work %.1f ms mean, %d late and %d dropped frames, %d curtains rejected",
                    sensor_id, window_frames / elapsed, 1e9 / period_ns, 1e3 * window_render_s / max(1, window_frames), late, dropped, core.curtains_rejected,
                )
                window_start, window_frames, window_render_s, late, dropped = time.monotonic(), 0, 0.0, 0, 0
            if max_frames is not None and frames >= max_frames:
                break
    return 0
