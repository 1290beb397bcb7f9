"""The report's picture of the cell at each intrusion stop: the observer catches the scene at the
permit withdrawal (robots at their joints then, the curtains in force, the tripping hits), and
the report draws one image per intrusion stop and embeds it."""

from __future__ import annotations

import re

import numpy as np
import pytest

from common.config import load_cell
from common.messages import ArbiterState, Incident, SafetyCurtain, Shape, WorldState
from deploy.observe import Observer
from deploy.report import write_report
from deploy.view import geometry as geo
from services.curtain_planner.core import CurtainPlanner, JointSample

CELL = load_cell("testbed")
T0 = 1_800_000_000_000_000_000
MS = 1_000_000
ROBOTS = [r.id for r in CELL.robots]


def _q(i: int) -> np.ndarray:
    return np.array([0.5 * np.sin(0.02 * i), 0.3, -0.2, 0.0, 0.0, 0.0])


def _hand(t_ns: int) -> Shape:
    pose = np.eye(4)
    pose[:3, 3] = (2.6, 2.2 + 0.2 * (t_ns - T0) / 1e9, 1.0)
    return Shape(owner="hand", kind="sphere", world_from_shape=pose, size_m=[0.06, 0, 0], reflectance=0.5)


def _incident(iid: str, robot: str, sensor: str, t_ns: int, cause: str = "intrusion") -> Incident:
    hits = np.array([[2.6, 2.35, 1.0], [2.62, 2.36, 1.02], [2.58, 2.34, 0.98]], np.float32)
    return Incident(stamp_ns=t_ns, seq=0, incident_id=iid, robot=robot, cause=cause, sensor=sensor, first_hit_capture_ns=t_ns - 60 * MS,
                    detection_ns=t_ns - MS, permit_withdrawn_ns=t_ns, robot_stopped_ns=0, hit_points_world=hits)


def _observed_run() -> Observer:
    obs = Observer(CELL, None)
    obs.rec.started_ns = T0
    planners = {s.id: CurtainPlanner.from_cell(CELL, s.id) for s in CELL.sensors}
    for i in range(100):  # 1 s at 100 Hz
        t = T0 + i * 10 * MS
        obs.record(WorldState(stamp_ns=t, seq=i, sim_time_ns=t, robots=ROBOTS, positions=[_q(i)] * 4, shapes=[_hand(t)]), t)
        if i % 2 == 0:
            for s in CELL.sensors:
                samples = {r: JointSample(tuple(CELL.robot_models[r].joint_names), _q(i), np.zeros(6), t) for r in s.guards}
                plan = planners[s.id].plan(samples, t, target_capture_ns=t)
                obs.record(SafetyCurtain(stamp_ns=t, seq=i, sensor=s.id, ranges_m=plan.ranges_m.astype(np.float32), owners=plan.owners,
                                         robots=list(plan.robots), joint_stamps_ns=[t] * 2, margin_m=plan.margin_m, plan_ns=plan.plan_ns,
                                         feasible=plan.feasible), t)
        stopped = i >= 40
        obs.record(ArbiterState(stamp_ns=t, seq=i, robots=ROBOTS, states=["STOPPED" if stopped and r == "gp4-a1" else "RUNNING" for r in ROBOTS],
                                causes=[""] * 4), t)
        if i == 40:
            obs.record(_incident("a1-1", "gp4-a1", "plc-blue", t), t)
        if i == 60:
            obs.record(_incident("b1-1", "gp4-b1", "plc-red", t), t)
            obs.record(_incident("a2-1", "gp4-a2", "plc-blue", t, cause="stale_detections"), t)  # no picture: not an intrusion
    obs.__exit__(None, None, None)
    return obs


@pytest.fixture(scope="module")
def observed() -> Observer:
    return _observed_run()


def test_the_observer_catches_the_cell_at_each_intrusion_stop(observed):
    obs = observed
    assert set(obs.rec.stop_scenes) == {"a1-1", "b1-1"}
    scene = obs.rec.stop_scenes["a1-1"]
    assert scene.t_ns == T0 + 400 * MS and len(scene.hits_world) == 3
    drawn = {rid: rgb for rid, rgb, _ in scene.robots}
    assert drawn["gp4-a1"] != geo.robot_rgb(0) and drawn["gp4-a2"] == geo.robot_rgb(1)  # the stopped robot in red
    a1 = next(p for rid, _, p in scene.robots if rid == "gp4-a1")
    expect = geo.robot_primitives(CELL.robot_models["gp4-a1"], _q(40), CELL.robot("gp4-a1").world_from_base)
    np.testing.assert_allclose(a1.cylinder_centers_world, expect.cylinder_centers_world)  # at its joints then
    assert {c[0] for c in scene.curtains} == {"plc-blue", "plc-red"} and all(len(c[2]) for c in scene.curtains)
    assert [a.owner for a in scene.actors] == ["hand"]


def _red_pixels(img: np.ndarray) -> int:
    rgb = (img[..., :3] * 255).astype(int)
    return int(((rgb[..., 0] > 180) & (rgb[..., 1] < 90) & (rgb[..., 2] < 90)).sum())


def test_the_report_embeds_a_picture_of_the_cell_at_each_intrusion_stop(observed, tmp_path):
    import matplotlib.image as mpimg

    report = write_report(observed.rec, tmp_path)
    md = (tmp_path / "report.md").read_text()
    embedded = re.findall(r"!\[stop of (\S+) at [0-9.]+ s\]\((stop-\d+\.png)\)", md)
    assert embedded == [("gp4-a1", "stop-1.png"), ("gp4-b1", "stop-2.png")]
    assert [r["incident_id"] for r in report["stop_images"]] == ["a1-1", "b1-1"]
    for _, name in embedded:
        img = mpimg.imread(tmp_path / name)
        assert img.shape[0] > 400 and img.shape[1] > 800
        colours = np.unique((img[..., :3] * 255).astype(np.uint8).reshape(-1, 3), axis=0)
        assert len(colours) > 200  # shaded geometry, not a blank canvas
        assert _red_pixels(img) > 200  # the stopped robot and its curtain columns


def test_without_a_picture_the_report_is_written_as_before(tmp_path):
    obs = Observer(CELL, None)
    report = write_report(obs.rec, tmp_path)
    assert report["stop_images"] == [] and "## The cell at each intrusion stop" not in (tmp_path / "report.md").read_text()
