"""Cell configuration: the testbed loads; broken copies fail with errors that name the file,
the field, the value and what was expected."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.config import CELLS_DIR, load_cell
from common.errors import ConfigError
from common.sensor import SensorModel

TESTBED = CELLS_DIR / "testbed.toml"


def test_testbed_loads_with_the_papers_layout():
    cell = load_cell(TESTBED)
    assert cell.name == "testbed" and cell.keys.prefix == "plcsafe/testbed"
    assert cell.doc.cell.size_m == (9.3, 5.9)
    assert [r.id for r in cell.robots] == ["gp4-a1", "gp4-a2", "gp4-b1", "gp4-b2"]
    assert [s.guards for s in cell.sensors] == [["gp4-a1", "gp4-a2"], ["gp4-b1", "gp4-b2"]]
    for s in cell.sensors:  # on the ceiling grid at 3.35 m, looking down at their pair
        wfs = s.world_from_sensor
        assert wfs[2, 3] == pytest.approx(3.35)
        assert wfs[2, 2] < -0.5
        pair = np.mean([cell.robot(r).world_from_base[:3, 3] for r in s.guards], axis=0)
        to_pair = (pair - wfs[:3, 3]) / np.linalg.norm(pair - wfs[:3, 3])
        assert to_pair @ wfs[:3, 2] > np.cos(np.radians(10))
    assert all(b.size_m[2] == pytest.approx(0.7) for b in cell.static.boxes)
    assert set(cell.robot_models) == {r.id for r in cell.robots}
    assert cell.robot_models["gp4-a1"].name == "gp4-a1"


def test_load_by_name():
    assert load_cell("testbed").path == TESTBED


def test_every_robot_is_inside_the_laser_fan_of_its_sensor():
    cell = load_cell(TESTBED)
    for s in cell.sensors:
        model = SensorModel.from_config(s)
        for rid in s.guards:
            base = cell.robot(rid).world_from_base[:3, 3] + [0, 0, 0.4]
            p = model.to_sensor(base[None])[0]
            angle = np.arctan2(p[0] - model.baseline_m, p[2])
            assert abs(angle) < model.laser_half_fov_rad


def _broken(tmp_path: Path, old: str, new: str) -> Path:
    text = TESTBED.read_text()
    assert old in text
    p = tmp_path / "broken.toml"
    p.write_text(text.replace(old, new, 1))
    return p


@pytest.mark.parametrize(
    "old,new,field,value",
    [
        ("fps = 60", "fps = -5", "sensors[plc-blue].fps", -5),
        ('guards = ["gp4-b1", "gp4-b2"]', 'guards = ["gp4-b1", "gp4-x9"]', "sensors[plc-red].guards[1]", "gp4-x9"),
        ("debounce_frames = 4 ", 'debounce_frames = "four" ', "safety.debounce_frames", "four"),
        ('margin_mode = "computed"', 'margin_mode = "guess"', "safety.margin_mode", "guess"),
        ('base_xyz_m = [2.6, 2.95, 0.7]', 'base_xyz_m = [2.6, 2.95]', "robots[gp4-a1].base_xyz_m", [2.6, 2.95]),
        ('id = "gp4-a2"', 'id = "gp4 a2"', "robots[gp4 a2].id", "gp4 a2"),
        ("baseline_m = 0.20", "baseline_m = 0.20\nbogus_key = 1", "sensors[plc-blue].bogus_key", 1),
    ],
)
def test_broken_copy_names_file_field_and_value(tmp_path, old, new, field, value):
    path = _broken(tmp_path, old, new)
    with pytest.raises(ConfigError) as e:
        load_cell(path)
    assert e.value.file == str(path)
    assert e.value.field == field
    assert e.value.value == value
    assert str(path) in str(e.value) and field in str(e.value)


def test_missing_section_and_bad_toml(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[cell\nname=1")
    with pytest.raises(ConfigError, match="valid TOML"):
        load_cell(p)
    p.write_text('[cell]\nname = "x"\nsize_m = [1, 1]\n')
    with pytest.raises(ConfigError) as e:
        load_cell(p)
    assert e.value.field == "robots" and e.value.value == "<missing>"


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="readable"):
        load_cell(tmp_path / "nope.toml")


def test_unknown_urdf_is_named(tmp_path):
    path = _broken(tmp_path, 'urdf = "gp4"', 'urdf = "missing.urdf"')
    with pytest.raises(ConfigError) as e:
        load_cell(path).robot_models
    assert e.value.field == "robots[gp4-a1].urdf"


def test_check_config_command(tmp_path, capsys):
    from common.config import check_main

    assert check_main([str(TESTBED)]) == 0
    assert check_main([str(_broken(tmp_path, "fps = 60", "fps = 0"))]) == 1
    assert "sensors[plc-blue].fps" in capsys.readouterr().err
