"""``plcsafe bench latency --lockstep``: the latency bench's scenarios in closed loop in virtual
time, judged by the live bench's own analysis (deploy.experiments, deploy.report)."""

from __future__ import annotations

import json

import pytest

from deploy.experiments import latency_main


@pytest.mark.parametrize("mode", ["planar", "dynamic_strict"])
def test_a_reach_is_stopped_and_timed_from_the_curtain_in_virtual_time(tmp_path, capsys, mode):
    assert latency_main(["--lockstep", "--trials", "1", "--modes", mode, "--out", str(tmp_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    run = out[mode]
    # one reach; it may come into the mate's zone as well before the stops hold it (a trial per robot)
    assert run["missed"] == 0 and 1 <= run["trials"] <= 2
    fc = run["from_curtain"]
    assert fc["trials"] == run["trials"] and fc["no_entry"] == 0
    med = fc["median_ms"]
    # first hit on the robot's own columns within a frame or two of the entry, then the stop,
    # then the robot at rest; the stop's run of hit frames may start before the entry into its
    # own columns (a hit in the fallback columns beside them, which the planner brings down to
    # meet them, lies within the robot's reach: curtain_planner.md, "Fallback")
    frame_ms = 1000 / run["curtain_hz"]
    assert 0 <= med["first_hit"] <= 2 * frame_ms and med["detected"] < med["stop_issued"] < med["stopped"]
    for trial in run["per_trial"]:
        t = trial["from_curtain"]
        assert -2 * frame_ms <= t["detected"] < t["stop_issued"] < t["stopped"]
    assert med["stopped"] - med["stop_issued"] <= 350  # the testbed's 0.28 s stopping time and its report
    assert 55 <= run["curtain_hz"] <= 60  # 60 Hz, a sweep every 20th slot
    assert "delays_ms" in out["lockstep"] and "loop_3m_s" in out["probe"]
