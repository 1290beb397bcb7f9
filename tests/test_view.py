"""``plcsafe view``: its geometry (no Rerun), and the .rrd it writes read back with Rerun's own
reader (``rerun.chunk.RrdReader``; rerun-sdk 0.46 has no ``rerun.dataframe``): robots, curtains,
hits and states over the span of the run, in process and as a process on the bus."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.bus import SAFETY, STATE, Bus, wait_for_liveliness, zenoh_config
from common.config import load_cell
from common.messages import ArbiterState, Cloud, Detection, Health, Incident, JointState, SafetyCurtain, StaticMap
from common.sensor import SensorModel
from deploy.view import geometry as geo
from deploy.view.rrd import entity_stamps
from services.curtain_planner.core import CurtainPlanner, JointSample

ROOT = Path(__file__).resolve().parent.parent
CELL = load_cell("testbed")
T0 = 1_800_000_000_000_000_000
STEP_NS = 25_000_000  # 40 Hz, the robots' joint rate
ROBOTS = [r.id for r in CELL.robots]


# --------------------------------------------------------------------------- a run's messages


def _q(robot: str, i: int) -> np.ndarray:
    model = CELL.robot_models[robot]
    q = np.zeros(len(model.joint_names))
    q[0], q[1], q[2] = 0.6 * np.sin(0.05 * i), 0.3, -0.2
    return q


def run_messages(n_steps: int = 40) -> list[tuple[str, object]]:
    """(key, message) of a short run at 40 Hz: joints, curtains planned by the real planner,
    a hit on gp4-a1 from step 10 that stops it (state, incident), empty frames otherwise."""
    keys = CELL.keys
    planners = {s.id: CurtainPlanner.from_cell(CELL, s.id) for s in CELL.sensors}
    out: list[tuple[str, object]] = []
    stopped_at = 14
    for i in range(n_steps):
        t = T0 + i * STEP_NS
        samples = {}
        for r in ROBOTS:
            model = CELL.robot_models[r]
            q = _q(r, i)
            out.append((keys.joints(r), JointState(stamp_ns=t, seq=i, robot=r, names=list(model.joint_names), position=q, velocity=np.zeros_like(q))))
            samples[r] = JointSample(tuple(model.joint_names), q, np.zeros_like(q), t)
        for s in CELL.sensors:
            plan = planners[s.id].plan({r: samples[r] for r in s.guards}, t, target_capture_ns=t)
            out.append((keys.curtain(s.id), SafetyCurtain(
                stamp_ns=t, seq=i, sensor=s.id, ranges_m=plan.ranges_m.astype(np.float32), owners=plan.owners, robots=list(plan.robots),
                joint_stamps_ns=[t] * len(plan.robots), margin_m=plan.margin_m, plan_ns=plan.plan_ns, feasible=plan.feasible)))
            hit = s.id == "plc-blue" and i >= 10
            pts = (CELL.robot_models["gp4-a1"].frame_in_world(_q("gp4-a1", i), "tool0", CELL.robot("gp4-a1").world_from_base)[:3, 3]
                   + [0.0, -0.25, 0.0])[None].astype(np.float32) if hit else np.zeros((0, 3), np.float32)
            out.append((keys.detections(s.id), Detection(
                stamp_ns=t + 2_000_000, seq=i, sensor=s.id, device="sim", frame_seq=i, curtain_seq=i, capture_ns=t, kind="safety", points_world=pts,
                intensities=np.full(len(pts), 0.7, np.float32), owners=np.zeros(len(pts), np.int16), robots=list(s.guards),
                curtain_age_ns=STEP_NS, healthy=True)))
        states = ["STOPPED" if (r == "gp4-a1" and i >= stopped_at) else "RUNNING" for r in ROBOTS]
        out.append((keys.arbiter_state, ArbiterState(stamp_ns=t + 3_000_000, seq=i, robots=ROBOTS, states=states, causes=[""] * len(ROBOTS))))
        if i == stopped_at:
            out.append((keys.arbiter_incident, Incident(
                stamp_ns=t, seq=0, incident_id="a1-1", robot="gp4-a1", cause="intrusion", sensor="plc-blue",
                first_hit_capture_ns=T0 + 10 * STEP_NS, detection_ns=t - 1_000_000, permit_withdrawn_ns=t, robot_stopped_ns=0,
                hit_points_world=np.array([[2.9, 2.7, 1.1]], np.float32))))
    return out


def _covers_span(stamps: np.ndarray, lo_ns: int, hi_ns: int, slack_ns: int) -> bool:
    return len(stamps) >= 2 and stamps[0] <= lo_ns + slack_ns and stamps[-1] >= hi_ns - slack_ns


def _assert_view(path: Path, lo_ns: int, hi_ns: int, slack_ns: int) -> dict[str, np.ndarray]:
    ents = entity_stamps(path)
    for r in ROBOTS:
        assert _covers_span(ents.get(f"/world/robots/{r}/cylinders", np.zeros(0)), lo_ns, hi_ns, slack_ns), r
        assert _covers_span(ents.get(f"/state/{r}", np.zeros(0)), lo_ns, hi_ns, slack_ns), r
    for s in CELL.sensors:
        assert _covers_span(ents.get(f"/world/sensors/{s.id}/curtain", np.zeros(0)), lo_ns, hi_ns, slack_ns), s.id
        assert f"/world/sensors/{s.id}/camera" in ents  # the pinhole (static)
        assert _covers_span(ents.get(f"/metrics/plan_ms/{s.id}", np.zeros(0)), lo_ns, hi_ns, slack_ns), s.id
    hits = ents.get("/world/hits/plc-blue", np.zeros(0))
    assert len(hits) >= 2 and hits[0] >= T0 + 10 * STEP_NS - slack_ns and hits[-1] >= hi_ns - slack_ns  # from the first hit on
    assert "/world/incidents/gp4-a1" in ents and "/events" in ents
    return ents


# --------------------------------------------------------------------------- in process


def test_a_runs_view_holds_robots_curtains_hits_and_states_over_its_span(tmp_path):
    import rerun as rr

    from deploy.view.log import CellView, blueprint

    path = tmp_path / "view.rrd"
    rec = rr.RecordingStream("plcsafe_test")
    rec.set_sinks(rr.FileSink(str(path)), default_blueprint=blueprint(CELL))
    view = CellView(CELL, rec, max_rate_hz=15.0)
    view.log_static()
    msgs = run_messages()
    pts = np.array([[3.0, 2.95, 0.7], [3.1, 2.9, 0.7]], np.float32)
    t_mid = T0 + 20 * STEP_NS
    msgs += [("", Cloud(stamp_ns=t_mid, seq=0, source="plc-blue", points_world=pts, intensities=np.array([0.2, 0.9], np.float32))),
             ("", Cloud(stamp_ns=t_mid, seq=0, source="map", points_world=pts, intensities=np.array([0.2, 0.9], np.float32))),
             ("", StaticMap(stamp_ns=t_mid, seq=0, voxel_m=0.05, occupied_world=pts)),
             ("", Health(stamp_ns=t_mid, seq=0, sensor="plc-red", device="sim", laser_on=False, laser_ok=False, galvo_ok=True, last_reference_ns=t_mid,
                         fault="reference sheet return 0.02, expected 0.6"))]
    for _, msg in msgs:
        view.on_message(msg)
    rec.flush(timeout_sec=10.0)
    rec.disconnect()
    hi = T0 + 39 * STEP_NS
    ents = _assert_view(path, T0, hi, slack_ns=5_000_000)  # states are stamped 3 ms after their step
    for path in ("/world/clouds/plc-blue", "/world/map", "/world/static_map"):  # the reconstructor's, when it publishes
        assert (ents[path] == t_mid).all() and len(ents[path]) == 1, path
    # decimated to 15 Hz: fewer robot poses than joint messages, but every frame with hits
    assert len(ents["/world/robots/gp4-a1/cylinders"]) < 40
    assert len(ents["/world/hits/plc-blue"]) == 30
    # the curtain of the stopped robot is redrawn (red) when the arbiter stops it
    curtain = ents["/world/sensors/plc-blue/curtain"]
    assert (curtain == T0 + 14 * STEP_NS + 3_000_000).any()


# --------------------------------------------------------------------------- geometry


def test_robot_primitives_are_the_models_at_the_joints():
    model = CELL.robot_models["gp4-a1"]
    base = CELL.robot("gp4-a1").world_from_base
    q = _q("gp4-a1", 7)
    prims = geo.robot_primitives(model, q, base)
    posed = model.primitive_poses_in_world(q, base)
    cyl = [T for p, T in posed if p.kind == "cylinder"]
    assert len(prims.cylinder_radii_m) == len(cyl) and len(prims.sphere_radii_m) == sum(p.kind == "sphere" for p, _ in posed)
    np.testing.assert_allclose(prims.cylinder_centers_world, [T[:3, 3] for T in cyl])
    # the quaternion turns local z into the cylinder's axis in world
    from scipy.spatial.transform import Rotation

    axes = Rotation.from_quat(prims.cylinder_quats_xyzw).apply([0.0, 0.0, 1.0])
    np.testing.assert_allclose(axes, [T[:3, 2] for T in cyl], atol=1e-9)
    # every collision sample of the model lies on the primitives as drawn (centre, axis, radius, length)
    pts = model.collision_points_in_world(q, base)
    local = pts[:, None, :] - prims.cylinder_centers_world[None]
    axial = np.einsum("pcj,cj->pc", local, axes)
    radial = np.linalg.norm(local - axial[..., None] * axes[None], axis=2)
    on_cyl = (radial <= prims.cylinder_radii_m + 1e-6) & (np.abs(axial) <= prims.cylinder_lengths_m / 2 + 1e-6)
    on_sph = np.linalg.norm(pts[:, None, :] - prims.sphere_centers_world[None], axis=2) <= prims.sphere_radii_m + 1e-6
    assert (on_cyl.any(axis=1) | on_sph.any(axis=1)).all()


def test_the_curtain_surface_is_the_ruled_segment_of_each_lit_column_over_the_imaged_rows():
    sensor = SensorModel.from_config(CELL.sensor("plc-blue"))
    ranges = np.full(sensor.width, 3.0)
    ranges[:40] = np.nan  # laser off
    owners = np.zeros(sensor.width, dtype=np.int16)
    owners[300:] = 1
    surf = geo.curtain_surface(sensor, ranges, owners, column_step=4)
    assert surf.columns.min() >= 40 and sensor.width - 1 in surf.columns
    top, bottom = surf.vertices_sensor[0::2], surf.vertices_sensor[1::2]
    d = sensor.column_dirs_xz[surf.columns]
    np.testing.assert_allclose(top[:, [0, 2]], 3.0 * d)  # on the column's ray at its range
    np.testing.assert_allclose(bottom[:, [0, 2]], 3.0 * d)
    np.testing.assert_allclose(top[:, 1], sensor.row_slopes[0] * top[:, 2])  # first and last imaged row
    np.testing.assert_allclose(bottom[:, 1], sensor.row_slopes[-1] * bottom[:, 2])
    # no triangle joins two owners, or a column to an unlit one
    tri_owner = surf.vertex_owners[surf.triangles]
    assert (tri_owner == tri_owner[:, :1]).all()
    n_pairs = len(surf.columns)
    assert len(surf.triangles) == 2 * (n_pairs - 2)  # one owner change, every other neighbour joined
    colors = geo.curtain_vertex_colors(surf, ["gp4-a1", "gp4-a2"], {"gp4-a1": 0, "gp4-a2": 1}, {"gp4-a2": "STOPPED"})
    assert (colors[surf.vertex_owners == 1] == geo.STOPPED_RGB).all()
    assert (colors[surf.vertex_owners == 0] == geo.robot_rgb(0)).all()
    with pytest.raises(ValueError, match="shape"):
        geo.curtain_surface(sensor, ranges[:10], owners[:10])


def test_hits_map_to_the_nearest_robot_within_reach():
    models = {r: CELL.robot_models[r] for r in ("gp4-a1", "gp4-a2")}
    bases = {r: CELL.robot(r).world_from_base for r in models}
    joints = {r: _q(r, 0) for r in models}
    # beside each robot's base column (the arms meet over the table's middle)
    pts = np.array([bases["gp4-a1"][:3, 3] + [0, -0.3, 0.15], bases["gp4-a2"][:3, 3] + [0, -0.3, 0.15], [8.0, 5.0, 2.0]])
    assert geo.map_hits(pts, models, joints, bases, reach_m=0.5).tolist() == [0, 1, -1]
    assert geo.map_hits(pts, models, {}, bases, reach_m=0.5).tolist() == [-1, -1, -1]  # no joints: no mapping


def test_rates_count_what_the_publisher_sent_not_what_arrived():
    rate = geo.SeqRate(window_s=1.0)
    values = [rate.add(T0 + i * 10_000_000, i) for i in range(0, 300, 7)]  # 100 Hz, every 7th seen
    assert values[0] is None and abs(values[-1] - 100.0) < 1e-6


# --------------------------------------------------------------------------- as a process


@pytest.mark.subprocess
def test_plcsafe_view_saves_what_it_hears_on_the_bus(router, tmp_path):
    path = tmp_path / "view.rrd"
    log = open(tmp_path / "view.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "plcsafe", "view", "--cell", "testbed", "--id", "t", "--save", str(path),
                             "--connect", router.endpoint, "--no-multicast-scouting"], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    try:
        session = zenoh.open(zenoh_config(router.client()))
        try:
            assert wait_for_liveliness(session, CELL.keys.alive("view", "t"), 30.0), (tmp_path / "view.log").read_text()
        finally:
            session.close()
        msgs = run_messages()
        with Bus(router.client(), CELL.keys, "test", "feeder") as bus:
            step = -1
            for key, msg in msgs:
                if isinstance(msg, JointState) and msg.seq != step:
                    step = msg.seq
                    time.sleep(0.02)  # pace the feed like a cell (40 Hz would be 25 ms), so the rings need not drop
                bus.put(key, msg, SAFETY if isinstance(msg, (Detection, SafetyCurtain)) else STATE)
            time.sleep(0.3)  # let the last samples reach the view before it is stopped
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0, (tmp_path / "view.log").read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    # a loaded machine may drop a few samples from the rings: the span is checked to a quarter
    _assert_view(path, T0, T0 + 39 * STEP_NS, slack_ns=10 * STEP_NS)


def test_view_needs_somewhere_to_show_it():
    out = subprocess.run([sys.executable, "-m", "plcsafe", "view", "--cell", "testbed"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--save" in out.stderr


def test_rerun_analytics_are_switched_off_for_a_new_user_and_a_users_choice_is_kept(tmp_path, monkeypatch):
    import json

    from deploy.view.cli import rerun_analytics_off

    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "new"))
    rerun_analytics_off()
    config = tmp_path / "new" / "rerun" / "analytics.json"
    assert json.loads(config.read_text())["analytics_enabled"] is False

    chosen = tmp_path / "chose" / "rerun" / "analytics.json"
    chosen.parent.mkdir(parents=True)
    chosen.write_text(json.dumps({"analytics_enabled": True}))
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "chose"))
    rerun_analytics_off()
    assert json.loads(chosen.read_text()) == {"analytics_enabled": True}
