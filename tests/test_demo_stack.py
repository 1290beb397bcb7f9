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
