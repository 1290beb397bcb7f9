"""The driver's logic, slot by slot: pick the curtain, submit it, receive the frame, detect, check health.

The device is driven through its seam (devices/base.py): ``DriverCore.submit(slot, start_ns,
now_ns)`` picks the slot's curtain and submits it before the slot's exposure;
``DriverCore.receive(slot, now_ns)`` takes its frame after the exposure and returns the messages
to publish: a Detection on every safety slot (empty or not: it is the sensor's heartbeat), a
sparse Frame for sweep and random frames, a decimated full image about once a second, and Health
when it changed; with ``publish_raw`` also a RawFrame of every slot (for recordings and the
replay device). ``refresh(now_ns)`` resubmits a newer curtain to submitted safety slots that have
not begun; ``step(start_ns)`` runs one slot on time (submit, then receive after its end), for
callers that step slot by slot. Inputs arrive through ``on_curtain`` (a SafetyCurtain),
``on_static_map`` and ``on_pose_estimate`` (the reconstructor's refined pose: adopted within the
cell's bound, a latched health fault beyond it; ``common.pose``). A device that can only play
back what it recorded (devices/replay.py) also dictates the schedule: its ``recorded_slots()``
replaces the scheduler.

Interleaved (``SensorConfig.interleave``): the planner sends one curtain per guarded robot
(``SafetyCurtain.robots == [r]``), the driver keeps the latest of each, and the safety slots
take the robots' curtains in turn (round robin over the guards, counted in safety slots
submitted, so a reference or sweep slot never skips a robot's turn). Each rule below then holds
per robot: the Detection of a slot names its turn's robot (``robots = [r]``, even with no
curtain), and a robot without a curtain of its own is reported uncovered on its turn with
``curtain_seq = -1``; a curtain naming anything but one guarded robot is rejected.

Fail closed: a malformed curtain is rejected (the previous one is kept and its age keeps
growing, so the arbiter stops when it is stale); with no curtain the laser images nothing and
the Detection carries ``curtain_seq = -1`` and every guarded robot as uncovered; a failed
reference check switches the laser off and every Detection from then on says
``healthy = false``; so does a tripped device interlock, which Health reports. A slot the device
did not image (no curtain in time, the camera dropped it) gives a Detection with ``missed`` set,
no hits and every guarded robot uncovered: it vouches for nothing. Pure logic: never imports
zenoh (node.py is the adapter).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import numpy as np

from common.config import Cell
from common.errors import ConfigError
from common.messages import Detection, Frame, Health, RawFrame, SafetyCurtain, SensorPoseEstimate, StaticMap
from common.pose import PoseBound
from common.runtime.api import RateLimitedLog
from common.sensor import SensorModel, pixels_above
from services.plc_driver.detect import StaticMapIndex, find_hits, static_depth_m
from services.plc_driver.devices.base import Device, DeviceFrame, missed_frame
from services.plc_driver.health import HealthState, ReferenceMonitor
from services.plc_driver.scheduler import Scheduler, Slot

log = logging.getLogger("plcsafe.plc_driver")

MAX_HITS = 20_000  # points per Detection (18 bytes each: well inside the 2 MB safety-message limit)


def check_reference_reachable(cell: Cell, sensor_id: str) -> None:
    """Raise ConfigError when the laser cannot reach the reference sheet in its columns (the
    eye-safety check could then never pass)."""
    cfg = cell.sensor(sensor_id)
    model = SensorModel.from_config(cfg)
    a, b = cfg.reference.columns
    if not (0 <= a < b <= model.width):
        raise ConfigError(cell.path, f"sensors[{sensor_id}].reference.columns", list(cfg.reference.columns), f"a column span [start, stop) within [0, {model.width})")
    ranges = cfg.reference.range_m / model.column_dirs_xz[a:b, 1]
    full = np.full(model.width, np.nan)
    full[a:b] = ranges
    reach = model.in_laser_fov(full)[a:b]
    if not reach.all():
        ok = np.flatnonzero(model.in_laser_fov(cfg.reference.range_m / model.column_dirs_xz[:, 1]))
        hint = f"e.g. [{ok[-1] + 1 - (b - a)}, {ok[-1] + 1}]" if ok.size >= b - a else "move the sheet further away"
        raise ConfigError(
            cell.path, f"sensors[{sensor_id}].reference.columns", list(cfg.reference.columns),
            f"columns the laser reaches at range_m = {cfg.reference.range_m} m within its {math.degrees(2 * model.laser_half_fov_rad):.0f} deg FOV ({hint})",
        )


def resample_columns(values: np.ndarray, cols: int) -> np.ndarray:
    """Full-resolution per-column ranges (W,) resampled to a device with cols columns (the same
    optics decimated by W / cols): linear between the two nearest full columns, NaN if either is."""
    w = values.shape[0]
    if cols == w:
        return values.astype(np.float64)
    d = w // cols
    p = (np.arange(cols) + 0.5) * d - 0.5
    lo = np.floor(p).astype(int)
    hi = np.minimum(lo + 1, w - 1)
    f = p - lo
    return (1 - f) * values[lo].astype(np.float64) + f * values[hi].astype(np.float64)


def resample_curtain(full_model: SensorModel, device_model: SensorModel, ranges_m: np.ndarray) -> np.ndarray:
    """A full-resolution curtain (W,) imaged by a decimated device: the beam angle is
    interpolated (not the range), so a curtain the galvo can follow at full resolution stays
    followable and within the laser FOV; then the range where that sheet crosses each device
    column's ray. NaN (laser off) where either neighbour is."""
    if device_model.width == full_model.width:
        return np.asarray(ranges_m, dtype=np.float64)
    angles = resample_columns(full_model.laser_angles_rad(np.asarray(ranges_m, dtype=np.float64)), device_model.width)
    return device_model.ranges_from_laser_angles(angles)


def resample_owners(owners: np.ndarray, cols: int) -> np.ndarray:
    """Owner per device column: the owner of the nearest full column (ties: the left one unless -1)."""
    w = owners.shape[0]
    if cols == w:
        return owners.astype(np.int16)
    d = w // cols
    p = (np.arange(cols) + 0.5) * d - 0.5
    lo = np.floor(p).astype(int)
    hi = np.minimum(lo + 1, w - 1)
    return np.where(owners[lo] >= 0, owners[lo], owners[hi]).astype(np.int16)


@dataclass(frozen=True)
class Submitted:
    """A slot as submitted: its plan, and for a safety slot the curtain it holds."""

    slot: Slot
    start_ns: int
    ranges_m: np.ndarray  # (W,) at the device's resolution, as submitted
    curtain: SafetyCurtain | None = None
    owners: np.ndarray | None = None
    turn: str = ""  # an interleaved sensor's safety slot: the robot whose curtain it images ('' otherwise)


@dataclass(frozen=True)
class _Loaded:
    """An accepted curtain at the device's resolution."""

    msg: SafetyCurtain
    ranges_m: np.ndarray
    owners: np.ndarray


@dataclass(frozen=True)
class StepOutput:
    """What one frame produced (None: nothing to publish of that kind)."""

    kind: str
    device_frame: DeviceFrame
    detection: Detection | None = None
    frame: Frame | None = None
    health: Health | None = None
    raw: RawFrame | None = None


class DriverCore:
    """One sensor's driver logic over a Device (see the module docstring)."""

    def __init__(
        self,
        cell: Cell,
        sensor_id: str,
        device: Device,
        *,
        seed: int = 0,
        start_ns: int = 0,
        image_decimation: int = 4,
        image_period_s: float = 1.0,
        check_reference: bool = True,
        publish_raw: bool = False,
    ):
        if check_reference:
            check_reference_reachable(cell, sensor_id)
        self.cell = cell
        self.sensor_id = sensor_id
        self.full_config = cell.sensor(sensor_id)
        self.full_model = SensorModel.from_config(self.full_config)
        self.device = device
        self.model = device.model
        self.config = getattr(device, "config", self.full_config)
        w_full = self.full_config.intrinsics.width
        a, b = self.full_config.reference.columns
        d = max(1, w_full // self.model.width)
        self.reference_columns = (a // d, min(self.model.width, max(a // d + 1, -(-b // d))))
        self.static_depth = static_depth_m(self.model, cell.static)
        self.noise_floor = self.config.noise_floor
        self.tolerance_m = cell.safety.position_uncertainty_m
        recorded = getattr(device, "recorded_slots", None)
        self.scheduler = recorded() if recorded is not None else Scheduler(self.config, self.model, seed=seed, start_ns=start_ns, reference_columns=self.reference_columns)
        self.publish_raw = publish_raw
        self._raw_seq = 0
        self.health = HealthState(laser_on=device.status(start_ns).laser_on)
        self.monitor = ReferenceMonitor(self.config.reference, self.noise_floor)
        self.curtain: SafetyCurtain | None = None  # the latest curtain accepted (of any turn)
        # the turns of the safety slots: one per guarded robot when interleaved, else one for all ('')
        self.turns: tuple[str, ...] = tuple(self.full_config.guards) if self.full_config.turns > 1 else ("",)
        self._loaded: dict[str, _Loaded] = {}  # per turn, its latest accepted curtain
        self._safety_slots = 0  # safety slots submitted: whose turn the next one is
        self.curtains_rejected = 0
        self.last_hits = None
        self._ratelog = RateLimitedLog(log)
        self.static_map: StaticMapIndex | None = None
        self.pose_bound = PoseBound.from_cell(cell, sensor_id)
        self.poses_rejected = 0
        self.frame_seq = 0
        self._det_seq = 0
        self._frame_msg_seq = 0
        self._health_seq = 0
        self._health_key: tuple | None = None
        self.image_decimation = image_decimation
        self.image_period_ns = int(image_period_s * 1e9)
        self._last_image_ns = -(1 << 62)
        self.period_ns = round(device.frame_period_s * 1e9)
        self.pending: dict[int, Submitted] = {}  # submitted slots not yet received
        self._next_slot = 0  # after the last slot submitted (step() numbers its slots from it)
        self.missed = 0  # slots the device did not image

    # ------------------------------------------------------------------ inputs

    def on_curtain(self, msg: SafetyCurtain) -> bool:
        """Take a new safety curtain; False (and kept the previous one) when it is unusable."""
        w = self.full_config.intrinsics.width
        reason = None
        if msg.sensor != self.sensor_id:
            reason = f"for sensor {msg.sensor!r}"
        elif msg.ranges_m.shape != (w,):
            reason = f"{msg.ranges_m.shape[0]} columns, expected {w}"
        elif np.any(np.isinf(msg.ranges_m)) or np.any(msg.ranges_m[np.isfinite(msg.ranges_m)] <= 0):
            reason = "ranges must be > 0 or NaN"
        elif len(self.turns) > 1 and (len(msg.robots) != 1 or msg.robots[0] not in self.turns):
            reason = f"for robots {list(msg.robots)}: an interleaved sensor's curtain holds one of {list(self.turns)}"
        turn = msg.robots[0] if len(self.turns) > 1 and reason is None else ""
        in_use = self._loaded.get(turn)
        if reason is None and in_use is not None and msg.stamp_ns < in_use.msg.stamp_ns:
            reason = "older than the curtain in use"
        if reason is not None:
            self.curtains_rejected += 1
            log.warning("rejected curtain seq %d (%d so far): %s", msg.seq, self.curtains_rejected, reason)
            return False
        self.curtain = msg
        self._loaded[turn] = _Loaded(msg, resample_curtain(self.full_model, self.model, msg.ranges_m), resample_owners(msg.owners, self.model.width))
        return True

    def on_static_map(self, msg: StaticMap) -> None:
        """Take the reconstructor's map of the static scene for the static discount."""
        self.static_map = StaticMapIndex(msg.occupied_world, msg.voxel_m)

    def on_pose_estimate(self, msg: SensorPoseEstimate) -> bool:
        """Take the reconstructor's refined pose of this sensor (``common.pose``). Within the
        cell's bound of the cell file's pose it is adopted: hits are taken to world through it
        and the configured static scene is cast from it (True). Beyond the bound it latches a
        pose health fault (Detections say unhealthy, the arbiter stops the guarded robots) and
        the pose in use stays. A malformed estimate is counted, logged and dropped."""
        verdict = self.pose_bound.judge(msg)
        if verdict.kind == "invalid":
            self.poses_rejected += 1
            log.warning("sensor %s: pose estimate seq %d dropped (%d so far): %s", self.sensor_id, msg.seq, self.poses_rejected, verdict.reason)
            return False
        if verdict.kind == "latched":
            log.warning("sensor %s: pose estimate of sweep %d (%.1f mm / %.2f deg) not adopted: pose fault latched until the driver restarts",
                        self.sensor_id, msg.sweep_id, verdict.translation_m * 1e3, verdict.rotation_deg)
            return False
        if verdict.kind == "fault":
            self.health.pose_fault = verdict.reason
            log.error("sensor %s: %s", self.sensor_id, verdict.reason)
            return False
        if np.array_equal(msg.world_from_sensor, self.model.world_from_sensor):
            return True  # the same estimate again (the reconstructor re-publishes it)
        self.model = self.device.model.with_pose(msg.world_from_sensor)
        self.static_depth = static_depth_m(self.model, self.cell.static)
        self.health.pose_offset = (round(verdict.translation_m, 4), round(verdict.rotation_deg, 3))
        log.info("sensor %s: adopted the refined pose of sweep %d: %.1f mm / %.3f deg from the cell file's (bound %.0f mm / %g deg; from %s)",
                 self.sensor_id, msg.sweep_id, verdict.translation_m * 1e3, verdict.rotation_deg,
                 self.pose_bound.max_m * 1e3, self.pose_bound.max_deg, ", ".join(msg.constraints))
        return True

    # ------------------------------------------------------------------ frames

    def submit(self, slot: int, start_ns: int, now_ns: int) -> bool:
        """Plan slot (its exposure begins at start_ns) and submit its curtain to the device at
        now_ns; False when the device refused it as late (the slot will come back missed).
        Every slot must be submitted, in order, late or not: the schedule advances with each."""
        plan = self.scheduler.next(start_ns)
        if plan.kind == "safety":
            turn = self.turns[self._safety_slots % len(self.turns)]
            self._safety_slots += 1
            c = self._loaded.get(turn)
            if c is None:  # no curtain (of this robot's) yet: the laser images nothing, the robot is uncovered
                sub = Submitted(plan, int(start_ns), np.full(self.model.width, np.nan), turn=turn)
            else:
                sub = Submitted(plan, int(start_ns), c.ranges_m, c.msg, c.owners, turn=turn)
        else:
            sub = Submitted(plan, int(start_ns), plan.ranges_m)
        ok = self.device.submit(slot, sub.ranges_m, start_ns, now_ns)
        self.pending[slot] = sub
        self._next_slot = max(self._next_slot, slot + 1)
        return ok

    def refresh(self, now_ns: int) -> None:
        """Resubmit the curtain in use of each submitted safety slot's turn to the slot when it
        holds an older one and has not begun (the device refuses those that have: they keep
        what they hold)."""
        for slot, sub in self.pending.items():
            c = self._loaded.get(sub.turn) if sub.slot.kind == "safety" else None
            if c is not None and sub.curtain is not c.msg and sub.start_ns >= now_ns:
                if self.device.submit(slot, c.ranges_m, sub.start_ns, now_ns):
                    self.pending[slot] = replace(sub, ranges_m=c.ranges_m, curtain=c.msg, owners=c.owners)

    def receive(self, slot: int, now_ns: int) -> StepOutput:
        """Receive a submitted slot's frame after its exposure and return what to publish.

        A safety slot waiting in the camera's buffer (another slot has ended since) whose
        curtain was already stale at its capture is not received but reported missed: imaged,
        it could only report the curtain stale, and skipping it catches the loop up (the live
        slot and the arbiter's detection deadline speak for that time)."""
        sub = self.pending.pop(slot)
        if sub.slot.kind == "safety" and now_ns - sub.start_ns >= 2 * self.period_ns and self._stale(sub):
            df = missed_frame(self.model, slot, sub.start_ns, "waited in the camera's buffer with a stale curtain: skipped to catch up",
                              sub.ranges_m, self.device.status(now_ns))
        else:
            df = self.device.receive(slot, sub.start_ns, now_ns)
        self.frame_seq += 1
        self._device_health(df)
        detection = frame = None
        if df.missed is not None:
            self.missed += 1
            self._ratelog.warning("missed", df.capture_ns, "sensor %s: %s slot %d not imaged: %s (%d so far)", self.sensor_id, sub.slot.kind, slot, df.missed, self.missed)
            if sub.slot.kind == "reference":
                getattr(self.scheduler, "reference_missed", lambda: None)()
        if sub.slot.kind == "safety":
            detection = self._detect(df, sub)
        elif sub.slot.kind == "reference" and df.missed is None:
            self._reference(df)
        if sub.slot.kind in ("sweep", "random") and df.missed is None:
            frame = self._frame(df, sub.slot)
        if df.missed is None and df.capture_ns - self._last_image_ns >= self.image_period_ns:
            self._last_image_ns = df.capture_ns
            frame = self._frame(df, sub.slot, with_image=True) if frame is None else frame.model_copy(update={"image": self._decimated(df.intensity), "decimation": self.image_decimation})
        health = None
        if self.health.key() != self._health_key:
            health = self.health_message(df.capture_ns)
        raw = self._raw(df, sub.slot) if self.publish_raw else None
        return StepOutput(sub.slot.kind, df, detection, frame, health, raw)

    def step(self, start_ns: int) -> StepOutput:
        """One slot on time (numbered after the last submitted): submitted at its start,
        received at its end."""
        slot = self._next_slot
        self.submit(slot, start_ns, start_ns)
        return self.receive(slot, start_ns + self.period_ns)

    def _stale(self, sub: Submitted) -> bool:
        """Was the slot's curtain older than the cell's ``curtain_max_age_s`` at its capture?"""
        capture_ns = sub.start_ns + 0.5 * (self.model.width - 1) * self.model.column_time_s * 1e9
        return sub.curtain is not None and capture_ns - sub.curtain.stamp_ns > self.cell.safety.curtain_max_age_s * 1e9

    def _device_health(self, df: DeviceFrame) -> None:
        """The device's own word: its laser state, and a galvo fault or tripped interlock as a
        latched fault (the driver switches the laser off too)."""
        h = self.health
        h.laser_on = self.device.status(df.capture_ns).laser_on
        if (df.interlock is not None or not df.galvo_ok) and h.fault is None:
            h.galvo_ok = h.galvo_ok and df.galvo_ok
            what = f"eye-safety interlock of the device: {df.interlock}" if df.interlock is not None else "the device reports a galvo fault"
            h.fault = f"{what}; laser off"
            self.device.set_laser(False)
            h.laser_on = False
            log.error("sensor %s: %s", self.sensor_id, h.fault)

    def _reference(self, df: DeviceFrame) -> None:
        if self.health.fault is not None:
            return  # latched; the laser is off
        result = self.monitor.check(df.intensity, self.reference_columns, self.health, df.capture_ns)
        if not result.ok:
            self.device.set_laser(False)
            self.health.laser_on = False
            log.error("sensor %s: %s", self.sensor_id, self.health.fault)

    def _detect(self, df: DeviceFrame, sub: Submitted) -> Detection:
        c = sub.curtain
        hits = find_hits(
            df.intensity, df.imaged_ranges_m, self.model, self.static_depth,
            noise_floor=self.noise_floor, tolerance_m=self.tolerance_m,
            ignore_columns=self.reference_columns, static_map=self.static_map,
        )
        self.last_hits = hits
        keep = slice(None)
        if hits.rows.size > MAX_HITS:  # stay far below the Detection size limit: every k-th hit
            keep = slice(None, None, -(-hits.rows.size // MAX_HITS))
            self._ratelog.warning("hit_cap", df.capture_ns, "frame %d: %d hits, publishing every %d-th", self.frame_seq, hits.rows.size, keep.step)
        # the robots this slot guards: its turn's on an interleaved sensor, else all of them
        guarded = [sub.turn] if sub.turn else list(self.full_config.guards)
        if c is None:
            robots: list[str] = [sub.turn] if sub.turn else []
            owners = np.zeros(0, dtype=np.int16)
            uncovered = list(guarded)
            seq, age = -1, df.capture_ns
            hits_owners = np.full(hits.rows[keep].size, -1, dtype=np.int16)
        else:
            robots = list(c.robots)
            owners = sub.owners
            hits_owners = owners[hits.cols[keep]].astype(np.int16)
            uncovered = list(c.flagged_robots)
            planned = np.isfinite(sub.ranges_m)
            a, b = self.reference_columns
            blind = planned & ~np.isfinite(df.imaged_ranges_m)
            blind[a:b] = planned[a:b]
            for o in np.unique(owners[blind]):
                if o >= 0 and robots[o] not in uncovered:
                    uncovered.append(robots[o])
            seq, age = c.seq, max(0, df.capture_ns - c.stamp_ns)
        if df.missed is not None:  # the slot guarded no one
            uncovered += [r for r in guarded if r not in uncovered]
        self._det_seq += 1
        return Detection(
            stamp_ns=df.capture_ns, seq=self._det_seq, sensor=self.sensor_id, device=self.device.kind, frame_seq=self.frame_seq,
            curtain_seq=seq, capture_ns=df.capture_ns, kind="safety",
            points_world=hits.points_world[keep].astype(np.float32), intensities=np.clip(hits.intensities[keep], 0, 1),
            owners=hits_owners, robots=robots, curtain_age_ns=int(age), shells=list(c.shells) if c is not None else [],
            healthy=self.health.healthy and (df.laser_on or df.missed is not None), galvo_clamped=df.clamped, uncovered_robots=uncovered,
            missed=df.missed,
        )

    def _frame(self, df: DeviceFrame, slot: Slot, with_image: bool = False) -> Frame:
        rows, cols = pixels_above(df.intensity, self.noise_floor)
        a, b = self.reference_columns
        keep = ((cols < a) | (cols >= b)) & np.isfinite(df.imaged_ranges_m[cols])
        rows, cols = rows[keep], cols[keep]
        self._frame_msg_seq += 1
        return Frame(
            stamp_ns=df.capture_ns, seq=self._frame_msg_seq, sensor=self.sensor_id, frame_seq=self.frame_seq,
            capture_ns=df.capture_ns, kind=slot.kind, rows=self.model.height, cols=self.model.width,
            ranges_m=df.imaged_ranges_m.astype(np.float32),
            pixel_rows=rows.astype(np.uint16), pixel_cols=cols.astype(np.uint16),
            pixel_intensities=df.intensity[rows, cols].astype(np.float32),
            sweep_id=slot.sweep_id, sweep_index=slot.sweep_index, sweep_size=slot.sweep_size,
            image=self._decimated(df.intensity) if with_image else None,
            decimation=self.image_decimation if with_image else 1,
        )

    def _raw(self, df: DeviceFrame, slot: Slot) -> RawFrame:
        """The frame as imaged: the pixels above the noise floor (all that detection reads), and
        on reference frames the reference columns in full (the check averages them, noise and
        all)."""
        rows, cols = pixels_above(df.intensity, self.noise_floor)
        a, b = self.reference_columns
        self._raw_seq += 1
        return RawFrame(
            stamp_ns=df.capture_ns, seq=self._raw_seq, sensor=self.sensor_id, frame_seq=self.frame_seq, kind=slot.kind,
            start_ns=df.start_ns, capture_ns=df.capture_ns, column_time_s=df.column_time_s,
            rows=self.model.height, cols=self.model.width,
            commanded_ranges_m=df.commanded_ranges_m, imaged_ranges_m=df.imaged_ranges_m,
            clamped=df.clamped, laser_on=df.laser_on, laser_power=min(1.0, max(0.0, df.laser_power)),
            threshold=self.noise_floor, pixel_rows=rows.astype(np.uint16), pixel_cols=cols.astype(np.uint16),
            pixel_intensities=df.intensity[rows, cols].astype(np.float32), reference_columns=[a, b],
            reference_strip=df.intensity[:, a:b].astype(np.float32) if slot.kind == "reference" and df.missed is None else None,
            sweep_id=slot.sweep_id, sweep_index=slot.sweep_index, sweep_size=slot.sweep_size,
            missed=df.missed, galvo_ok=df.galvo_ok, interlock=df.interlock,
        )

    def _decimated(self, intensity: np.ndarray) -> np.ndarray:
        d = self.image_decimation
        h, w = (intensity.shape[0] // d) * d, (intensity.shape[1] // d) * d
        return intensity[:h, :w].reshape(h // d, d, w // d, d).mean(axis=(1, 3), dtype=np.float32)

    def health_message(self, now_ns: int) -> Health:
        """The current Health (also remembers it as published)."""
        self._health_key = self.health.key()
        self._health_seq += 1
        h = self.health
        return Health(
            stamp_ns=int(now_ns), seq=self._health_seq, sensor=self.sensor_id, device=self.device.kind, laser_on=h.laser_on,
            laser_ok=h.laser_ok, galvo_ok=h.galvo_ok, last_reference_ns=h.last_reference_ns,
            fault=h.fault_text(), reference_intensity=h.reference_intensity,
            pose_offset_m=h.pose_offset[0], pose_offset_deg=h.pose_offset[1],
        )
