"""The observer's ground truth of a fixed planar curtain: when an actor first reaches it."""

from __future__ import annotations

import time

import numpy as np

from test_arbiter_support import detection

from common.config import load_cell
from common.messages import ArbiterState, IntrusionEvent, SafetyCurtain, Shape, WorldState
from common.sensor import SensorModel
from deploy.observe import ATTRIBUTION_M, WORLD_SILENCE_S, CurtainSlab, Observer, _Plane, curtain_entries
from deploy.report import match_trials, missed_intrusions

CELL = load_cell("testbed")
T0 = 1_800_000_000_000_000_000


def _world(t_ns: int, owner: str, xyz, r: float) -> WorldState:
    """A world snapshot at t_ns holding one actor: a sphere of radius r at xyz."""
    pose = np.eye(4)
    pose[:3, 3] = xyz
    ball = Shape(owner=owner, kind="sphere", world_from_shape=pose, size_m=[r, 0, 0], reflectance=0.5)
    return WorldState(stamp_ns=t_ns, seq=0, sim_time_ns=t_ns, robots=[], positions=[], shapes=[ball])


def _sphere_at(sensor: SensorModel, point_sensor, r=0.05) -> Shape:
    pose = np.eye(4)
    pose[:3, 3] = sensor.to_world(np.asarray([point_sensor], dtype=np.float64))[0]
    return Shape(owner="hand", kind="sphere", world_from_shape=pose, size_m=[r, 0, 0], reflectance=0.5)


def test_a_shape_touches_the_plane_only_within_its_slab_and_extent():
    sensor = SensorModel.from_config(CELL.sensor("plc-blue"))
    depth = 2.0
    ranges = depth / sensor.column_dirs_xz[:, 1]
    ranges[: sensor.width // 4] = np.nan  # a quarter of the columns unlit (outside the laser fan)
    plane = _Plane.of(sensor, ranges)
    assert plane is not None and abs(plane.depth_m - depth) < 1e-9
    half = plane.half_thickness_m
    assert not plane.touches(_sphere_at(sensor, (0.0, 0.0, depth - half - 0.06)))  # short of the slab
    assert plane.touches(_sphere_at(sensor, (0.0, 0.0, depth - half - 0.04)))  # its front reaches it
    assert plane.touches(_sphere_at(sensor, (0.0, 0.0, depth)))
    assert not plane.touches(_sphere_at(sensor, (0.0, 0.0, depth + half + 0.06)))  # beyond it
    lit_x = depth * np.tan(np.arctan2(sensor.column_dirs_xz[-1, 0], sensor.column_dirs_xz[-1, 1])) * 0.9
    unlit_x = depth * np.tan(np.arctan2(sensor.column_dirs_xz[0, 0], sensor.column_dirs_xz[0, 1])) * 0.9
    assert plane.touches(_sphere_at(sensor, (lit_x, 0.0, depth)))
    assert not plane.touches(_sphere_at(sensor, (unlit_x, 0.0, depth)))  # where no curtain is
    assert not plane.touches(_sphere_at(sensor, (0.0, depth * 2.0, depth)))  # above the camera's rows
    assert _Plane.of(sensor, np.full(sensor.width, np.nan)) is None


def test_hits_are_attributed_with_the_world_of_their_frames_capture_time():
    """On a loaded machine a Detection can arrive before the world snapshot of its capture time:
    the observer waits for it instead of attributing the hits with an older one (a walker
    0.3 m further back there: his true stop would count as false)."""
    t0 = T0
    obs = Observer(CELL, None)

    def world(t_ns: int, x: float) -> WorldState:
        return _world(t_ns, "walker", (x, 1.5, 1.2), 0.1)

    obs._worlds.append(world(t0, 1.0))
    det = detection("plc-blue", 1, t0 + 101_000_000, [(1.3, 1.5, 1.2)])  # captured at t0 + 100 ms, on the walker there
    obs._pending.append((det, time.time_ns()))
    obs._attribute_pending()
    assert "plc-blue" not in obs.rec.detections  # the world has not reached its capture time
    obs._worlds.append(world(t0 + 100_000_000, 1.3))
    obs._attribute_pending()
    assert obs.rec.detections["plc-blue"][0].actor_hits == {"walker": 1}
    # the world may lag far behind the Detections (lower priority; the observer itself seconds
    # behind): however long ago it arrived, a Detection waits for the world of its capture time...
    ahead = detection("plc-blue", 2, t0 + 901_000_000, [(5.0, 5.0, 1.0)])
    obs._pending.append((ahead, time.time_ns() - 5_000_000_000))
    obs._attribute_pending()
    assert len(obs.rec.detections["plc-blue"]) == 1
    # ...until the Detections run WORLD_SILENCE_S ahead of the worlds (the simulator stopped):
    # then they are recorded with the nearest world there is
    later = detection("plc-blue", 3, t0 + 100_000_000 + int((WORLD_SILENCE_S + 0.1) * 1e9), [(5.0, 5.0, 1.0)])
    obs._pending.append((later, time.time_ns()))
    obs._attribute_pending()
    assert [d.actor_hits for d in obs.rec.detections["plc-blue"]] == [{"walker": 1}, {}, {}]


def test_hits_on_a_fast_object_are_attributed_between_two_world_snapshots():
    """Under load the simulator skips world ticks: a thrown object flies 0.3 m between two
    snapshots 80 ms apart, and its hit, captured halfway, lies 0.14 m from its surface in
    both. Moved to the capture time, it lies on it."""
    t0 = T0
    obs = Observer(CELL, None)
    obs._worlds.extend([_world(t0, "lego", (6.0, 2.0, 1.3), 0.02), _world(t0 + 80_000_000, "lego", (6.32, 2.0, 1.3), 0.02)])
    hit = (6.16, 2.0, 1.3)
    assert 0.16 - 0.02 > ATTRIBUTION_M  # too far from the object in either snapshot
    shapes = obs._shapes_at(t0 + 40_000_000)
    assert np.allclose(shapes[0].world_from_shape[:3, 3], hit)
    det = detection("plc-red", 1, t0 + 41_000_000, [hit])  # captured at t0 + 40 ms
    obs._pending.append((det, time.time_ns()))
    obs._attribute_pending()
    assert obs.rec.detections["plc-red"][0].actor_hits == {"lego": 1}


def test_arbiter_states_are_recorded_at_their_publication_not_their_arrival():
    """The observer shares the machine: after a stall of its own, a second of messages arrives
    at once. A stop the arbiter published before an intrusion, received after it, still means
    the robot was stopped when the actor came in: that intrusion is not a missed one."""
    obs = Observer(CELL, None)
    ms = 1_000_000
    robots = ["gp4-a1", "gp4-a2"]

    def state(t_ns: int, s: str) -> ArbiterState:
        return ArbiterState(stamp_ns=t_ns, seq=0, robots=robots, states=[s, s], causes=["", ""] if s == "RUNNING" else ["curtain_stale"] * 2)

    obs.record(state(T0, "RUNNING"), T0 + 1 * ms)
    intrusion = IntrusionEvent(stamp_ns=T0 + 400 * ms, seq=0, actor="hand", robot="gp4-a1", intrusion_ns=T0 + 400 * ms, point_world=[0, 0, 0])
    # the arbiter stopped both robots at 200 ms (a stale curtain); the observer stalled and
    # got that state, and the intrusion, only at 1.2 s
    obs.record(state(T0 + 200 * ms, "STOPPED"), T0 + 1200 * ms)
    obs.record(intrusion, T0 + 1200 * ms)
    assert [t for t, _ in obs.rec.states] == [T0, T0 + 200 * ms]
    obs.rec.actor_kinds["hand"] = "hand"
    trials, unmatched = match_trials(obs.rec)
    assert trials == [] and [e.actor for e in unmatched] == ["hand"]
    assert missed_intrusions(obs.rec, unmatched) == []
    # had it been running at the intrusion, no stop answering it is a missed intrusion
    obs.rec.states = [(T0, dict.fromkeys(robots, "RUNNING")), (T0 + 600 * ms, dict.fromkeys(robots, "STOPPED"))]
    assert [e.actor for e in missed_intrusions(obs.rec, unmatched)] == ["hand"]


# --------------------------------------------------------------------------- the paper's instant


def _box_at(sensor: SensorModel, point_sensor, size=(0.08, 0.08, 0.2), owner="hand") -> Shape:
    pose = np.eye(4)
    pose[:3, :3] = sensor.world_from_sensor[:3, :3]  # axis-aligned in the sensor frame
    pose[:3, 3] = sensor.to_world(np.asarray([point_sensor], dtype=np.float64))[0]
    return Shape(owner=owner, kind="box", world_from_shape=pose, size_m=list(size), reflectance=0.5)


def curtain_msg(sensor_id: str, seq: int, ranges_m: np.ndarray, owners: np.ndarray | None = None) -> SafetyCurtain:
    robots = list(CELL.sensor(sensor_id).guards)
    return SafetyCurtain(stamp_ns=T0, seq=seq, sensor=sensor_id, ranges_m=np.asarray(ranges_m, dtype=np.float32),
                         owners=np.zeros(len(ranges_m), dtype=np.int16) if owners is None else np.asarray(owners, dtype=np.int16),
                         robots=robots, joint_stamps_ns=[T0] * len(robots),
                         margin_m=0.3, plan_ns=1000, feasible=True)


def _bent_curtain(sensor: SensorModel) -> np.ndarray:
    """A dynamic-looking curtain: depth 2.0 m on the left half of the columns, 2.6 m on the right."""
    depth = np.where(np.arange(sensor.width) < sensor.width // 2, 2.0, 2.6)
    return depth / sensor.column_dirs_xz[:, 1]


def test_the_slab_holds_what_reaches_into_the_lit_thickness_of_each_column():
    sensor = SensorModel.from_config(CELL.sensor("plc-blue"))
    slab = CurtainSlab.of(sensor, _bent_curtain(sensor))
    half_2 = 0.5 * float(sensor.thickness_m(2.0))
    left_x = -0.3  # in the 2.0 m half of the columns (x < 0 at depth 2: left of the optical axis)
    right_x = 0.25
    assert abs(float(sensor.fx * left_x / 2.0 + sensor.cx) - sensor.width // 2) > 20  # well inside each half
    r = 0.05
    assert not slab.contains(_sphere_at(sensor, (left_x, 0.0, 2.0 - half_2 - r - 0.005), r), hidden_too=True)  # short of it
    # its far side is in, but that faces away from the laser and the camera: no sensor sees it
    assert slab.contains(_sphere_at(sensor, (left_x, 0.0, 2.0 - half_2 - r + 0.005), r), hidden_too=True)
    assert not slab.contains(_sphere_at(sensor, (left_x, 0.0, 2.0 - half_2 - r + 0.005), r))
    assert not slab.contains(_sphere_at(sensor, (left_x, 0.0, 2.0 - half_2 - 0.01), r))
    assert slab.contains(_sphere_at(sensor, (left_x, 0.0, 2.0 - half_2 + 0.005), r))  # its rim, in sight, is in
    assert slab.contains(_sphere_at(sensor, (left_x, 0.0, 2.0 + half_2 + r - 0.005), r))  # its near side still is
    assert not slab.contains(_sphere_at(sensor, (left_x, 0.0, 2.0 + half_2 + r + 0.005), r))  # through it
    # the same depth is in front of the curtain in the other half: the slab follows each column
    assert not slab.contains(_sphere_at(sensor, (right_x * 2.0 / 2.6, 0.0, 2.0), r))
    assert slab.contains(_sphere_at(sensor, (right_x, 0.0, 2.6), r))
    # a box much thicker than the slab, straddling it with no sample inside: still in it
    big = _box_at(sensor, (left_x, 0.0, 2.0), size=(0.2, 0.2, 1.0))
    assert slab.contains(big)
    # outside the camera's rows, or where the laser is off: nothing is lit
    assert not slab.contains(_sphere_at(sensor, (left_x, 4.0, 2.0), r))
    dark = _bent_curtain(sensor)
    dark[: sensor.width // 2] = np.nan
    assert not CurtainSlab.of(sensor, dark).contains(_sphere_at(sensor, (left_x, 0.0, 2.0), r))


def test_an_entry_is_the_first_instant_in_the_curtain_in_force_bisected_between_snapshots():
    """A hand moving along the optical axis at 1 m/s through a 2.0 m plane: it enters when its
    front reaches the slab's near face, which lies between two 10 ms world snapshots; the curtain
    in force is that of the frame exposing then (the frame before had none)."""
    sensor = SensorModel.from_config(CELL.sensor("plc-blue"))
    r, speed = 0.05, 1.0
    half = 0.5 * float(sensor.thickness_m(2.0))
    z0 = 1.5
    t_entry_s = (2.0 - half - r - z0) / speed  # its hidden far side; its rim in sight ~r / speed later

    def snapshot(t_s: float) -> tuple[int, list[Shape]]:
        return T0 + int(t_s * 1e9), [_sphere_at(sensor, (0.0, 0.0, z0 + speed * t_s), r)]

    worlds = [snapshot(k * 0.01) for k in range(80)]
    plane = 2.0 / sensor.column_dirs_xz[:, 1]
    slabs = {7: CurtainSlab.of(sensor, plane)}
    frames = [(T0, -1), (T0 + int(0.1e9), 7)]  # no curtain for the first 100 ms
    entries = curtain_entries(worlds, frames, slabs.get, hidden_too=True)
    assert list(entries) == ["hand"]
    (t_ns,) = entries["hand"]
    assert abs((t_ns - T0) / 1e9 - t_entry_s) < 0.002
    (t_seen,) = curtain_entries(worlds, frames, slabs.get)["hand"]
    assert 0.8 * r / speed < (t_seen - t_ns) / 1e9 < 1.05 * r / speed
    # the same hand while no curtain is in force enters when the first one is
    late = [(T0, -1), (T0 + int(0.45e9), 7)]
    (t_late,) = curtain_entries(worlds, late, slabs.get, hidden_too=True)["hand"]
    assert abs((t_late - T0) / 1e9 - 0.45) < 0.001
    # the observer builds the same from what it received
    obs = Observer(CELL, None)
    for t, shapes in worlds:
        obs.record(WorldState(stamp_ns=t, seq=0, sim_time_ns=t, robots=[], positions=[], shapes=shapes), t)
    half_frame = int(0.5 * sensor.frame_period_s * 1e9)
    # the curtain's first 200 columns guard gp4-a1, the rest (the hand's, near the image centre) gp4-a2
    owners = np.where(np.arange(sensor.width) < 200, 0, 1)
    obs.record(curtain_msg("plc-blue", 7, plane, owners), T0)
    obs.record(detection("plc-blue", 1, T0 + 101_000_000 + half_frame, [], curtain_seq=7), T0)  # captured 1 ms before
    # entries are searched around the actor's ground-truth intrusions only
    assert obs.curtain_entries() == {"plc-blue": {}}
    obs.record(IntrusionEvent(stamp_ns=T0, seq=0, actor="hand", robot="gp4-a2", intrusion_ns=T0 + int(0.6e9), point_world=[0, 0, 0]), T0)
    entries = obs.curtain_entries()["plc-blue"]["hand"]
    assert entries == [t_seen]
    assert obs.rec.robot_curtain_entries["plc-blue"] == {"gp4-a2": {"hand": [t_seen]}}
