"""The in-process accuracy replay (deploy/replay.py): it detects what crosses a curtain and says
why it missed what it missed."""

from __future__ import annotations

import re

import pytest

from deploy.experiments import SCENARIOS, TESTBED
from deploy.replay import replay, replay_result


def one_throw(actor_id: str, start_s: float) -> str:
    """The cap scenario with only one of its throws, starting at start_s."""
    head, *actors = (SCENARIOS / "throw-cap.toml").read_text().split("[[actors]]")
    body = next(a for a in actors if f'id = "{actor_id}"' in a)
    body = re.sub(r"(?m)^start_s = [0-9.]+", f"start_s = {start_s}", body)
    head = re.sub(r"(?m)^duration_s = [0-9.]+", f"duration_s = {start_s + 1.0}", head)
    return head + "[[actors]]" + body


@pytest.fixture(scope="module")
def runs():
    return {start: replay(TESTBED, one_throw("cap-04", start), "plc-red", decimate=2) for start in (3.0, 9.0)}


def test_a_throw_across_the_curtain_is_detected_and_seen_crossing_it(runs):
    s = runs[3.0]["actors"]["cap-04"]
    assert s["hit_frames"] >= 1 and s["safety_frames_lit"] >= s["hit_frames"]
    assert s["peak_return"] > 0.05
    assert "F" in s["sides"] and s["sides"].index("F") < s["sides"].rindex("B")  # from in front to behind
    r = replay_result(runs[3.0], "cap")
    assert (r["detected"], r["trials"], r["missed"]) == (1, 1, [])
    assert 50.0 < r["safety_frames_hz"] < 60.0  # 19 of every 20 camera frames, less the reference checks


def test_a_throw_that_comes_in_behind_the_curtain_is_missed_and_says_so(runs):
    """At 9 s the arms' pose puts the near face of gp4-b2's grown hull in front of the cap's whole
    path through the imaged columns: it enters the hull through a side the sensor does not see."""
    s = runs[9.0]["actors"]["cap-04"]
    assert s["hit_frames"] == 0 and s["frames_lit"] == 0
    assert s["sides"].replace("-", "").startswith("B")
    r = replay_result(runs[9.0], "cap")
    assert r["missed"] == ["cap-04"] and r["why_missed"] == {"cap-04": "entered behind the curtain"}
