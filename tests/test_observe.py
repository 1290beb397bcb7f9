"""The observer's ground truth of a fixed planar curtain: when an actor first reaches it."""

from __future__ import annotations

import time

import numpy as np

from test_arbiter_support import detection

from common.config import load_cell
from common.messages import ArbiterState, IntrusionEvent, Shape, WorldState
from common.sensor import SensorModel
from deploy.observe import ATTRIBUTION_M, WORLD_SILENCE_S, Observer, _Plane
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
