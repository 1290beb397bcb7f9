"""The accuracy experiment replayed in one process, frame by frame: why an object was missed.

``plcsafe bench accuracy --replay`` runs the same scenarios as the live benchmark, but with no
router and no processes: the simulator (``SimCore``) steps one camera period at a time, the
planner plans each safety curtain from the joints at that instant for the frame's mid-exposure,
and the driver's own logic (``DriverCore``: the cell's schedule of safety, sweep and reference
slots, the detection) images it on a ``SimDevice``. Nothing is late and no frame is dropped, so
the figures are what the sensor achieves when every slot of the schedule is kept: the live
benchmark's count can only be lower (a slot its processes could not keep on this machine is
lost), never higher, except by the noise of the image.

A second device, without noise or ambient light, images the same curtains over the same world:
its returns say where each object was inside a slab, and how bright, whatever the threshold.
Per actor:

- ``frames_lit``: frames (of any slot kind) where the object returned light;
- ``safety_frames_lit``: of those, safety frames (the only ones the arbiter sees);
- ``peak_return``: the brightest noiseless return of the object in a safety frame;
- ``hit_frames``: safety frames with hits on it (detected = at least one);
- ``sides``: where its centre was, frame by frame, against the curtain imaged in its column:
  ``F`` in front of the slab (towards the sensor), ``B`` behind it, ``S`` in it, ``-`` in no
  imaged column (laser off, or out of the image), runs collapsed (``"-FB"``: came in from the
  side, then crossed from front to back);
- ``why`` for a missed one: ``"slipped between frames"`` (it went from in front of the curtain
  to behind it between two frames, never lit), ``"entered behind the curtain"`` (it came into
  the imaged columns already behind the curtain: through a face of the grown hull the sensor
  does not see, docs/curtain_planner.md), ``"never behind the curtain"`` (it did not cross it),
  ``"only in non-safety slots"`` (a sweep or reference frame was imaged while it was lit),
  ``"below the noise floor"`` (its return never exceeded the floor above the ambient level), or
  ``"lost in the noise"`` (bright enough in the noiseless image, but no pixel crossed the floor).

Hits and returns are attributed to actors as the live observer does
(``deploy.observe.attributed``: within ``ATTRIBUTION_M`` of the actor's surface), with the world
of the frame's mid-exposure. The robots always hold a permit:
this replays detection, not stopping.
"""

from __future__ import annotations

import itertools
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from common.config import load_cell
from common.sensor import SensorModel, pixels_above
from common.signing import SigningKey, sign_permit
from deploy.observe import actor_kinds, attributed
from services.curtain_planner.core import JointSample, curtain_message, planners_for
from services.plc_driver.core import DriverCore
from services.plc_driver.devices.sim import SimDevice
from services.testbed_sim.core import SimCore
from services.testbed_sim.scenario import parse_scenario

PERMIT_S = 10.0  # the robots' permit in the replay: always valid


def _track_sides(stats: dict[str, dict], shapes: list, model: SensorModel, imaged_ranges_m: np.ndarray) -> None:
    """Append each actor's side of the imaged curtain (see the module docstring) to its ``sides``
    (an actor of several shapes by its first one: a person by the first of its parts)."""
    done = set()
    for shape in shapes:
        s = stats.get(shape.owner)
        if s is None or shape.owner in done:
            continue
        done.add(shape.owner)
        x, _, z = model.to_sensor(np.asarray(shape.world_from_shape)[:3, 3][None])[0]
        col = int(round(model.fx * x / z + model.cx)) if z > 0 else -1
        side = "-"
        if 0 <= col < model.width and np.isfinite(imaged_ranges_m[col]):
            zc = imaged_ranges_m[col] * model.column_dirs_xz[col, 1]
            half = 0.5 * float(model.thickness_m(zc))
            side = "F" if z < zc - half else "B" if z > zc + half else "S"
        if not s["sides"].endswith(side):
            s["sides"] += side


def replay(cell_path: str | Path, scenario_text: str, sensor: str, *, decimate: int = 1, seed: int = 0) -> dict[str, Any]:
    """Replay a scenario for one sensor; returns ``{"safety_frames_hz", "actors": {id: {...}}}``."""
    cell = load_cell(cell_path)
    data = tomllib.loads(scenario_text)
    scenario = parse_scenario(data)
    cfg = cell.sensor(sensor)
    full = SensorModel.from_config(cfg)
    device = SimDevice(full, cell, seed=seed, decimate=decimate)
    clean = SimDevice(full, cell, seed=seed, decimate=decimate, noise_sigma=0.0, ambient=0.0)
    driver = DriverCore(cell, sensor, device, seed=seed, start_ns=0)
    planners = planners_for(cell, sensor)  # one per guarded robot on an interleaved sensor
    key = SigningKey.generate()  # the replay's own arbiter key: its robots trust only it
    core = SimCore(cell, scenario, start_ns=0, trusted=key.keyring())
    permit_seq = itertools.count(1)
    stats = {a: {"kind": k, "frames_lit": 0, "safety_frames_lit": 0, "peak_return": 0.0, "hit_frames": 0, "sides": ""} for a, k in actor_kinds(data).items()}
    period_ns = int(round(1e9 / cfg.fps))
    half_ns = period_ns // 2
    end_ns = int(scenario.duration_s * 1e9)
    model = device.model
    seq = safety = 0

    def world_at(t_ns: int):
        for rid in core.robot_ids:  # the robots keep moving: this replays detection, not stopping
            permit = sign_permit(key, cell.name, stamp_ns=t_ns, seq=next(permit_seq), robot=rid, allowed=True, reason="", valid_until_ns=t_ns + int(PERMIT_S * 1e9))
            core.on_permit(rid, permit, t_ns)
        core.step(t_ns)
        return core.world_state(seq)

    for dev in (device, clean):
        dev.set_world(world_at(0))
    t = 0
    while t < end_ns:
        joints = {}
        for rid in cfg.guards:
            j = core.joint_state(rid, seq)
            joints[rid] = JointSample(tuple(j.names), np.asarray(j.position), np.asarray(j.velocity), t)
        for planner in planners:
            driver.on_curtain(curtain_message(sensor, planner.plan(joints, t, target_capture_ns=t + half_ns), seq, t))
        mid = world_at(t + half_ns)
        last = world_at(t + period_ns)
        for w in (mid, last):
            device.set_world(w)
            clean.set_world(w)
        out = driver.step(t)
        df = out.device_frame
        lit = clean.image(df.commanded_ranges_m, t)
        shapes = list(mid.shapes)
        rows, cols = pixels_above(lit.intensity, 0.0)
        points = model.to_world(model.pixel_points_sensor(rows, cols, lit.imaged_ranges_m)) if rows.size else np.zeros((0, 3))
        _track_sides(stats, shapes, model, lit.imaged_ranges_m)
        for actor, mask in attributed(points, shapes).items():
            s = stats[actor]
            s["frames_lit"] += 1
            if out.kind == "safety":
                s["safety_frames_lit"] += 1
                s["peak_return"] = max(s["peak_return"], float(lit.intensity[rows[mask], cols[mask]].max()))
        if out.detection is not None:
            safety += 1
            for actor in attributed(np.asarray(out.detection.points_world, dtype=np.float64), shapes):
                stats[actor]["hit_frames"] += 1
        t += period_ns
        seq += 1
    floor = cfg.noise_floor - device.ambient
    for s in stats.values():
        s["peak_return"] = round(s["peak_return"], 4)
        if s["hit_frames"]:
            s["why"] = None
        elif not s["frames_lit"]:
            sides = s["sides"].replace("-", "")
            s["why"] = ("slipped between frames" if "FB" in sides else "entered behind the curtain" if sides.startswith("B") else "never behind the curtain")
        elif not s["safety_frames_lit"]:
            s["why"] = "only in non-safety slots"
        elif s["peak_return"] <= floor:
            s["why"] = "below the noise floor"
        else:
            s["why"] = "lost in the noise"
    return {"safety_frames_hz": round(safety / (t / 1e9), 2) if t else 0.0, "actors": stats}


def replay_result(run: dict[str, Any], kind: str) -> dict[str, Any]:
    """The accuracy benchmark's entry for one object kind from a replay."""
    actors = {a: s for a, s in run["actors"].items() if s["kind"] == kind}
    single = [a for a, s in actors.items() if s["safety_frames_lit"] == 1]
    return {
        "detected": sum(1 for s in actors.values() if s["hit_frames"]),
        "trials": len(actors),
        "safety_frames_hz": run["safety_frames_hz"],
        "missed": [a for a, s in actors.items() if not s["hit_frames"]],
        "why_missed": {a: s["why"] for a, s in actors.items() if not s["hit_frames"]},
        "in_one_safety_frame_only": len(single),
        "per_actor": actors,
    }

