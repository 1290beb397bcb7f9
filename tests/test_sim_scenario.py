"""testbed_sim scenarios: TOML validation with named errors, round trip, generated benchmarks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.config import load_cell
from common.errors import ConfigError
from services.testbed_sim.core import SimCore
from services.testbed_sim.scenario import (
    SCENARIOS_DIR,
    check_against_cell,
    load_scenario,
    parse_scenario,
    scenario_to_toml,
    throw_scenario,
    walk_in_scenario,
)


@pytest.fixture(scope="module")
def cell():
    return load_cell("testbed")


@pytest.mark.parametrize("path", sorted(SCENARIOS_DIR.glob("*.toml")), ids=lambda p: p.name)
def test_shipped_scenarios_load_and_fit_the_testbed(cell, path):
    sc = load_scenario(path)
    check_against_cell(sc, cell, path)
    assert sc.duration_s > 0
    SimCore(cell, sc)  # every actor builds


def test_required_scenarios_exist():
    names = {p.stem for p in SCENARIOS_DIR.glob("*.toml")}
    assert {"demo", "empty", "walk", "throw-cap", "throw-paper-ball", "throw-lego"} <= names
    demo = load_scenario("demo")
    kinds = {(a.kind, getattr(a, "object", None)) for a in demo.actors}
    assert {("person", None), ("reach", None), ("throw", "cap"), ("throw", "paper_ball"), ("throw", "lego_4x2")} <= kinds


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "text, field, value",
    [
        ('duration_s = 5\n[[actors]]\nid = "w"\nkind = "person"\npath_m = [[0, 0], [1, 1]]\nspeed_mps = -1\n', "actors[w].speed_mps", -1),
        ('duration_s = 5\n[[actors]]\nid = "x"\nkind = "ghost"\n', "actors[x].kind", "ghost"),
        ('duration_s = 5\n[[actors]]\nid = "b"\nkind = "throw"\nobject = "brick"\norigin_m = [0, 0, 1]\nvelocity_mps = [1, 0, 0]\n', "actors[b].object", "brick"),
        ('seed = 1\n', "duration_s", "<missing>"),
        ('duration_s = 5\nsped = 3\n', "sped", 3),
    ],
)
def test_invalid_scenario_names_file_field_and_value(tmp_path, text, field, value):
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    err = info.value
    assert err.file == str(path) and err.field == field and err.value == value
    assert str(path) in str(err)


def test_throw_needs_exactly_one_way_to_set_its_velocity(tmp_path):
    text = 'duration_s = 5\n[[actors]]\nid = "b"\nkind = "throw"\nobject = "cap"\norigin_m = [0, 0, 1]\nvelocity_mps = [1, 0, 0]\ntarget_m = [1, 1, 1]\nflight_s = 0.3\n'
    with pytest.raises(ConfigError) as info:
        load_scenario(_write(tmp_path, text))
    assert "velocity_mps" in str(info.value)


def test_unknown_robot_and_bad_toml(tmp_path, cell):
    sc = parse_scenario({"duration_s": 5, "actors": [{"id": "h", "kind": "reach", "robot": "gp9", "from_m": [0, 0, 1]}]})
    with pytest.raises(ConfigError) as info:
        check_against_cell(sc, cell, "x.toml")
    assert info.value.field == "actors[h].robot" and info.value.value == "gp9"
    with pytest.raises(ConfigError) as info:
        load_scenario(_write(tmp_path, "duration_s = = 5"))
    assert info.value.field == "<file>"


def test_toml_round_trip(tmp_path):
    sc = load_scenario("demo")
    path = tmp_path / "demo.toml"
    path.write_text(scenario_to_toml(sc, "a header\nof two lines"))
    assert load_scenario(path) == sc


def test_throw_scenario_is_seeded_and_every_throw_enters_the_zone(cell):
    a = throw_scenario("paper_ball", 7, cell=cell, robot="gp4-b1", count=4)
    assert a == throw_scenario("paper_ball", 7, cell=cell, robot="gp4-b1", count=4)
    assert a != throw_scenario("paper_ball", 8, cell=cell, robot="gp4-b1", count=4)
    core = SimCore(cell, a)
    events = []
    t_ns = 0
    while core.scenario_time_s() < a.duration_s:
        t_ns += 10_000_000
        events += core.step(t_ns)
    entered = {e.actor for e in events if e.robot == "gp4-b1"}
    assert entered == {x.id for x in a.actors}
    # ... and none starts inside any robot's zone (thrown from the aisle)
    for e in events:
        throw = next(x for x in a.actors if x.id == e.actor)
        assert e.intrusion_ns / 1e9 > throw.start_s + 0.05


def test_walk_in_scenario_approaches_the_robot(cell):
    sc = walk_in_scenario(3, cell=cell, robot="gp4-a1", count=3, interval_s=5.0)
    base = np.array(cell.robot("gp4-a1").base_xyz_m[:2])
    for person in sc.actors:
        near = np.array(person.path_m[1])
        assert 0.6 < np.linalg.norm(near - base) < 0.85
    core = SimCore(cell, sc)
    events = []
    for k in range(1, int(sc.duration_s * 100)):
        events += core.step(k * 10_000_000)
    assert {e.actor for e in events if e.robot == "gp4-a1"} == {p.id for p in sc.actors}
