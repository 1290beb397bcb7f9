"""testbed_sim core: permits, stopping, trajectories, determinism, actors, intrusion ground truth.

No network: the core is stepped in simulated time.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.distance import cdist

from common.config import load_cell
from common.messages import Permit, encode
from common.signing import SigningKey, next_seq, sign_permit
from services.testbed_sim import actors as act
from services.testbed_sim.core import SimCore, build_trajectory, protective_distance_m
from services.testbed_sim.scenario import parse_scenario

MS = 1_000_000
S = 1_000_000_000


@pytest.fixture(scope="module")
def cell():
    return load_cell("testbed")


@pytest.fixture(scope="module")
def empty():
    return parse_scenario({"seed": 0, "duration_s": 10.0})


ARBITER_KEY = SigningKey.generate()  # the test arbiter's key: the cores below trust it
_seq = [0]


def make_core(cell, scenario, *args, **kw) -> SimCore:
    """A SimCore whose robots trust ARBITER_KEY."""
    return SimCore(cell, scenario, *args, trusted=ARBITER_KEY.keyring(), **kw)


def permit(robot: str, t_ns: int, *, allowed: bool = True, validity_ns: int = 60 * MS, stamp_ns: int | None = None) -> Permit:
    """A permit signed by ARBITER_KEY with a sequence never used before."""
    _seq[0] = next_seq(_seq[0], t_ns)
    stamp = t_ns if stamp_ns is None else stamp_ns
    return sign_permit(ARBITER_KEY, "testbed", stamp_ns=stamp, seq=_seq[0], robot=robot, allowed=allowed,
                       reason="" if allowed else "test", valid_until_ns=stamp + validity_ns)


def feed(core: SimCore, until_ns: int, *, period_ns: int = 20 * MS, step_ns: int = 5 * MS, robots=None) -> int:
    """Send permits every period_ns to robots while stepping to until_ns; returns the last arrival."""
    robots = core.robot_ids if robots is None else robots
    last = core.t_ns
    t = core.t_ns
    next_permit = t
    while t < until_ns:
        t = min(t + step_ns, until_ns)
        if t >= next_permit:
            for rid in robots:
                core.on_permit(rid, permit(rid, t), t)
            last = t
            next_permit = t + period_ns
        core.step(t)
    return last


# --------------------------------------------------------------------------- permits and stopping


def test_never_moves_at_start_up_without_a_permit(cell, empty):
    core = make_core(cell, empty)
    q0 = {rid: rc.joints()[0].copy() for rid, rc in core.robots.items()}
    for k in range(1, 201):
        core.step(k * 10 * MS)
        for rid, rc in core.robots.items():
            assert rc.mode == "stopped"
            np.testing.assert_array_equal(rc.joints()[0], q0[rid])
            assert rc.speed_mps() == 0.0


def test_stops_within_stopping_time_after_permits_stop(cell, empty):
    core = make_core(cell, empty)
    last = feed(core, 2 * S)
    rc = core.robots["gp4-a1"]
    assert rc.mode == "moving" and rc.rate == pytest.approx(1.0)
    timeout_ns = int(cell.safety.permit_timeout_s * S)
    validity_ns = 60 * MS
    lapse = last + min(timeout_ns, validity_ns)
    stop_ns = int(cell.stopping_time_s("gp4-a1") * S)
    q_prev = rc.joints()[0]
    while core.t_ns < lapse + stop_ns + 200 * MS:
        core.advance(0.005)
    changes = [c for c in rc.changes if c.t_ns > last]
    assert [c.mode for c in changes] == ["stopping", "stopped"]
    assert changes[0].t_ns == lapse  # the stop starts the instant the permit lapses
    assert changes[1].t_ns <= lapse + stop_ns
    # It decelerated rather than halting: from full speed the ramp takes the whole stopping time.
    assert changes[1].t_ns >= lapse + 0.95 * stop_ns
    q_rest = rc.joints()[0]
    core.advance(1.0)
    np.testing.assert_array_equal(rc.joints()[0], q_rest)
    assert not np.array_equal(q_prev, q_rest)


def test_timeout_applies_even_to_a_long_validity(cell, empty):
    core = make_core(cell, empty, permit_timeout_s=0.1)
    core.on_permit("gp4-b1", permit("gp4-b1", 0, validity_ns=10 * S), 0)
    core.step(99 * MS)
    assert core.robots["gp4-b1"].mode == "moving"
    core.step(101 * MS)
    assert core.robots["gp4-b1"].mode == "stopping"
    assert core.robots["gp4-b1"].changes[-1].t_ns == 100 * MS


def test_stop_permit_and_malformed_permit_stop_at_once(cell, empty):
    core = make_core(cell, empty)
    feed(core, 1 * S)
    t = core.t_ns
    core.on_permit("gp4-a1", permit("gp4-a1", t, allowed=False), t)
    core.on_bad_permit("gp4-a2", t)
    assert not core.on_permit("gp4-b1", permit("gp4-a1", t), t)  # a permit naming another robot
    for rid in ("gp4-a1", "gp4-a2", "gp4-b1"):
        assert core.robots[rid].mode == "stopping"
        assert core.robots[rid].changes[-1].t_ns == t
    assert core.robots["gp4-b2"].mode == "moving"


def test_already_void_permit_does_not_start(cell, empty):
    core = make_core(cell, empty)
    core.step(1 * S)
    s0 = core.robots["gp4-a1"].s
    assert not core.on_permit("gp4-a1", permit("gp4-a1", S, stamp_ns=0, validity_ns=S - 1), S)
    core.step(2 * S)
    assert core.robots["gp4-a1"].mode == "stopped" and core.robots["gp4-a1"].s == s0


def test_resumes_when_permitted_again(cell, empty):
    core = make_core(cell, empty)
    last = feed(core, 1 * S)
    core.step(last + 600 * MS)
    rc = core.robots["gp4-a1"]
    assert rc.mode == "stopped"
    s_rest = rc.s
    feed(core, core.t_ns + 1 * S)
    assert rc.mode == "moving" and rc.rate == pytest.approx(1.0)
    assert rc.s != s_rest


events = st.lists(
    st.tuples(
        st.integers(min_value=1, max_value=300),  # ms since the previous event
        st.sampled_from(["allow", "stop", "bad"]),
        st.integers(min_value=0, max_value=400),  # validity, ms
    ),
    max_size=25,
)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(events=events)
def test_property_moves_only_while_or_just_after_a_valid_permit(cell, empty, events):
    """Between any two steps, the path advances only if the robot held a valid permit no longer
    than the stopping time before: it never moves without one, and stops within the stopping time."""
    core = make_core(cell, empty, permit_timeout_s=0.1)
    rc = core.robots["gp4-a1"]
    stop_ns = int(cell.stopping_time_s("gp4-a1") * S)
    t = 0
    last_permitted_ns = None  # last instant the robot held a valid permit
    schedule = []
    for gap_ms, kind, validity_ms in events:
        t += gap_ms * MS
        schedule.append((t, kind, validity_ms * MS))
    steps = sorted(set(range(0, t + 600 * MS, 7 * MS)) | {e[0] for e in schedule})
    pending = list(schedule)
    for tn in steps:
        s_before, ok_before = rc.s, rc.permitted()
        expiry_before = rc.expiry_ns
        core.step(tn)
        if ok_before:
            last_permitted_ns = min(tn, expiry_before)
        moved = rc.s != s_before
        if moved:
            assert last_permitted_ns is not None, "moved without ever holding a permit"
            assert tn - last_permitted_ns <= stop_ns + 7 * MS
        while pending and pending[0][0] == tn:
            _, kind, validity = pending.pop(0)
            if kind == "allow":
                core.on_permit("gp4-a1", permit("gp4-a1", tn, validity_ns=validity), tn)
            elif kind == "stop":
                core.on_permit("gp4-a1", permit("gp4-a1", tn, allowed=False), tn)
            else:
                core.on_bad_permit("gp4-a1", tn)
            if rc.permitted():
                last_permitted_ns = tn
    assert rc.mode == "stopped" and rc.rate == 0.0


# --------------------------------------------------------------------------- trajectories


def test_trajectory_within_joint_and_velocity_limits(cell):
    model = cell.robot_models["gp4-a1"]
    traj = build_trajectory(model)
    qs = traj.sample_many(np.linspace(0.0, traj.period_s, 1200, endpoint=False))
    assert (qs >= model.lower_rad).all() and (qs <= model.upper_rad).all()
    assert (traj.peak_rate_rad_s() <= model.velocity_limit_rad_s).all()
    # Realistic speed: the fastest collision point stays under 1.5 m/s at nominal speed.
    pts = model.collision_points_in_world(qs, np.eye(4))
    dt = traj.period_s / len(qs)
    speed = np.linalg.norm(np.diff(pts, axis=0), axis=2).max(axis=1) / dt
    assert 0.3 < speed.max() < 1.5
    # Tool above the table top (base z = 0) everywhere.
    tool_z = [model.frame_in_base(q, "tool0")[2, 3] for q in qs[::10]]
    assert min(tool_z) > 0.05


def test_status_speed_matches_the_motion(cell, empty):
    core = make_core(cell, empty)
    feed(core, 1 * S)
    rc = core.robots["gp4-b2"]
    p0 = rc.model.collision_points_in_world(rc.joints()[0], rc.world_from_base)
    v = rc.speed_mps()
    core.on_permit("gp4-b2", permit("gp4-b2", core.t_ns), core.t_ns)
    core.advance(0.001)
    p1 = rc.model.collision_points_in_world(rc.joints()[0], rc.world_from_base)
    assert v == pytest.approx(np.linalg.norm(p1 - p0, axis=1).max() / 0.001, rel=0.05, abs=0.01)


@pytest.mark.parametrize("pair", [("gp4-a1", "gp4-a2"), ("gp4-b1", "gp4-b2")])
def test_workstation_arms_keep_clear_of_each_other(cell, empty, pair):
    core = make_core(cell, empty)
    a, b = (core.robots[r] for r in pair)
    assert a.s != b.s  # phase-shifted
    period = a.trajectory.period_s
    ss = np.linspace(0.0, period, 600, endpoint=False)
    qa = a.trajectory.sample_many(ss + a.s)
    qb = b.trajectory.sample_many(ss + b.s)
    pa = a.model.collision_points_in_world(qa, a.world_from_base)
    pb = b.model.collision_points_in_world(qb, b.world_from_base)
    gaps = [cdist(pa[k], pb[k]).min() for k in range(len(ss))]
    assert min(gaps) > 0.05


# --------------------------------------------------------------------------- determinism


def demo_run(cell, seed, steps=250):
    sc = parse_scenario({
        "seed": seed, "duration_s": 10.0, "actors": [
            {"id": "p", "kind": "person", "start_s": 0.0, "path_m": [[1.0, 1.0], [2.4, 2.2]], "speed_mps": 1.5},
            {"id": "h", "kind": "reach", "start_s": 0.5, "robot": "gp4-a1", "from_m": [2.85, 2.0, 1.1]},
            {"id": "c", "kind": "throw", "object": "cap", "start_s": 0.2, "origin_m": [5.0, 1.4, 1.4], "target_m": [5.95, 2.7, 1.05], "flight_s": 0.5},
            {"id": "l", "kind": "throw", "object": "lego_4x2", "start_s": 0.4, "origin_m": [6.3, 1.2, 1.3], "target_m": [6.25, 2.7, 1.0], "flight_s": 0.45},
        ]})
    core = make_core(cell, sc)
    out = []
    for k in range(1, steps):
        t = k * 10 * MS
        if k % 2 == 0 and k < 150:
            for rid in core.robot_ids:
                core.on_permit(rid, permit(rid, t), t)
        core.step(t)
        out.append(encode(core.world_state(k)))
    return out, [encode(e) for e in core.intrusions]


def test_same_scenario_and_seed_give_the_same_run(cell):
    w1, e1 = demo_run(cell, 5)
    w2, e2 = demo_run(cell, 5)
    assert w1 == w2 and e1 == e2
    assert len(e1) > 0
    w3, _ = demo_run(cell, 6)
    assert w3 != w1  # the seed matters (gait phase, tumbling)


# --------------------------------------------------------------------------- actors


def test_throw_follows_the_ballistic_path(cell):
    sc = parse_scenario({"seed": 3, "duration_s": 3.0, "actors": [
        {"id": "b", "kind": "throw", "object": "paper_ball", "start_s": 0.5, "origin_m": [1.0, 1.0, 1.5], "velocity_mps": [3.0, 1.0, 2.0]},
    ]})
    core = make_core(cell, sc)
    p0, v0, g = np.array([1.0, 1.0, 1.5]), np.array([3.0, 1.0, 2.0]), np.array([0, 0, -9.81])
    assert core.world_state(0).shapes == []  # not thrown yet
    seen = 0
    for k in range(1, 300):
        core.step(k * 10 * MS)
        shapes = core.world_state(k).shapes
        tau = k * 0.01 - 0.5
        if tau < 0:
            assert shapes == []
            continue
        expected = p0 + v0 * tau + 0.5 * g * tau * tau
        if expected[2] > 0.035 + 1e-6:
            assert len(shapes) == 1 and shapes[0].kind == "sphere"
            np.testing.assert_allclose(shapes[0].world_from_shape[:3, 3], expected, atol=1e-9)
            assert shapes[0].size_m == [0.035, 0.0, 0.0] and shapes[0].reflectance == 0.8
            # in free flight: its velocity, and how long it flies on (it lands on the floor then)
            np.testing.assert_allclose(shapes[0].velocity_mps, v0 + g * tau, atol=1e-9)
            left = shapes[0].free_flight_s
            landing = expected + np.asarray(shapes[0].velocity_mps) * left + 0.5 * g * left * left
            assert left > 0 and landing[2] == pytest.approx(0.035, abs=1e-6)
            seen += 1
        else:
            assert shapes == []  # vanished on the floor
    assert seen > 50


def test_aimed_throw_passes_through_its_target_and_lands_on_the_table(cell):
    sc = parse_scenario({"seed": 0, "duration_s": 3.0, "actors": [
        {"id": "l", "kind": "throw", "object": "lego_4x2", "origin_m": [6.3, 1.2, 1.3], "target_m": [6.25, 2.7, 1.0], "flight_s": 0.45, "spin_rad_s": [0, 0, 10.0]},
    ]})
    core = make_core(cell, sc)
    throw = core.actors[0].actor
    np.testing.assert_allclose(throw.position_at_flight(0.45), [6.25, 2.7, 1.0], atol=1e-9)
    # Landed on table-b (top at 0.7 m) rather than falling to the floor.
    landing = throw.position_at_flight(throw.contact_s)
    assert 0.7 <= landing[2] <= 0.7 + 0.03 and 2.5 <= landing[1] <= 3.4
    pose = throw.pose_at(0.2)
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-9)
    assert np.array_equal(pose[:3, 3], throw.position_at_flight(0.2))


def test_object_specs_match_the_issue():
    assert act.OBJECTS["lego_4x2"].size_m == (0.032, 0.016, 0.0115)
    assert act.OBJECTS["paper_ball"].kind == "sphere" and act.OBJECTS["paper_ball"].size_m[0] == pytest.approx(0.035)
    cap = act.OBJECTS["cap"]
    assert cap.kind == "cylinder" and 2 * cap.size_m[0] == pytest.approx(0.18) and cap.size_m[1] == pytest.approx(0.08)
    # dark objects reflect less
    assert cap.reflectance < act.OBJECTS["lego_4x2"].reflectance < act.OBJECTS["paper_ball"].reflectance


def test_person_walks_the_path_at_its_speed(cell):
    sc = parse_scenario({"seed": 0, "duration_s": 10.0, "actors": [
        {"id": "p", "kind": "person", "start_s": 1.0, "path_m": [[1.0, 1.0], [4.0, 1.0], [4.0, 3.0]], "dwell_s": [0, 1.0, 0], "speed_mps": 1.5},
    ]})
    core = make_core(cell, sc)
    person = core.actors[0].actor
    assert person.bodies_at(0.5) == []
    np.testing.assert_allclose(person.state_at(2.0)[0], [2.5, 1.0])
    np.testing.assert_allclose(person.state_at(3.5)[0], [4.0, 1.0])  # dwelling
    np.testing.assert_allclose(person.state_at(4.5)[0], [4.0, 1.75])
    np.testing.assert_allclose(person.state_at(60.0)[0], [4.0, 3.0])  # stays at the end
    bodies = person.bodies_at(2.0)
    assert all(b.velocity_mps is None and b.free_flight_s == 0.0 for b in bodies)  # walking is not free flight
    names = [b.name for b in bodies]
    assert names == ["torso", "head", "arm_left", "arm_right"]
    top = bodies[1].world_from_shape[2, 3] + bodies[1].spec.size_m[0]
    assert top == pytest.approx(1.75)
    torso = bodies[0]
    bottom = torso.world_from_shape[2, 3] - torso.spec.size_m[1] / 2 - torso.spec.size_m[0]
    assert bottom == pytest.approx(0.0) and torso.spec.size_m[0] == pytest.approx(0.18)


def test_hand_reaches_toward_the_robot_tool_and_retracts(cell):
    sc = parse_scenario({"seed": 0, "duration_s": 10.0, "actors": [
        {"id": "h", "kind": "reach", "start_s": 1.0, "robot": "gp4-a1", "from_m": [2.85, 2.0, 1.1], "speed_mps": 0.5, "stop_short_m": 0.1, "hold_s": 1.0},
    ]})
    core = make_core(cell, sc)
    reach = core.actors[0].actor
    target = core.home_tool_world["gp4-a1"]
    travel = np.linalg.norm(target - np.array([2.85, 2.0, 1.1])) - 0.1
    t_out = travel / 0.5
    assert reach.tip_at(0.9) is None
    np.testing.assert_allclose(np.linalg.norm(reach.tip_at(1.0 + t_out) - target), 0.1, atol=1e-9)
    np.testing.assert_allclose(reach.tip_at(1.0 + t_out + 0.5), reach.tip_at(1.0 + t_out))
    np.testing.assert_allclose(reach.tip_at(1.0 + 2 * t_out + 1.0), [2.85, 2.0, 1.1], atol=1e-9)
    assert reach.tip_at(1.0 + 2 * t_out + 1.01) is None


# --------------------------------------------------------------------------- intrusion ground truth


def _capsule_or_sphere_distance(shape, model, q, base):
    """Independent of the core: distance of a wire Shape to the robot by dense axis sampling."""
    pose = shape.world_from_shape
    r = shape.size_m[0]
    if shape.kind == "sphere":
        pts = pose[:3, 3][None]
    else:
        z = np.linspace(-shape.size_m[1] / 2, shape.size_m[1] / 2, 200)
        pts = pose[:3, 3] + np.outer(z, pose[:3, 2])
    return model.distance_to_surface(pts, q, base).min() - r


def test_intrusion_time_of_a_person_walking_at_a_robot(cell):
    sc = parse_scenario({"seed": 2, "duration_s": 5.0, "actors": [
        {"id": "p", "kind": "person", "start_s": 0.3, "path_m": [[1.0, 2.95], [2.0, 2.95]], "speed_mps": 1.4},
    ]})
    core = make_core(cell, sc)  # no permits: the robots stand still
    rc = core.robots["gp4-a1"]
    q = rc.joints()[0]
    limit = protective_distance_m(cell, "gp4-a1")
    assert core.protective_m["gp4-a1"] == pytest.approx(limit)
    # The expected entry: the first millisecond at which a shape on the wire is within the limit.
    expected = None
    probe = make_core(cell, sc)
    for k in range(0, 1500):
        probe.step(k * MS)
        d = min(_capsule_or_sphere_distance(s, rc.model, q, rc.world_from_base) for s in probe.world_state(0).shapes) if probe.world_state(0).shapes else math.inf
        if d <= limit:
            expected = k * MS
            break
    assert expected is not None
    events = []
    for k in range(1, 61):  # coarse 25 ms steps: the core refines the instant itself
        events += core.step(k * 25 * MS)
    mine = [e for e in events if e.robot == "gp4-a1"]
    assert len(mine) == 1 and mine[0].actor == "p"
    assert abs(mine[0].intrusion_ns - expected) <= 1 * MS
    assert mine[0].stamp_ns >= mine[0].intrusion_ns


def test_no_event_far_away_and_one_per_entry(cell):
    sc = parse_scenario({"seed": 2, "duration_s": 20.0, "actors": [
        {"id": "far", "kind": "person", "path_m": [[0.5, 0.5], [8.5, 0.5]], "speed_mps": 1.5},
        {"id": "twice", "kind": "person", "path_m": [[2.6, 1.0], [2.6, 2.2], [2.6, 1.0], [2.6, 2.2]], "speed_mps": 1.5},
    ]})
    core = make_core(cell, sc)
    events = []
    for k in range(1, 800):
        events += core.step(k * 10 * MS)
    assert not [e for e in events if e.actor == "far"]
    twice_a1 = [e for e in events if e.actor == "twice" and e.robot == "gp4-a1"]
    assert len(twice_a1) == 2 and twice_a1[0].intrusion_ns < twice_a1[1].intrusion_ns


def test_protective_distance_mirrors_the_margin_formula(cell):
    s = cell.safety
    expected = s.human_speed_mps * (5 / 60 + s.planning_s + s.transport_s + 0.28) + s.position_uncertainty_m
    assert protective_distance_m(cell, "gp4-b1") == pytest.approx(expected)
    sc = parse_scenario({"seed": 0, "duration_s": 1.0, "intrusion": {"protective_distance_m": 0.3}})
    assert make_core(cell, sc).protective_m["gp4-b1"] == 0.3


def test_repeat_replays_the_actors(cell):
    sc = parse_scenario({"seed": 2, "duration_s": 3.0, "actors": [
        {"id": "p", "kind": "person", "path_m": [[2.6, 0.8], [2.6, 2.2]], "speed_mps": 1.5},
    ]})
    once, again = make_core(cell, sc), make_core(cell, sc, repeat=True)
    e_once, e_again = [], []
    for k in range(1, 800):
        e_once += once.step(k * 10 * MS)
        e_again += again.step(k * 10 * MS)
    first = [e.intrusion_ns for e in e_again if e.robot == "gp4-a1"]
    assert len([e for e in e_once if e.robot == "gp4-a1"]) == 1
    assert len(first) == 3  # cycles starting at 0, 3 and 6 s
    assert abs((first[1] - first[0]) - 3 * S) <= 1 * MS
    np.testing.assert_allclose(again.actors[0].actor.state_at(again.scenario_time_s(int(4.0 * S)))[0], once.actors[0].actor.state_at(1.0)[0])


def test_protective_distance_follows_strict_and_fixed_modes(tmp_path):
    text = load_cell("testbed").path.read_text().replace("strict = false ", "strict = true ")
    path = tmp_path / "strict.toml"
    path.write_text(text)
    strict = load_cell(path)
    s = strict.safety
    assert strict.strict("gp4-a1")
    assert protective_distance_m(strict, "gp4-a1") == pytest.approx(s.human_speed_mps * (1 / 60 + s.planning_s + s.transport_s + 0.28) + s.position_uncertainty_m)
    path.write_text(text.replace('margin_mode = "computed"', 'margin_mode = "fixed"'))
    assert protective_distance_m(load_cell(path), "gp4-a1") == pytest.approx(0.30)


# --------------------------------------------------------------------------- signed permits


def test_only_verified_permits_move_a_robot_and_refusals_are_counted(cell, empty):
    core = make_core(cell, empty)
    rogue = SigningKey.generate()
    genuine = permit("gp4-a1", 0)
    assert core.on_permit("gp4-a1", genuine, 0)
    t = S
    core.step(t)  # the permit lapsed long ago: at rest
    for _ in range(50):  # 1 s of a rogue at 50 Hz: forged, replayed, misdirected, tampered
        t += 20 * MS
        assert not core.on_permit("gp4-a1", sign_permit(rogue, "testbed", stamp_ns=t, seq=t, robot="gp4-a1", allowed=True, reason="", valid_until_ns=t + S), t)
        assert not core.on_permit("gp4-a1", genuine, t)  # replayed
        assert not core.on_permit("gp4-a1", permit("gp4-a2", t), t)
        assert not core.on_permit("gp4-a1", permit("gp4-a1", t, allowed=False).model_copy(update={"allowed": True}), t)
        core.step(t)
        assert core.robots["gp4-a1"].mode == "stopped"
    assert core.refused_permits() == {"unknown_key": 50, "not_newer": 50, "other_robot": 50, "bad_signature": 50}
    assert core.on_permit("gp4-a1", permit("gp4-a1", t), t)
    core.step(t + 10 * MS)
    assert core.robots["gp4-a1"].mode == "moving"


def test_a_core_given_no_keys_trusts_no_permit(cell, empty):
    core = SimCore(cell, empty)
    assert not core.on_permit("gp4-a1", permit("gp4-a1", 0), 0)
    core.step(100 * MS)
    assert core.robots["gp4-a1"].mode == "stopped" and core.refused_permits() == {"unknown_key": 1}
