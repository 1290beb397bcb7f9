"""The PLC driver on the node runtime: a frame per slot of the camera's clock around DriverCore.

Subscribes to the sensor's curtains (the last few: each slot images the one that had arrived
when its exposure began) and the reconstructor's static map (latest only); the device declares
what it listens to itself (a :class:`SimDevice` the simulated world, hardware nothing).
Publishes per frame: the Detection of every safety frame on ``sensor/<id>/detections`` (SAFETY
QoS), sparse sweep/random Frames and a decimated full image about once a second on
``sensor/<id>/frame`` (BULK), and Health on ``sensor/<id>/health`` (STATE QoS) at 1 Hz and
whenever it changes; with ``publish_raw`` also every frame as imaged on ``sensor/<id>/raw`` (BULK:
a recorder's copy, never worth a stall of the loop; docs/recording.md). Liveliness: service
``plc_driver``, id = the sensor id.

Each turn (the end of a slot) submits the curtain of the slot that begins a period later and
receives the slot that ended; a curtain that arrives before a submitted slot begins replaces its
curtain (``DriverCore.refresh``). When to submit and receive is
:class:`services.plc_driver.slots.SlotClock`'s (pure, tested on their own); what the device did
with each slot (imaged, or missed and why) is the device's to say; messages are stamped at
publication. A curtain that fails to decode (or has the wrong type or sensor) is "no valid
curtain": the previous one is kept and its age keeps growing, so the arbiter stops when it goes
stale. A log line every 10 s reports the rate, late (received from the camera's buffer) and
missed slots.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from common.config import Cell
from common.messages import SafetyCurtain, SensorPoseEstimate, StaticMap
from common.runtime import Input, Liveliness, Outputs, QoS, Service, Timer, WallClock
from services.plc_driver.core import DriverCore
from services.plc_driver.devices.base import Device, FaultInjectable
from services.plc_driver.slots import SlotClock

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


class DriverService(Service):
    """One sensor's driver on the runtime: curtains and the static map in; detections, frames
    and health out, one frame per slot of the :class:`SlotClock`."""

    name = SERVICE

    def __init__(self, cell: Cell, sensor_id: str, device: Device, *, seed: int = 0, faults: tuple[FaultPlan, ...] = (),
                 max_frames: int | None = None, start_ns: int | None = None, publish_raw: bool = False):
        self._faulty = device if isinstance(device, FaultInjectable) else None
        if faults and self._faulty is None:
            raise ValueError(f"fault injection needs a simulated device, not {type(device).__name__}")
        self.cell, self.keys, self.sensor_id, self.node_id, self.device = cell, cell.keys, sensor_id, sensor_id, device
        self.start_ns = WallClock().now_ns() if start_ns is None else start_ns
        self.core = DriverCore(cell, sensor_id, device, seed=seed, start_ns=self.start_ns, publish_raw=publish_raw)
        self.faults = sorted(faults, key=lambda f: f.after_s)
        self.max_frames = max_frames
        self.slots = self._slot_grid(self.start_ns)
        self._missed = 0  # core.missed at the last rate line
        self.frames = 0
        self.last_health_ns = 0
        self._window = (self.start_ns, 0, 0.0)  # (start, frames, frame work s) of the rate line

    def inputs(self) -> list[Input | Liveliness]:
        k = self.keys
        return [
            # the last few, in order of arrival: each refreshes the submitted slots not yet begun
            Input(k.curtain(self.sensor_id), SafetyCurtain, self._curtain, depth=4),
            Input(k.static_map, StaticMap, self._static_map, depth=1),
            Input(k.pose(self.sensor_id), SensorPoseEstimate, self._pose, depth=4),
            *self.device.inputs(k),  # what the device itself listens to (a simulated one: the world)
        ]

    def timers(self) -> list[Timer]:
        timers = [Timer(self._frame, next_ns=lambda: self.slots.next_ns, name="frame"),
                  Timer(self._rate_line, period_s=RATE_LOG_PERIOD_S, name="rate log")]
        if self.faults:
            timers.append(Timer(self._fault, next_ns=lambda: self.start_ns + int(self.faults[0].after_s * 1e9) if self.faults else None, name="fault"))
        return timers

    def start(self, now_ns: int) -> Outputs:
        d = self.device
        log.info("driver %s up: %dx%d at %.0f fps, schedule %s", self.sensor_id, d.cols, d.rows, 1e9 / self.slots.period_ns, self.core.config.schedule)
        self.slots = self._slot_grid(now_ns)
        self._submit(now_ns)
        return []

    def _slot_grid(self, now_ns: int) -> SlotClock:
        """The grid from now: its first slot begins after the device's lead and half a period,
        so the first two are submitted in time (later ones about a period ahead, each turn)."""
        period_ns = round(self.device.frame_period_s * 1e9)
        return SlotClock(period_ns, now_ns + int(self.device.submit_lead_s * 1e9) + period_ns // 2)

    def on_invalid(self, inp: Input, key: str, reason: str, now_ns: int) -> Outputs:
        if inp.key == self.keys.curtain(self.sensor_id):
            self.core.curtains_rejected += 1  # no valid curtain: the previous one ages and goes stale
        elif inp.key == self.keys.pose(self.sensor_id):
            self.core.poses_rejected += 1  # the pose in use stays (the runtime logged why)
        return []

    def summary(self) -> str:
        return f"driver {self.sensor_id}: {self.frames} frames, {self.core.curtains_rejected} curtains rejected, {self.core.poses_rejected} pose estimates rejected"

    # ------------------------------------------------------------------ handlers

    def _curtain(self, msg: SafetyCurtain, now_ns: int) -> Outputs:
        if self.core.on_curtain(msg):
            self.core.refresh(now_ns)  # in force for the submitted slots that have not begun
        return []

    def _submit(self, now_ns: int) -> None:
        for slot in self.slots.to_submit(now_ns + int(self.device.submit_lead_s * 1e9)):
            self.core.submit(slot.seq, slot.start_ns, now_ns)

    def _static_map(self, msg: StaticMap, now_ns: int) -> Outputs:
        self.core.on_static_map(msg)
        log.info("static map: %d voxels of %.3f m", msg.occupied_world.shape[0], msg.voxel_m)
        return []

    def _pose(self, msg: SensorPoseEstimate, now_ns: int) -> Outputs:
        """A refined pose: judged by the core; a Health it changed goes out at once (before the
        next frame's Detection says unhealthy, so the arbiter's incident names the reason)."""
        before = self.core.health.key()
        self.core.on_pose_estimate(msg)
        if self.core.health.key() == before:
            return []
        t = self.ctx.now_ns()
        self.last_health_ns = t
        return [(self.keys.health(self.sensor_id), self.core.health_message(t), QoS.STATE)]

    def _fault(self, now_ns: int) -> Outputs:
        f = self.faults.pop(0)
        log.warning("injecting fault %s (factor %.2f) into %s", f.kind, f.factor, self.sensor_id)
        assert self._faulty is not None  # checked when the faults were given
        self._faulty.inject_fault(f.kind, factor=f.factor)
        return []

    def _frame(self, now_ns: int) -> Outputs:
        self._submit(now_ns)  # first: a submit is cheap and due before its slot begins
        slot = self.slots.due(now_ns)
        if slot is None:
            return []
        t0 = time.perf_counter()
        out = self.core.receive(slot.seq, now_ns)
        start, n, work_s = self._window
        self._window = (start, n + 1, work_s + time.perf_counter() - t0)
        t = self.ctx.now_ns()  # stamped at publication, after the frame's work
        k, outs = self.keys, []
        if out.detection is not None:
            outs.append((k.detections(self.sensor_id), out.detection.model_copy(update={"stamp_ns": t}), QoS.SAFETY))
        if out.frame is not None:
            outs.append((k.frame(self.sensor_id), out.frame.model_copy(update={"stamp_ns": t}), QoS.BULK))
        if out.health is not None or t - self.last_health_ns >= HEALTH_PERIOD_S * 1e9:
            outs.append((k.health(self.sensor_id), out.health if out.health is not None else self.core.health_message(t), QoS.STATE))
            self.last_health_ns = t
        if out.raw is not None:
            outs.append((k.raw_frame(self.sensor_id), out.raw.model_copy(update={"stamp_ns": t}), QoS.BULK))
        self.frames += 1
        if self.max_frames is not None and self.frames >= self.max_frames:
            self.ctx.request_stop()
        return outs

    def _rate_line(self, now_ns: int) -> Outputs:
        start, n, work_s = self._window
        elapsed_s = (now_ns - start) / 1e9
        if elapsed_s > 0:
            missed, self._missed = self.core.missed - self._missed, self.core.missed
            log.info(
                "driver %s: %.1f fps (target %.0f), frame work %.1f ms mean, %d late and %d missed slots, %d curtains rejected",
                self.sensor_id, n / elapsed_s, 1e9 / self.slots.period_ns, 1e3 * work_s / max(1, n), self.slots.take_late(), missed, self.core.curtains_rejected,
            )
        self._window = (now_ns, 0, 0.0)
        return []
