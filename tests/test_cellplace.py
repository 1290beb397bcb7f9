"""Cell placement by the protective boundary seen (deploy/instrument/cellplace.py)."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import load_cell
from deploy.calibrate.cellfile import rpy_deg_from_matrix
from deploy.instrument.cellplace import Workstation, aim_pose, candidates, fractions, main, select, write_cell

CELL = load_cell("testbed")


@pytest.fixture(scope="module")
def ws_a() -> Workstation:
    return Workstation(CELL, ["gp4-a1", "gp4-a2"], 60, 3)


def test_aiming_reproduces_the_testbed_mounts():
    s = CELL.sensor("plc-blue")
    pose = aim_pose(np.array(s.xyz_m), np.array([3.0, 2.95, 1.0]))  # it aims at its pair's centre, 0.3 m over the table
    assert np.allclose(rpy_deg_from_matrix(pose[:3, :3]), s.rpy_deg, atol=0.1)
    assert np.allclose(pose[:3, :3], s.world_from_sensor[:3, :3], atol=2e-3)


def test_a_sensor_sees_the_boundary_on_its_side_and_not_behind(ws_a):
    s = CELL.sensor("plc-blue")  # over the open long side, at azimuth ~240 deg from the arms
    seen = ws_a.seen(s, ws_a.plans(CELL, s.id))
    rays = ws_a.rays[0]
    base = np.array(CELL.robot("gp4-a1").base_xyz_m)
    start = rays.points[:, 0]
    az = np.degrees(np.arctan2(start[:, 1] - base[1], start[:, 0] - base[0])) % 360
    towards = np.abs((az - 240 + 180) % 360 - 180) < 50
    away = np.abs((az - 60 + 180) % 360 - 180) < 50
    assert towards.sum() >= 5 and away.sum() >= 5
    assert seen[0][towards].mean() > 0.5 and seen[0][away].mean() == 0.0
    assert 0.0 < fractions([type("C", (), {"seen": seen})()], 2)[0] < 1.0


def test_the_program_must_stay_in_the_image(ws_a):
    s = CELL.sensor("plc-blue")
    looking_away = s.model_copy(update=dict(id="away", rpy_deg=(s.rpy_deg[0], 0.0, s.rpy_deg[2] + 180.0)))
    trial = type(CELL)(CELL.path, CELL.doc.model_copy(update=dict(sensors=[*CELL.doc.sensors, looking_away])))
    assert ws_a.plans(trial, "away") is None and ws_a.plans(CELL, "plc-blue") is not None


def test_placing_two_sees_more_than_one_and_writes_a_valid_cell(ws_a, tmp_path):
    cands = candidates(CELL, ws_a, CELL.sensor("plc-blue"), 1.2, (2.0, 4.0), "plc-blue")
    assert len(cands) >= 4
    one, two = select(cands, 1, 2), select(cands, 2, 2)
    assert min(fractions(two, 2)) > min(fractions(one, 2)) > 0.0
    cfgs = [c.config.model_copy(update=dict(id=f"plc-blue-{i}")) for i, c in enumerate(two)]
    out = tmp_path / "placed.toml"
    text = write_cell(CELL, {"A": cfgs}, out, "placed-test", "a note")
    cell = load_cell(out)
    assert [s.id for s in cell.sensors] == ["plc-red", "plc-blue-0", "plc-blue-1"]
    assert cell.sensor("plc-blue-1").xyz_m == cfgs[1].xyz_m and cell.sensor("plc-blue-1").guards == ["gp4-a1", "gp4-a2"]
    assert text.startswith("# a note\n") and "# Workstation A, centred at (3.0, 2.95)" in text  # the file's comments stay
    assert cell.name == "placed-test" and cell.simulated


def test_the_command_scores_the_current_sensors(capsys):
    assert main(["--cell", "testbed", "--current", "--rays", "20", "--json", "--per-workstation", "1"]) == 0
    import json

    out = json.loads(capsys.readouterr().out)
    assert out["A"]["current"]["sensors"] == ["plc-blue"] and set(out["B"]["current"]["seen"]) == {"gp4-b1", "gp4-b2"}
    assert all(0.0 <= v <= 1.0 for v in out["A"]["current"]["seen"].values())


def test_a_3d_hull_mapping_sees_less_than_the_prism(ws_a):
    s = CELL.sensor("plc-blue")
    plans = ws_a.plans(CELL, s.id)
    prism, hull = ws_a.seen(s, plans), ws_a.seen(s, plans, mapping="hull3d")
    assert sum(h.sum() for h in hull) < sum(p.sum() for p in prism)
    with pytest.raises(ValueError, match="mapping"):
        ws_a.seen(s, plans, mapping="3d")


def test_refitting_for_interleaved_curtains_moves_a_misfit_and_keeps_a_fit(ws_a):
    """testbed's plc-blue (fitted for the pair's 60 Hz curtain) misfits interleaved; a new aim
    from where it hangs fits but sees less of the arms' boundary, so within 1 m the refit takes
    the nearest mount that sees as much; a mount that fits is kept as it is; asked only what the
    driver reports, a new aim from where it hangs does. (With the debounce window of K + 1 of a
    robot's own frames, until 2026-12-18, the margin was 0.11 m larger and no aim from where it
    hangs fitted.)"""
    from deploy.instrument.cellplace import interleaved_misfits, refit_interleaved

    assert interleaved_misfits(ws_a, CELL, "plc-blue")
    here, seen_here, before = refit_interleaved(CELL, ws_a, "plc-blue", reach_m=0.0)
    assert here.xyz_m == CELL.sensor("plc-blue").xyz_m and here.rpy_deg != CELL.sensor("plc-blue").rpy_deg
    assert not interleaved_misfits(ws_a, _with(CELL, here), "plc-blue") and min(seen_here) < min(before)
    cfg, seen, before = refit_interleaved(CELL, ws_a, "plc-blue", reach_m=1.0, step_m=1.0)
    assert cfg.xyz_m != CELL.sensor("plc-blue").xyz_m and not interleaved_misfits(ws_a, _with(CELL, cfg), "plc-blue")
    assert all(a >= b for a, b in zip(seen, before))
    assert ws_a.plans(_with(CELL, cfg), "plc-blue") is not None  # the pair's curtain fits too
    again = refit_interleaved(_with(CELL, cfg), ws_a, "plc-blue", reach_m=1.0)
    assert again[0] == cfg and again[1] == again[2]
    # loose: only what the driver reports (the sheet, flagged): re-aimed where it hangs
    loose, seen, before = refit_interleaved(CELL, ws_a, "plc-blue", reach_m=0.0, strict=False)
    assert loose.xyz_m == CELL.sensor("plc-blue").xyz_m and loose.rpy_deg != CELL.sensor("plc-blue").rpy_deg
    assert not interleaved_misfits(ws_a, _with(CELL, loose), "plc-blue", edges=False)


def _with(cell, cfg):
    from common.config import Cell

    return Cell(cell.path, cell.doc.model_copy(update=dict(sensors=[cfg if s.id == cfg.id else s for s in cell.doc.sensors])))
