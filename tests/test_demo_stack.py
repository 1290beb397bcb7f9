"""The demo's stack: the safety path under SCHED_FIFO on every CPU but the first, the simulator niced."""

from __future__ import annotations

import sys

from deploy.demo import REALTIME, SIM_NICE, demo_stack_text
from deploy.stackfile import load_stack


def _stack(tmp_path, **kw):
    text = demo_stack_text(cell="testbed", router="tcp/127.0.0.1:7447", scenario="demo", sim_args=[], planner_args={}, driver_args={},
                           arbiter_args=[], sensors=["plc-blue"], with_reconstructor=True, **kw)
    (tmp_path / "stack.toml").write_text(text)
    stack = load_stack(tmp_path / "stack.toml")
    return {s.name: stack.argv(s) for s in stack.services}


def test_fifo_services_are_confined_to_the_realtime_cpus_and_the_simulator_is_niced(tmp_path):
    argv = _stack(tmp_path, rt_cpus="1")
    for name, role in (("router", "router"), ("arbiter", "arbiter"), ("planner-plc-blue", "planner"), ("driver-plc-blue", "driver")):
        assert argv[name][:4] == ["taskset", "-c", "1", sys.executable], name
        i = argv[name].index("--realtime-priority")
        assert argv[name][i + 1] == str(REALTIME[role])
    assert argv["sim"][:4] == ["nice", "-n", str(SIM_NICE), sys.executable] and "--realtime-priority" not in argv["sim"]
    assert argv["reconstructor"][0] == sys.executable  # normal scheduling, any CPU


def test_without_realtime_nothing_is_wrapped_or_prioritised(tmp_path):
    argv = _stack(tmp_path, rt_cpus="1", realtime=False)
    assert all(a[0] == sys.executable and "--realtime-priority" not in a for a in argv.values())
    argv = _stack(tmp_path)  # realtime on a single CPU: SCHED_FIFO, no confinement
    assert argv["driver-plc-blue"][0] == sys.executable and "--realtime-priority" in argv["driver-plc-blue"]


def test_a_robot_on_ros2_runs_through_its_bridge_with_its_identity(tmp_path):
    """``plcsafe demo --ros2 gp4-b2``: the run's cell has the robot on ROS 2 and the stack its
    bridge, as bridge.gp4-b2, ready on its token and up before the simulator starts."""
    import argparse

    from common.config import load_cell
    from deploy.adapt import Load
    from deploy.demo import _stack_for

    args = argparse.Namespace(cell_budgets=False, planar=None, no_reconstructor=True, no_realtime=False, insecure=False, record=False,
                              ros2=["gp4-b2"])
    cell = load_cell("testbed")
    cell_path, _modes, text = _stack_for(Load(30.0, 2, ("plc-red",)), args=args, cell=cell, scenario_text="duration_s = 5.0\n",
                                         run_dir=tmp_path, port=7447, duration_s=5.0, rt_cpus="1")
    ros_cell = load_cell(cell_path)
    assert ros_cell.robot("gp4-b2").source == "ros2" and ros_cell.robot("gp4-b1").source != "ros2"
    assert ros_cell.robot("gp4-b2").ros2.stop_service == "/gp4_b2/stop"
    (tmp_path / "stack.toml").write_text(text)
    stack = load_stack(tmp_path / "stack.toml")
    bridge = next(s for s in stack.services if s.name == "bridge-gp4-b2")
    argv = stack.argv(bridge)
    assert argv[:4] == ["taskset", "-c", "1", sys.executable] and argv[argv.index("--robot") + 1] == "gp4-b2"
    assert argv[argv.index("--realtime-priority") + 1] == str(REALTIME["bridge"])
    assert bridge.identity == "bridge.gp4-b2" and bridge.ready == "alive/robot_bridge/gp4-b2"
    assert "bridge-gp4-b2" in next(s for s in stack.services if s.name == "sim").depends_on
