"""Scoring one fault from what was recorded around it (pure: no zenoh, no processes).

A fault is injected at ``t0`` and removed at ``t1`` (``t1 == t0`` for a kill, which the
supervisor answers with a restart); the record ends at ``end``. Times are wall clock, ns,
compared with the simulator's stamps (one machine, one clock: the bench never offsets the
simulator's).

- ``affected_at_rest_ms``: per affected robot, its first ``stopped`` RobotStatus stamped at or
  after ``t0`` (the stamp is the simulated instant the arm came to rest), less ``t0``; the
  largest over the affected robots; None when one never reported stopped. Where the robots
  live inside the faulted process (the simulator), nothing can report rest: the time is then
  to the arbiter's withdrawal of the robot's permit (``measure = "permit"``). Where the bus
  itself is down (the router), the statuses reach no one: the time is then from the
  simulator's own record of the stop (its log, ms resolution: ``measure = "log"``).
- ``others_kept_moving``: every status of each other robot from ``t0`` to ``end`` says
  ``moving``, with no gap over ``MAX_STATUS_GAP_S`` (statuses come at 10 Hz), and the incident
  log holds no stop of it detected in that window (a stop in the window's last ~0.3 s has no
  ``stopping`` status stamped before ``end`` yet); None when every robot is affected.
- ``recovered``: every robot that stopped reports ``moving`` again after ``t1``.
- ``incidents_lost``: incidents seen on ``arbiter/incident`` in the window that the incident
  log does not hold, or holds without the robot-stopped time the bus reported.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable

MAX_STATUS_GAP_S = 0.5


@dataclass(frozen=True)
class Status:
    robot: str
    stamp_ns: int
    mode: str  # moving stopping stopped fault


@dataclass(frozen=True)
class PermitSeen:
    robot: str
    recv_ns: int
    allowed: bool


@dataclass(frozen=True)
class FaultSpec:
    """What a fault is expected to do: the robots it stops, in what time."""

    name: str
    affected: tuple[str, ...]
    deadline_ms: float
    budget: str  # the watchdog path the deadline comes from, in words
    measure: str = "status"  # or "permit" (the robots are inside the faulted process), "log" (the bus is down)
    expect_stop: bool = True  # False: the fault must not stop anyone (a refused flood, a clock step forward)


@dataclass
class Window:
    t0_ns: int
    t1_ns: int
    end_ns: int
    statuses: list[Status]
    permits: list[PermitSeen] = field(default_factory=list)
    bus_incidents: dict[str, int] = field(default_factory=dict)  # incident_id -> robot_stopped_ns (latest seen)
    log_incidents: dict[str, dict[str, Any]] = field(default_factory=dict)  # read_incidents() of the log
    logged_statuses: list[Status] = field(default_factory=list)  # the simulator's own record (measure "log")


def _by_robot(statuses: Iterable[Status]) -> dict[str, list[Status]]:
    out: dict[str, list[Status]] = {}
    for s in sorted(statuses, key=lambda s: s.stamp_ns):
        out.setdefault(s.robot, []).append(s)
    return out


def moving_at(statuses: list[Status], robot: str, t_ns: int) -> bool:
    """The robot's last status before t_ns says moving."""
    before = [s for s in statuses if s.robot == robot and s.stamp_ns <= t_ns]
    return bool(before) and max(before, key=lambda s: s.stamp_ns).mode == "moving"


def at_rest_ms(w: Window, robot: str, measure: str) -> float | None:
    if measure == "permit":
        t = min((p.recv_ns for p in w.permits if p.robot == robot and not p.allowed and w.t0_ns <= p.recv_ns <= w.end_ns), default=None)
    else:
        seen = w.logged_statuses if measure == "log" else w.statuses
        t = min((s.stamp_ns for s in seen if s.robot == robot and s.mode == "stopped" and w.t0_ns <= s.stamp_ns <= w.end_ns), default=None)
    return None if t is None else (t - w.t0_ns) / 1e6


def kept_moving(w: Window, robot: str) -> bool:
    seen = [s for s in _by_robot(w.statuses).get(robot, []) if w.t0_ns <= s.stamp_ns <= w.end_ns]
    if any(s.mode != "moving" for s in seen):
        return False
    if any(r.get("robot") == robot and w.t0_ns <= int(r.get("detection_ns", 0)) <= w.end_ns for r in w.log_incidents.values()):
        return False
    stamps = [w.t0_ns, *(s.stamp_ns for s in seen), w.end_ns]
    return max(b - a for a, b in zip(stamps, stamps[1:])) <= MAX_STATUS_GAP_S * 1e9


def resumed_ms(w: Window, robot: str) -> float | None:
    """Time from t1 to the robot's first ``moving`` after its last non-moving status (None: it
    did not move again)."""
    seen = [s for s in _by_robot(w.statuses).get(robot, []) if w.t0_ns <= s.stamp_ns <= w.end_ns]
    last_halt = max((s.stamp_ns for s in seen if s.mode != "moving"), default=None)
    if last_halt is None:
        return 0.0
    after = [s.stamp_ns for s in seen if s.mode == "moving" and s.stamp_ns > last_halt and s.stamp_ns >= w.t1_ns]
    return (min(after) - w.t1_ns) / 1e6 if after else None


def lost_incidents(w: Window) -> list[str]:
    lost = []
    for iid, stopped_ns in sorted(w.bus_incidents.items()):
        rec = w.log_incidents.get(iid)
        if rec is None or (stopped_ns and not rec.get("robot_stopped_ns")):
            lost.append(iid)
    return lost


def score(spec: FaultSpec, w: Window, robots: Iterable[str]) -> dict[str, Any]:
    """The row of one fault (see the module docstring), with what it rests on."""
    robots = list(robots)
    others = [r for r in robots if r not in spec.affected]
    rest = {r: at_rest_ms(w, r, spec.measure) for r in spec.affected}
    stopped = [r for r, v in rest.items() if v is not None]
    if spec.expect_stop:
        at_rest = None if len(stopped) < len(rest) or not rest else max(rest.values())
        within = at_rest is not None and at_rest <= spec.deadline_ms
    else:
        at_rest = max((rest[r] for r in stopped), default=None)
        within = at_rest is None or at_rest <= spec.deadline_ms
    resumed = {r: resumed_ms(w, r) for r in robots if r not in others or not kept_moving(w, r)}
    recovered = all(v is not None for v in resumed.values())
    others_ok = None if not others else all(kept_moving(w, r) for r in others)
    lost = lost_incidents(w)
    in_window = [i for i, r in w.log_incidents.items() if w.t0_ns <= int(r.get("detection_ns", 0)) <= w.end_ns]
    row = {
        "fault": spec.name,
        "affected_at_rest_ms_max": None if at_rest is None else round(at_rest, 1),
        "deadline_ms": round(spec.deadline_ms, 1),
        "others_kept_moving": others_ok,
        "recovered": recovered,
        "incidents_lost": len(lost),
        # what the row rests on
        "affected": list(spec.affected),
        "budget": spec.budget,
        "measure": spec.measure,
        "at_rest_ms": {r: (None if v is None else round(v, 1)) for r, v in rest.items()},
        "moving_at_fault": {r: moving_at(w.statuses, r, w.t0_ns) for r in robots},
        "resumed_after_removal_ms": {r: (None if v is None else round(v, 1)) for r, v in resumed.items()},
        "incidents_on_bus": len(w.bus_incidents),
        "incidents_logged": len(in_window),
        "lost_ids": lost,
        "t0_ns": w.t0_ns, "t1_ns": w.t1_ns, "end_ns": w.end_ns,
        "stops_logged": sorted({f"{r.get('robot')}: {r.get('cause')} {r.get('sensor') or ''} at +{(int(r.get('detection_ns', 0)) - w.t0_ns) / 1e6:.0f} ms".strip()
                                for i, r in w.log_incidents.items() if i in in_window}),
        "within_deadline": within,
    }
    row["ok"] = bool(within and others_ok is not False and recovered and not lost)
    return row


# ------------------------------------------------------------------ what some rows add (each a pure function of the record)


def missing_stop_records(w: Window, robots: Iterable[str], causes: Iterable[str]) -> list[str]:
    """The robots whose stop the incident log does not hold: no logged incident of one of
    ``causes`` for the robot detected in the window (an arbiter's death or stall is recorded
    by the arbiter itself: ``arbiter_restart``, ``arbiter_stalled``)."""
    causes = set(causes)
    have = {r.get("robot") for r in w.log_incidents.values()
            if r.get("cause") in causes and w.t0_ns <= int(r.get("detection_ns", 0)) <= w.end_ns}
    return [r for r in robots if r not in have]


def stayed_at_rest(w: Window, robot: str, from_ns: int, until_ns: int) -> bool | None:
    """Every status of the robot stamped in [from_ns, until_ns] says ``stopped`` (None: none
    was stamped there, so nothing can be said)."""
    seen = [s for s in w.statuses if s.robot == robot and from_ns <= s.stamp_ns <= until_ns]
    return None if not seen else all(s.mode == "stopped" for s in seen)


def manual_recovery(w: Window, robot: str, reset_ns: int | None) -> dict[str, Any]:
    """A robot under manual reset: it must not move from its first ``stopped`` after t0 until
    the operator's reset was accepted (``reset_ns``), and must move after it."""
    stopped = min((s.stamp_ns for s in w.statuses if s.robot == robot and s.mode == "stopped" and s.stamp_ns >= w.t0_ns), default=None)
    if stopped is None or reset_ns is None:
        return {"held_until_reset": None if stopped is None else False, "moving_after_reset_ms": None, "ok": False}
    held = not any(s.robot == robot and s.mode == "moving" and stopped <= s.stamp_ns < reset_ns for s in w.statuses)
    after = min((s.stamp_ns for s in w.statuses if s.robot == robot and s.mode == "moving" and s.stamp_ns >= reset_ns), default=None)
    return {"held_until_reset": held, "held_ms": round((reset_ns - stopped) / 1e6, 1),
            "moving_after_reset_ms": None if after is None else round((after - reset_ns) / 1e6, 1), "ok": held and after is not None}
