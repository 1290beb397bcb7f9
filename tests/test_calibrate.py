"""Eye-on-base calibration: the simulated tag, detection, the solver, the cell writer, the command."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common.config import check_main, load_cell
from common.errors import ConfigError
from deploy.calibrate import cli, core, poses, sim
from deploy.calibrate.cellfile import rpy_deg_from_matrix, with_sensor_pose, write_sensor_pose
from services.curtain_planner.core import CurtainPlanner, JointSample

SENSOR, ROBOT = "plc-blue", "gp4-a1"


@pytest.fixture(scope="module")
def cell():
    return load_cell("testbed")


def _random_pose(rng, scale_m=1.0):
    return core.make_pose(Rotation.random(random_state=rng.integers(1 << 31)).as_matrix(), rng.uniform(-scale_m, scale_m, 3))


def test_rendered_tag_is_detected_within_a_pixel_of_its_projection(cell):
    flange_from_tag = np.eye(4)
    flange_from_tag[2, 3] = sim.DEFAULT_TAG_OFFSET_M
    rig = sim.SimRig(cell, SENSOR, ROBOT, sim.DEFAULT_TAG, flange_from_tag, seed=3)
    model, wfb = cell.robot_models[ROBOT], cell.robot(ROBOT).world_from_base
    view = poses.ViewPlan(rig.world_from_sensor, rig.camera.K, rig.camera.width, rig.camera.height, flange_from_tag, rig.tag.plate_half_m)
    qs = poses.plan_poses(model, wfb, view, 3, static=cell.static, seed=3, candidates=1500)
    assert len(qs) == 3
    detector = core.make_detector()
    sensor_from_world = np.linalg.inv(rig.world_from_sensor)
    for q in qs:
        image = rig.capture(q)
        assert image.dtype == np.uint8 and image.shape == (rig.camera.height, rig.camera.width)
        world_from_tag = wfb @ model.frame_in_base(q, "tool0") @ flange_from_tag
        corners_world = rig.tag.corners_in_tag() @ world_from_tag[:3, :3].T + world_from_tag[:3, 3]
        truth = rig.camera.project(corners_world @ sensor_from_world[:3, :3].T + sensor_from_world[:3, 3])
        found = core.detect_tag(image, sim.DEFAULT_TAG.tag_id, detector)
        assert found is not None
        assert core.detect_tag(image, sim.DEFAULT_TAG.tag_id + 1, detector) is None
        refined = core.refine_corners(image, found)
        assert np.linalg.norm(refined - truth, axis=1).max() < 1.0
        # the edge fit does better than ArUco's corners on average, never much worse
        assert np.linalg.norm(refined - truth, axis=1).mean() <= np.linalg.norm(found - truth, axis=1).mean() + 0.1
    # same seed, same calls: same images; another seed: other noise
    again = sim.SimRig(cell, SENSOR, ROBOT, sim.DEFAULT_TAG, flange_from_tag, seed=3)
    other = sim.SimRig(cell, SENSOR, ROBOT, sim.DEFAULT_TAG, flange_from_tag, seed=4)
    first = sim.SimRig(cell, SENSOR, ROBOT, sim.DEFAULT_TAG, flange_from_tag, seed=3).capture(qs[0])
    assert np.array_equal(again.capture(qs[0]), first)
    assert not np.array_equal(other.capture(qs[0]), first)


def test_tag_texture_is_exact_at_a_cell_edge():
    from services.plc_driver.devices.simtag import TAG_BLACK, TAG_WHITE, FlangeTag, render_tag
    from services.plc_driver.geometry import View

    view = View(np.zeros(3), 400.0, 400.0, 100.0, 100.0, 200, 200)
    tag = FlangeTag("r", 0, 0.2, np.eye(4))
    sensor_from_tag = np.eye(4)
    sensor_from_tag[:3, :3] = np.diag([1.0, -1.0, -1.0])  # the printed face towards the camera
    sensor_from_tag[:3, 3] = (0.0, 0.0, 2.0)
    rect, values = render_tag(view, tag, sensor_from_tag, np.full((200, 200), np.inf), np.zeros((200, 200)), supersample=8)
    r0, _, c0, _ = rect
    # the black square's left edge at x = -0.1 m projects to column 100 - 400 * 0.05 = 80:
    # the pixel centred on 80 is half white margin, half black border
    row = 100 - r0
    assert values[row, 80 - c0] == pytest.approx(0.5 * (TAG_WHITE + TAG_BLACK))
    assert values[row, 79 - c0] == pytest.approx(TAG_WHITE) and values[row, 81 - c0] == pytest.approx(TAG_BLACK)
    # nearer scene hides it; seen from behind it is the plate's back
    hidden = render_tag(view, tag, sensor_from_tag, np.full((200, 200), 1.0), np.full((200, 200), 0.3), supersample=2)[1]
    assert np.allclose(hidden, 0.3)


def test_solver_recovers_a_known_pose_from_noiseless_corners():
    rng = np.random.default_rng(7)
    camera = core.Camera(np.array([[446.5, 0, 262.1], [0, 446.6, 323.4], [0, 0, 1.0]]), np.zeros(5), 512, 640)
    tag = core.TagSpec(0, 0.2)
    base_from_camera = core.make_pose(Rotation.from_euler("xyz", [125.0, 3.0, -150.0], degrees=True).as_matrix(), [1.2, -2.6, 2.6])
    flange_from_tag = core.make_pose(Rotation.from_euler("xyz", [2.0, -1.0, 30.0], degrees=True).as_matrix(), [0.004, -0.003, 0.047])
    camera_from_base = core.invert(base_from_camera)
    observations = []
    while len(observations) < 8:
        # a flange 0.3-0.6 m from the base, the tag facing the camera within 50 deg
        base_from_flange = _random_pose(rng, 0.5)
        camera_from_tag = camera_from_base @ base_from_flange @ flange_from_tag
        pts = tag.corners_in_tag() @ camera_from_tag[:3, :3].T + camera_from_tag[:3, 3]
        facing = -camera_from_tag[:3, 2] @ camera_from_tag[:3, 3] / np.linalg.norm(camera_from_tag[:3, 3])
        if np.all(pts[:, 2] > 0.5) and facing > math.cos(math.radians(50)):
            observations.append(core.Observation(base_from_flange, camera.project(pts)))
    cal = core.solve(observations, camera, tag)
    assert core.pose_error(cal.base_from_camera, base_from_camera)[0] < 1e-7
    assert core.pose_error(cal.base_from_camera, base_from_camera)[1] < 1e-6
    assert core.pose_error(cal.flange_from_tag, flange_from_tag)[0] < 1e-7
    assert cal.reproj_rms_px < 1e-6
    # the closed form alone is exact on exact data (it only starts the refinement otherwise)
    assert core.pose_error(cal.initial_base_from_camera, base_from_camera)[0] < 1e-5
    # one corrupted image is found and dropped
    bad = list(observations) + [core.Observation(observations[0].base_from_flange, observations[1].corners_px)]
    robust = core.solve_robust(bad, camera, tag)
    assert robust.rejected == (8,)
    assert core.pose_error(robust.base_from_camera, base_from_camera)[0] < 1e-6
    with pytest.raises(core.CalibrationError):
        core.solve(observations[:2], camera, tag)


def test_rpy_matches_the_cell_files_convention(cell):
    for s in cell.sensors:
        rpy = rpy_deg_from_matrix(s.world_from_sensor[:3, :3])
        rebuilt = s.model_copy(update=dict(rpy_deg=rpy)).world_from_sensor
        assert np.allclose(rebuilt, s.world_from_sensor, atol=1e-12)


def test_cell_writer_keeps_comments_and_the_planner_accepts_the_result(cell, tmp_path, capsys):
    original = cell.path.read_text()
    new_pose = core.make_pose(Rotation.from_euler("xyz", [127.1, 0.4, 146.9], degrees=True).as_matrix(), [1.3123, 0.2871, 3.3456])
    out = write_sensor_pose(cell.path, SENSOR, new_pose, tmp_path / "calibrated.toml")
    written = out.read_text()
    assert cell.path.read_text() == original  # --out leaves the source alone
    comments = [line for line in original.splitlines() if line.lstrip().startswith("#")]
    assert comments and all(c in written.splitlines() for c in comments)
    changed = [(a, b) for a, b in zip(original.splitlines(), written.splitlines()) if a != b]
    assert len(original.splitlines()) == len(written.splitlines())
    assert len(changed) == 2 and all(re.match(r"(xyz_m|rpy_deg) = \[", b) for _, b in changed)
    loaded = load_cell(out)
    assert np.allclose(loaded.sensor(SENSOR).world_from_sensor, new_pose, atol=1e-4)
    assert loaded.sensor("plc-red").world_from_sensor.tolist() == cell.sensor("plc-red").world_from_sensor.tolist()
    assert check_main([str(out)]) == 0
    assert "ok" in capsys.readouterr().out
    planner = CurtainPlanner.from_cell(loaded, SENSOR)
    model = loaded.robot_models[ROBOT]
    q = np.zeros(len(model.joint_names))
    plan = planner.plan({r: JointSample(model.joint_names, q, q, 10**9) for r in loaded.sensor(SENSOR).guards}, 10**9)
    assert np.isfinite(plan.ranges_m).any()
    # an inline comment on a rewritten line stays
    text = original.replace('rpy_deg = [126.7, 0.0, 147.3]', 'rpy_deg = [126.7, 0.0, 147.3]  # measured by hand')
    assert "# measured by hand" in with_sensor_pose(text, SENSOR, new_pose)
    with pytest.raises(ConfigError, match="plc-green"):
        with_sensor_pose(original, "plc-green", new_pose)


def test_small_simulated_calibration_lands_near_the_truth(cell):
    res = sim.simulate_calibration(cell, SENSOR, 7, seed=1, sensor_error=(0.03, 1.0), mount_error=(0.005, 2.0), candidates=2000)
    assert res.calibration.poses - len(res.calibration.rejected) >= 6
    assert res.calibration.reproj_rms_px < 0.5
    assert res.trans_err_m < 0.015 and res.rot_err_deg < 0.2
    # the file's pose was 30 mm / 1 deg off the truth: the solution is not the file's pose
    assert core.pose_error(res.world_from_sensor, cell.sensor(SENSOR).world_from_sensor)[0] > 0.015


def test_calibrate_command_writes_within_bounds_and_refuses_beyond(cell, tmp_path, capsys):
    out = tmp_path / "cell.toml"
    args = ["--cell", str(cell.path), "--sensor", SENSOR, "--poses", "7", "--seed", "2", "--sim-sensor-error", "20,0.5"]
    assert cli.main([*args, "--max-reproj-px", "0.001", "--out", str(out)]) == 1
    assert not out.exists()
    assert "not written" in capsys.readouterr().err
    assert cli.main([*args, "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    assert load_cell(out).sensor(SENSOR).world_from_sensor.shape == (4, 4)
    assert cli.main(["--cell", str(cell.path), "--sensor", "plc-green"]) == 2
    assert "plc-green" in capsys.readouterr().err
