"""What a run of the system measured, from what it put on the wire: the paper's latency table,
detections per object, false stops, curtain rates, and a timeline figure of one incident.

Pure functions over a ``Recording`` (filled by ``deploy.observe.Observer`` during a run), so
every figure in a report comes from the run itself; the paper's numbers appear only beside
them, for comparison. Never imports a service.
"""

from __future__ import annotations

import bisect
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.messages import Incident, IntrusionEvent

# The paper's Table II (median ms from the intrusion) and Table I, for comparison only.
PAPER_LATENCY_MS = {
    "planar": {"detected": 42, "stop_issued": 91, "stopped": 374, "curtain_hz": 24},
    "dynamic": {"detected": 143, "stop_issued": 192, "stopped": 475, "curtain_hz": 7},
}
PAPER_DETECTION = {"human": (20, 20), "cap": (20, 20), "paper_ball": (18, 20), "lego_4x2": (15, 20)}
EVENTS = ("detected", "stop_issued", "stopped")


@dataclass
class DetectionRecord:
    """One Detection as observed: when, how many hits, and which actors the hits lay on."""

    capture_ns: int
    recv_ns: int
    hits: int
    actor_hits: dict[str, int]
    curtain_age_ns: int
    healthy: bool
    stamp_ns: int = 0  # publication: the driver has processed the frame (0 = not recorded)
    actor_robots: dict[str, list[str]] = field(default_factory=dict)  # actor -> owners of the columns its hits lay in (empty = not recorded)


@dataclass
class CurtainRecord:
    stamp_ns: int
    plan_ns: int
    feasible: bool
    margin_m: float
    flagged: list[str]
    joint_age_ns: int = 0  # the curtain's stamp minus the oldest joint stamp it was planned with (0 = none)


@dataclass
class Recording:
    """Everything an observer saw during one run (wall-clock ns stamps)."""

    started_ns: int = 0
    ended_ns: int = 0
    sensor_modes: dict[str, str] = field(default_factory=dict)  # sensor -> "dynamic" | "planar"
    guards: dict[str, list[str]] = field(default_factory=dict)  # sensor -> robots
    actor_kinds: dict[str, str] = field(default_factory=dict)  # actor -> human | hand | cap | paper_ball | lego_4x2
    intrusions: list[IntrusionEvent] = field(default_factory=list)
    plane_crossings: dict[str, dict[str, int]] = field(default_factory=dict)  # planar sensor -> actor -> first reached its curtain (ns)
    # sensor -> actor -> instants its surface came into the lit slab of the curtain in force (ns)
    curtain_entries: dict[str, dict[str, list[int]]] = field(default_factory=dict)
    # the same, per robot, for the curtain's columns that robot owns: sensor -> robot -> actor -> ns
    robot_curtain_entries: dict[str, dict[str, dict[str, list[int]]]] = field(default_factory=dict)
    incidents: dict[str, Incident] = field(default_factory=dict)  # latest version per incident id
    detections: dict[str, list[DetectionRecord]] = field(default_factory=dict)
    curtains: dict[str, list[CurtainRecord]] = field(default_factory=dict)
    states: list[tuple[int, dict[str, str]]] = field(default_factory=list)  # (stamp_ns: published, robot -> state)
    statuses: dict[str, list[tuple[int, str, float]]] = field(default_factory=dict)  # robot -> (stamp, mode, speed)
    notes: list[str] = field(default_factory=list)  # how the run was set up, printed in the report
    stop_scenes: dict[str, "StopScene"] = field(default_factory=dict)  # intrusion incident id -> the cell at its stop
    world_stamps_ns: list[int] = field(default_factory=list)  # sim_time_ns of every world snapshot received
    adaptation: dict[str, Any] = field(default_factory=dict)  # the demo's warm-ups and what they lowered (deploy.adapt)

    def sensor_of(self, robot: str) -> str | None:
        for s, robots in self.guards.items():
            if robot in robots:
                return s
        return None


@dataclass
class StopScene:
    """The cell at the moment of an intrusion stop (the permit withdrawal), as arrays in world
    (m) ready to draw: built by the observer with ``deploy.view.geometry``."""

    incident_id: str
    robot: str
    sensor: str
    t_ns: int
    focus_world: np.ndarray  # (3,) where to centre the picture: the stopped robot's base
    robots: list[tuple[str, tuple[int, int, int], Any]]  # (id, rgb as drawn: red once stopping, geometry.RobotPrimitives)
    curtains: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]  # (sensor, vertices (V, 3), triangles (T, 3), rgb (V, 3) uint8)
    sensors: list[tuple[str, np.ndarray, np.ndarray]]  # (id, origin (3,), frustum corners at 1 m (4, 3))
    hits_world: np.ndarray  # (K, 3) the hits that tripped the stop
    hit_rgb: tuple[int, int, int]
    actors: list[Any] = field(default_factory=list)  # common.messages.Shape, ground truth (simulated cells)
    boxes: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # static boxes: (centre (3,), size (3,))
    floor_m: tuple[float, float] = (0.0, 0.0)  # the cell's size in x and y


# --------------------------------------------------------------------------- latency


@dataclass
class Trial:
    """One intrusion matched to the stop it caused (ms from the intrusion)."""

    actor: str
    robot: str
    mode: str
    intrusion_ns: int
    incident_id: str
    detected_ms: float
    stop_issued_ms: float
    stopped_ms: float | None


@dataclass(frozen=True)
class GroundTruth:
    """The instant an actor intruded, from the simulator: into a robot's protective zone
    (dynamic curtains guard the zone), or onto a fixed planar curtain (which guards a plane)."""

    actor: str
    robots: tuple[str, ...]  # whose stop it can cause
    intrusion_ns: int
    mode: str  # the curtain mode of the sensor concerned

    @property
    def robot(self) -> str:
        return "/".join(self.robots)


def ground_truth(rec: Recording) -> list[GroundTruth]:
    """Every intrusion of the run in time order: zone entries of the robots of dynamic-curtain
    sensors, and first contacts with each planar sensor's curtain (the paper times its planar
    column from the object reaching the plane, which lies in front of the robots' zones)."""
    events = []
    for ev in rec.intrusions:
        mode = rec.sensor_modes.get(rec.sensor_of(ev.robot) or "", "dynamic")
        if mode != "planar":
            events.append(GroundTruth(ev.actor, (ev.robot,), ev.intrusion_ns, mode))
    for sensor, crossings in rec.plane_crossings.items():
        for actor, t_ns in crossings.items():
            events.append(GroundTruth(actor, tuple(rec.guards.get(sensor, [])), t_ns, "planar"))
    return sorted(events, key=lambda e: e.intrusion_ns)


def _states_at(rec: Recording):
    """``state_at(robot, t_ns)``: the robot's arbiter state at t from the recorded ArbiterStates,
    by their publication stamps (None when none was published before t)."""
    states = sorted(rec.states, key=lambda st: st[0])
    stamps = [t for t, _ in states]

    def state_at(robot: str, t_ns: int) -> str | None:
        k = bisect.bisect_right(stamps, t_ns) - 1
        return states[k][1].get(robot) if k >= 0 else None

    return state_at


def _resumes(rec: Recording):
    """``resumed_before(robot, t_ns)``: the last instant before t at which the robot's recorded
    arbiter state became RUNNING (0 when it was running from the first state recorded)."""
    states = sorted(rec.states, key=lambda st: st[0])
    starts: dict[str, list[int]] = {}
    prev: dict[str, str | None] = {}
    for t, by_robot in states:
        for robot, state in by_robot.items():
            if state == "RUNNING" and prev.get(robot) != "RUNNING":
                starts.setdefault(robot, []).append(t if robot in prev else 0)
            prev[robot] = state

    def resumed_before(robot: str, t_ns: int) -> int:
        ts = starts.get(robot, [])
        k = bisect.bisect_left(ts, t_ns) - 1
        return ts[k] if k >= 0 else 0

    return resumed_before


def _first_hit_actors(rec: Recording, inc: Incident) -> dict[str, int]:
    """The actors the hits of an incident's first hit frame lay on (ground truth), if recorded."""
    frames = rec.detections.get(inc.sensor, [])
    if not frames:
        return {}
    k = int(np.argmin([abs(f.capture_ns - inc.first_hit_capture_ns) for f in frames]))
    return frames[k].actor_hits if abs(frames[k].capture_ns - inc.first_hit_capture_ns) <= 10_000_000 else {}


MATCH_WINDOW_S = 2.0  # a stop up to this long after an intrusion answers it


def match_trials(rec: Recording, *, window_s: float = MATCH_WINDOW_S, lead_s: float = 3.0) -> tuple[list[Trial], list[GroundTruth]]:
    """Pair each intrusion (:func:`ground_truth`) with the intrusion stop of its robot (or, for a
    planar curtain, of any robot its sensor guards) that it caused: the first one from 0.5 s
    before to window_s after it, or from lead_s before when the stop's first hit frame had hits
    on that very actor (a dynamic curtain, grown with the robot's motion, can catch a slow hand
    well before it reaches the protective zone).

    ``detected`` is the capture time of the first frame of the run of hit frames that tripped
    the stop (the incident's ``first_hit_capture_ns``); ``stop_issued`` the permit withdrawal;
    ``stopped`` the robot's report of being at rest. Intrusions into a robot that was already
    stopped, or that no stop followed within window_s, are returned separately."""
    used: set[str] = set()
    trials: list[Trial] = []
    unmatched: list[GroundTruth] = []
    stops = sorted((i for i in rec.incidents.values() if i.cause == "intrusion"), key=lambda i: i.permit_withdrawn_ns)
    state_at = _states_at(rec)
    for ev in ground_truth(rec):
        best = None
        for inc in stops:
            if inc.robot not in ev.robots or inc.incident_id in used:
                continue
            dt = (inc.permit_withdrawn_ns - ev.intrusion_ns) / 1e9
            if dt > 0 and state_at(inc.robot, ev.intrusion_ns) not in (None, "RUNNING"):
                continue  # the robot was already stopped: a later stop is a re-stop, not this one's
            if -0.5 <= dt <= window_s or (-lead_s <= dt < -0.5 and ev.actor in _first_hit_actors(rec, inc)):
                best = inc
                break
        if best is None:
            unmatched.append(ev)
            continue
        used.add(best.incident_id)
        trials.append(Trial(
            actor=ev.actor, robot=best.robot, mode=ev.mode, intrusion_ns=ev.intrusion_ns,
            incident_id=best.incident_id,
            detected_ms=(best.first_hit_capture_ns - ev.intrusion_ns) / 1e6,
            stop_issued_ms=(best.permit_withdrawn_ns - ev.intrusion_ns) / 1e6,
            stopped_ms=(best.robot_stopped_ns - ev.intrusion_ns) / 1e6 if best.robot_stopped_ns else None,
        ))
    return trials, unmatched


# Actors that stay in a curtain long enough to owe a stop: a thrown object crosses one in a
# frame or two, which the debounce (K frames) deliberately does not stop for (interference lasts
# as long); throws are counted by detection (detections_per_actor), as the paper counts them.
STAYING_KINDS = ("human", "hand")


def missed_intrusions(rec: Recording, unmatched: list[GroundTruth]) -> list[GroundTruth]:
    """The intrusions no stop answered (of :func:`match_trials`' unmatched ones): those of a
    person or a hand (:data:`STAYING_KINDS`; an actor of unknown kind counts) into a robot that
    was running — not already stopping or stopped for an earlier cause — when it intruded. A
    safety failure of the run, not a matter of latency."""
    state_at = _states_at(rec)
    return [e for e in unmatched if rec.actor_kinds.get(e.actor, "human") in STAYING_KINDS
            and any(state_at(r, e.intrusion_ns) in (None, "RUNNING") for r in e.robots)]


def _stat(values: list[float], q: float) -> float | None:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.percentile(vals, q)) if vals else None


def latency_table(trials: list[Trial], mode: str, curtain_hz: float | None) -> dict[str, Any]:
    """``{"trials", "curtain_hz", "median_ms": {...}, "p95_ms": {...}}`` for one curtain mode."""
    sel = [t for t in trials if t.mode == mode]
    col = {"detected": [t.detected_ms for t in sel], "stop_issued": [t.stop_issued_ms for t in sel],
           "stopped": [t.stopped_ms for t in sel]}
    return {
        "trials": len(sel),
        "curtain_hz": curtain_hz,
        "median_ms": {k: _stat(v, 50) for k, v in col.items()},
        "p95_ms": {k: _stat(v, 95) for k, v in col.items()},
    }


# An actor's entry into the curtain answers a stop when it comes at most this long before the
# trial's own intrusion instant (a dynamic curtain lies outside the zone by the robot's speed
# term: the hand crosses it up to ~0.5 s before it reaches the zone) and before the stop.
CURTAIN_LEAD_S = 3.0


def curtain_trials(rec: Recording, trials: list[Trial], *, lead_s: float = CURTAIN_LEAD_S) -> list[dict[str, Any]]:
    """Per trial, timed from the paper's instant: the first time the actor's surface came into the
    lit slab of the curtain in force on the stopping sensor (``Recording.curtain_entries``; for a
    dynamic curtain, of the columns the stopped robot owns, ``robot_curtain_entries``, when
    recorded: ``entry_of = "own"``; else the whole curtain: ``"other_columns"``), from lead_s
    before the trial's intrusion to the stop. ``first_hit_ms``: the first
    frame of that sensor with hits on the actor (ground-truth attribution; for a dynamic curtain
    in the robot's columns, when recorded) from half a frame before the entry
    (the frame exposing at the entry); ``detected_ms``, ``stop_issued_ms``, ``stopped_ms`` as in
    :func:`match_trials`. ``entry_ns`` is None when no entry was found (the times then too).
    Only entries since the robot last began running count (an earlier one was answered by the
    earlier stop, whatever its cause); an actor still in the curtain from before then, so that
    the robot resumed with it in the slab, has no crossing to time (``entry_of =
    "before_resume"``, its first entry in ``entry_ns``, times None)."""
    out = []
    resumed_before = _resumes(rec)
    for t in trials:
        inc = rec.incidents.get(t.incident_id)
        row: dict[str, Any] = {"actor": t.actor, "robot": t.robot, "mode": t.mode, "incident_id": t.incident_id,
                               "entry_ns": None, "entry_of": None, "first_hit_ms": None, "detected_ms": None, "stop_issued_ms": None, "stopped_ms": None}
        out.append(row)
        if inc is None:
            continue
        def window(pool: dict[str, list[int]]) -> list[int]:
            return [e for e in pool.get(t.actor, []) if t.intrusion_ns - lead_s * 1e9 <= e <= inc.permit_withdrawn_ns]


        # a dynamic curtain guards each robot with its own columns: the robot's, when recorded;
        # the whole curtain when the actor never came into them (the arbiter maps hits to robots
        # by where they are, and hits in a neighbour's columns can stop this one)
        per_robot = t.mode != "planar" and inc.sensor in rec.robot_curtain_entries
        entries = window(rec.robot_curtain_entries[inc.sensor].get(inc.robot, {})) if per_robot else window(rec.curtain_entries.get(inc.sensor, {}))
        entry_of = "own"
        if not entries and per_robot:
            per_robot, entry_of = False, "other_columns"
            entries = window(rec.curtain_entries.get(inc.sensor, {}))
        if not entries:
            continue
        since = [e for e in entries if e >= resumed_before(t.robot, inc.permit_withdrawn_ns)]
        if not since:
            row.update(entry_ns=entries[0], entry_of="before_resume")
            continue
        t0 = since[0]
        dets = rec.detections.get(inc.sensor, [])
        caps = np.array([d.capture_ns for d in dets], dtype=np.int64)
        half_ns = 0.5 * float(np.median(np.diff(caps))) if caps.size > 1 else 0.0

        def on_actor(d: DetectionRecord) -> bool:
            return t.actor in d.actor_hits and (not per_robot or not d.actor_robots or inc.robot in d.actor_robots.get(t.actor, ()))

        first = next((d.capture_ns for d in dets if on_actor(d) and t0 - half_ns <= d.capture_ns <= inc.permit_withdrawn_ns), None)
        row.update(entry_ns=t0, entry_of=entry_of, first_hit_ms=None if first is None else (first - t0) / 1e6,
                   detected_ms=(inc.first_hit_capture_ns - t0) / 1e6, stop_issued_ms=(inc.permit_withdrawn_ns - t0) / 1e6,
                   stopped_ms=(inc.robot_stopped_ns - t0) / 1e6 if inc.robot_stopped_ns else None)
    return out


CURTAIN_EVENTS = ("first_hit", *EVENTS)


def latency_from_curtain(rec: Recording, trials: list[Trial], mode: str) -> dict[str, Any]:
    """``{"trials", "other_columns", "no_entry", "median_ms": {...}, "p95_ms": {...}}`` for one
    curtain mode, timed from the actor's entry into the lit slab of the curtain in force
    (:func:`curtain_trials`): ``first_hit``, ``detected``, ``stop_issued``, ``stopped``. Left out of
    the figures: ``other_columns``, the dynamic stops of a robot whose own columns the actor never
    entered (hits elsewhere on the curtain, mapped to it by where they lay: a neighbour's stop, not
    the curtain answering an entry; in ``curtain_trials`` with ``entry_of = "other_columns"``),
    ``before_resume``, the actors already in the curtain when the robot last resumed (no crossing
    to time, see :func:`curtain_trials`), and ``no_entry``, the trials for which no entry was found at all."""
    rows = [r for r in curtain_trials(rec, trials) if r["mode"] == mode]
    timed = [r for r in rows if r["entry_of"] == "own"]
    col = {k: [r[f"{k}_ms"] for r in timed] for k in CURTAIN_EVENTS}
    return {"trials": len(timed), "other_columns": sum(1 for r in rows if r["entry_of"] == "other_columns"),
            "before_resume": sum(1 for r in rows if r["entry_of"] == "before_resume"),
            "no_entry": sum(1 for r in rows if r["entry_ns"] is None),
            "median_ms": {k: _stat(v, 50) for k, v in col.items()}, "p95_ms": {k: _stat(v, 95) for k, v in col.items()}}


def stop_after_frame(rec: Recording) -> dict[str, Any]:
    """Over every intrusion stop: the time from the publication of the Detection that tripped it
    (the driver has processed the frame) to the permit withdrawal (the arbiter has published
    it). The tripping Detection is the sensor's last one published before the arbiter received
    it (the incident's ``detection_ns``); both stamps are wall clock of this machine."""
    stamps = {s: sorted(d.stamp_ns for d in dets if d.stamp_ns) for s, dets in rec.detections.items()}
    period = {s: float(np.median(np.diff(st))) if len(st) > 1 else math.inf for s, st in stamps.items()}  # its Detections' spacing
    vals = []
    unresolved = 0
    for inc in rec.incidents.values():
        st = stamps.get(inc.sensor)
        if inc.cause != "intrusion" or not inc.permit_withdrawn_ns or not st:
            continue
        i = bisect.bisect_right(st, inc.detection_ns) - 1
        # The observer may have missed the tripping Detection (its subscriber runs on the same
        # loaded machine): the last one it holds is then older than a frame or two before the
        # arbiter's receipt, and would time the stop from the wrong frame.
        if i < 0 or inc.detection_ns - st[i] > 2 * period[inc.sensor]:
            unresolved += 1
            continue
        vals.append((inc.permit_withdrawn_ns - st[i]) / 1e6)
    return {"stops": len(vals), "median_ms": _stat(vals, 50), "p95_ms": _stat(vals, 95), "max_ms": max(vals) if vals else None,
            "unresolved": unresolved}


# --------------------------------------------------------------------------- rates


def curtain_rates(rec: Recording) -> dict[str, dict[str, Any]]:
    """Per sensor: planned curtains/s, safety frames/s, curtain age and planning time."""
    out: dict[str, dict[str, Any]] = {}
    span_s = max(1e-9, (rec.ended_ns - rec.started_ns) / 1e9)
    for sensor in sorted(set(rec.curtains) | set(rec.detections)):
        cur = rec.curtains.get(sensor, [])
        det = rec.detections.get(sensor, [])
        cur_span = (cur[-1].stamp_ns - cur[0].stamp_ns) / 1e9 if len(cur) > 1 else span_s
        det_span = (det[-1].capture_ns - det[0].capture_ns) / 1e9 if len(det) > 1 else span_s
        ages = [d.curtain_age_ns / 1e6 for d in det]
        gaps = np.diff([d.capture_ns for d in det]) / 1e6 if len(det) > 1 else np.zeros(0)
        out[sensor] = {
            "mode": rec.sensor_modes.get(sensor, "dynamic"),
            "curtains_hz": (len(cur) - 1) / cur_span if len(cur) > 1 else 0.0,
            "safety_frames_hz": (len(det) - 1) / det_span if len(det) > 1 else 0.0,
            "plan_ms_p50": _stat([c.plan_ns / 1e6 for c in cur], 50),
            "plan_ms_p99": _stat([c.plan_ns / 1e6 for c in cur], 99),
            "curtain_age_ms_p50": _stat(ages, 50),
            "curtain_age_ms_p99": _stat(ages, 99),
            "frame_gap_ms_max": float(gaps.max()) if gaps.size else None,
            "infeasible_curtains": sum(1 for c in cur if not c.feasible),
            "margin_m_p50": _stat([c.margin_m for c in cur], 50),
        }
    return out


# --------------------------------------------------------------------------- objects, stops


def detections_per_actor(rec: Recording) -> dict[str, dict[str, Any]]:
    """Per actor: its kind, whether any safety frame had hits on it, and in how many frames."""
    frames: dict[str, int] = {a: 0 for a in rec.actor_kinds}
    hits: dict[str, int] = {a: 0 for a in rec.actor_kinds}
    for dets in rec.detections.values():
        for d in dets:
            for actor, n in d.actor_hits.items():
                if actor in frames:
                    frames[actor] += 1
                    hits[actor] += n
    return {a: {"kind": rec.actor_kinds[a], "detected": frames[a] > 0, "frames": frames[a], "hits": hits[a]}
            for a in sorted(rec.actor_kinds)}


def stops_summary(rec: Recording, trials: list[Trial]) -> dict[str, Any]:
    """Every stop by cause. An intrusion stop is false when neither an actor's intrusion on that
    robot around it nor the hits that tripped it (its first hit frame, attributed with ground
    truth) involve any actor: a person passing close to an arm it never reached still trips a
    curtain for real."""
    matched = {t.incident_id for t in trials}
    events = ground_truth(rec)
    by_cause: dict[str, int] = {}
    false_stops = []
    for inc in rec.incidents.values():
        by_cause[inc.cause] = by_cause.get(inc.cause, 0) + 1
        if inc.cause == "intrusion" and inc.incident_id not in matched:
            # an actor intruding on the robot (its zone, or its sensor's planar curtain) in the
            # 3 s before the stop (or just after) explains it
            near = [e for e in events if inc.robot in e.robots and -3e9 <= e.intrusion_ns - inc.permit_withdrawn_ns <= 0.5e9]
            if not near and not _first_hit_actors(rec, inc):
                false_stops.append({"incident_id": inc.incident_id, "robot": inc.robot, "sensor": inc.sensor,
                                    "at_s": (inc.permit_withdrawn_ns - rec.started_ns) / 1e9, "detail": inc.detail})
    return {"stops": len(rec.incidents), "by_cause": by_cause, "false_stops": false_stops}


# --------------------------------------------------------------------------- report


def _intrusion_row(rec: Recording, e: GroundTruth) -> dict[str, Any]:
    return {"actor": e.actor, "robot": e.robot, "at_s": (e.intrusion_ns - rec.started_ns) / 1e9}


def build_report(rec: Recording) -> dict[str, Any]:
    """The whole report as a JSON-able dict."""
    trials, unmatched = match_trials(rec)
    missed = missed_intrusions(rec, unmatched)
    rates = curtain_rates(rec)
    hz = {m: _stat([r["safety_frames_hz"] for r in rates.values() if r["mode"] == m], 50) for m in ("planar", "dynamic")}
    return {
        "duration_s": (rec.ended_ns - rec.started_ns) / 1e9,
        "notes": list(rec.notes),
        "latency": {m: latency_table(trials, m, hz[m]) for m in ("planar", "dynamic")},  # from the zone entry / plane reached
        "latency_from_curtain": {m: latency_from_curtain(rec, trials, m) for m in ("planar", "dynamic")},
        "paper_latency_ms": PAPER_LATENCY_MS,
        "trials": [t.__dict__ for t in trials],
        "intrusions_missed": [_intrusion_row(rec, e) for e in missed],
        "intrusions_without_new_stop": [_intrusion_row(rec, e) for e in unmatched if e not in missed],
        "detections_per_actor": detections_per_actor(rec),
        "stops": stops_summary(rec, trials),
        "stop_after_frame": stop_after_frame(rec),
        "curtain_rates": rates,
    }


def _fmt(v: Any) -> str:
    return "-" if v is None else f"{v:.0f}"


def render_markdown(report: dict[str, Any]) -> str:
    """The report as markdown, the paper's figures beside ours."""
    lat = report["latency"]
    lines = [f"# plcsafe run report ({report['duration_s']:.0f} s)", ""] + [f"- {n}" for n in report.get("notes", [])]
    names = {"detected": "intrusion detected", "stop_issued": "STOP issued", "stopped": "robot stopped"}
    fc = report.get("latency_from_curtain")
    if fc:
        lines += ["", "## Latency from the curtain (median ms; the paper's instant: the object's surface first inside the lit slab of the curtain in force, simulator ground truth)", "",
                  "| event | planar (ours) | planar (paper) | dynamic (ours) | dynamic (paper) |", "|---|---|---|---|---|",
                  "| object entered the curtain | 0 | 0 | 0 | 0 |",
                  f"| first frame with hits on it | {_fmt(fc['planar']['median_ms']['first_hit'])} | - | {_fmt(fc['dynamic']['median_ms']['first_hit'])} | - |"]
        for ev in EVENTS:
            lines.append(f"| {names[ev]} | {_fmt(fc['planar']['median_ms'][ev])} | {PAPER_LATENCY_MS['planar'][ev]} | "
                         f"{_fmt(fc['dynamic']['median_ms'][ev])} | {PAPER_LATENCY_MS['dynamic'][ev]} |")
        lines.append(f"| trials | {fc['planar']['trials']} | - | {fc['dynamic']['trials']} | - |")
    lines += ["", "## Latency from the zone entry (median ms; planar: from the object reaching the plane; dynamic: from it entering the robot's protective zone, negative = before)", "",
              "| event | planar (ours) | planar (paper) | dynamic (ours) | dynamic (paper) |", "|---|---|---|---|---|",
              "| object intruded | 0 | 0 | 0 | 0 |"]
    for ev in EVENTS:
        lines.append(f"| {names[ev]} | {_fmt(lat['planar']['median_ms'][ev])} | {PAPER_LATENCY_MS['planar'][ev]} | "
                     f"{_fmt(lat['dynamic']['median_ms'][ev])} | {PAPER_LATENCY_MS['dynamic'][ev]} |")
    lines.append(f"| trials | {lat['planar']['trials']} | - | {lat['dynamic']['trials']} | - |")
    lines.append(f"| safety curtain rate, Hz | {_fmt(lat['planar']['curtain_hz'])} | 24 | {_fmt(lat['dynamic']['curtain_hz'])} | 7 |")
    saf = report.get("stop_after_frame")
    if saf and saf["stops"]:
        lines += ["", f"STOP issued after the detecting frame was processed (its Detection published -> permit withdrawn), "
                      f"over {saf['stops']} intrusion stops ({saf.get('unresolved', 0)} whose tripping Detection the observer missed left out): median {_fmt2(saf['median_ms'])} ms, p95 {_fmt2(saf['p95_ms'])} ms, max {_fmt2(saf['max_ms'])} ms."]
    lines += ["", "## Detections per object", "", "| actor | kind | detected | frames with hits | hits |", "|---|---|---|---|---|"]
    for actor, d in report["detections_per_actor"].items():
        lines.append(f"| {actor} | {d['kind']} | {'yes' if d['detected'] else 'no'} | {d['frames']} | {d['hits']} |")
    st = report["stops"]
    lines += ["", "## Stops", "", f"{st['stops']} stops; by cause: " + (", ".join(f"{k} {v}" for k, v in sorted(st["by_cause"].items())) or "none"),
              f"False stops (intrusion stops no actor explains): {len(st['false_stops'])}"]
    for f in st["false_stops"]:
        lines.append(f"- {f['robot']} at {f['at_s']:.1f} s ({f['sensor']}): {f['detail']}")
    missed = report.get("intrusions_missed", [])
    lines.append(f"Intrusions into a running robot that no stop answered within {MATCH_WINDOW_S:g} s (missed): {len(missed)}")
    for m in missed:
        lines.append(f"- {m['actor']} into {m['robot']} at {m['at_s']:.1f} s")
    if report["intrusions_without_new_stop"]:
        lines.append(f"Intrusions with no stop of their own (into a robot already stopped, or a thrown object's crossing): {len(report['intrusions_without_new_stop'])}")
    lines += ["", "## Curtains", "", "| sensor | mode | curtains/s | safety frames/s | plan ms p50 / p99 | curtain age ms p50 / p99 | max frame gap ms | margin m |",
              "|---|---|---|---|---|---|---|---|"]
    for s, r in report["curtain_rates"].items():
        lines.append(f"| {s} | {r['mode']} | {r['curtains_hz']:.1f} | {r['safety_frames_hz']:.1f} | "
                     f"{_fmt2(r['plan_ms_p50'])} / {_fmt2(r['plan_ms_p99'])} | {_fmt2(r['curtain_age_ms_p50'])} / {_fmt2(r['curtain_age_ms_p99'])} | "
                     f"{_fmt2(r['frame_gap_ms_max'])} | {_fmt2(r['margin_m_p50'])} |")
    return "\n".join(lines) + "\n"


def _fmt2(v: Any) -> str:
    return "-" if v is None else f"{v:.2f}"


def plot_incident_timeline(rec: Recording, trial: Trial, path: Path) -> None:
    """A PNG of one incident: the robot's speed and mode, the hit counts of its sensor's frames,
    and the intrusion -> detected -> STOP issued -> stopped markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t0 = trial.intrusion_ns
    lo, hi = t0 - int(0.5e9), t0 + int(1.5e9)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    st = [(t, m, v) for t, m, v in rec.statuses.get(trial.robot, []) if lo <= t <= hi]
    if st:
        ax1.step([(t - t0) / 1e6 for t, _, _ in st], [v for _, _, v in st], where="post", color="tab:blue", label="robot speed")
    ax1.set_ylabel("fastest point, m/s")
    ax1.set_title(f"{trial.robot}: {trial.actor} intrudes ({trial.mode} curtains)")
    sensor = rec.sensor_of(trial.robot)
    dets = [d for d in rec.detections.get(sensor or "", []) if lo <= d.capture_ns <= hi]
    ax2.bar([(d.capture_ns - t0) / 1e6 for d in dets], [d.hits for d in dets], width=12, color="tab:orange", label="hits per safety frame")
    ax2.set_ylabel("hits")
    ax2.set_xlabel("ms from the intrusion (ground truth)")
    marks = [("intruded", 0.0, "k"), ("detected", trial.detected_ms, "tab:orange"), ("STOP issued", trial.stop_issued_ms, "tab:red")]
    if trial.stopped_ms is not None:
        marks.append(("stopped", trial.stopped_ms, "tab:green"))
    top = ax1.get_ylim()[1]
    for i, (label, x, color) in enumerate(marks):
        for ax in (ax1, ax2):
            ax.axvline(x, color=color, linestyle="--", linewidth=1)
        # staggered heights: the marks are often a few ms apart
        ax1.annotate(f"{label} {x:.0f} ms", (x, top * (0.92 - 0.14 * i)), fontsize=8, color=color, ha="left",
                     bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.8, "pad": 1})
    for ax in (ax1, ax2):
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _rgb(c: Any, alpha: float | None = None) -> tuple[float, ...]:
    rgb = tuple(float(v) / 255.0 for v in c[:3])
    return rgb if alpha is None else (*rgb, alpha)


def _cylinder_mesh(world_from_prim: np.ndarray, radius_m: float, length_m: float, n: int = 14) -> tuple[np.ndarray, ...]:
    """(X, Y, Z) grids of a cylinder's side along its local z, centred (for plot_surface)."""
    a = np.linspace(0, 2 * np.pi, n)
    z = np.array([-0.5, 0.5]) * length_m
    aa, zz = np.meshgrid(a, z)
    local = np.stack([radius_m * np.cos(aa), radius_m * np.sin(aa), zz], axis=-1)
    world = local @ world_from_prim[:3, :3].T + world_from_prim[:3, 3]
    return world[..., 0], world[..., 1], world[..., 2]


def _sphere_mesh(center: np.ndarray, radius_m: float, n: int = 10) -> tuple[np.ndarray, ...]:
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, n), np.linspace(0, np.pi, n))
    return (center[0] + radius_m * np.cos(u) * np.sin(v), center[1] + radius_m * np.sin(u) * np.sin(v), center[2] + radius_m * np.cos(v))


def _box_faces(center: np.ndarray, size: np.ndarray, world_from_box: np.ndarray | None = None) -> list[np.ndarray]:
    h = np.asarray(size, dtype=np.float64) / 2.0
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
    if world_from_box is not None:
        corners = corners @ world_from_box[:3, :3].T
    corners = corners + center
    faces = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    return [corners[list(f)] for f in faces]


def clip_polygon_to_box(poly: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """A convex polygon (N, 3) clipped to the axis-aligned box [lo, hi] (Sutherland-Hodgman);
    (0, 3) when nothing is left. matplotlib's 3D axes do not clip what they draw."""
    out = np.asarray(poly, dtype=np.float64)
    for axis in range(3):
        for bound, sign in ((lo[axis], 1.0), (hi[axis], -1.0)):
            if not len(out):
                return out.reshape(0, 3)
            d = sign * (out[:, axis] - bound)  # >= 0 inside
            nxt = np.roll(out, -1, axis=0)
            dn = np.roll(d, -1)
            pts = []
            for p, q, dp, dq in zip(out, nxt, d, dn):
                if dp >= 0:
                    pts.append(p)
                if (dp >= 0) != (dq >= 0):
                    pts.append(p + (q - p) * (dp / (dp - dq)))
            out = np.array(pts).reshape(-1, 3)
    return out


def _draw_scene(ax: Any, scene: StopScene) -> None:
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    c = scene.focus_world
    span = 1.6
    lo, hi = np.array([c[0] - span, c[1] - span, 0.0]), np.array([c[0] + span, c[1] + span, 2 * span * 0.75])

    def clipped_segments(segs: list[list[np.ndarray]]) -> list[np.ndarray]:
        out = [clip_polygon_to_box(np.array(seg, dtype=np.float64), lo, hi) for seg in segs]
        return [seg[[0, -1]] for seg in out if len(seg) >= 2]

    fx, fy = scene.floor_m
    floor = [np.array(p, dtype=np.float64) for p in ((0, 0, 0), (fx, 0, 0), (fx, fy, 0), (0, fy, 0))]
    edges = clipped_segments([[floor[i], floor[(i + 1) % 4]] for i in range(4)])
    if edges:
        ax.add_collection3d(Line3DCollection(edges, colors="0.6", linewidths=0.8))
    for center, size in scene.boxes:
        if not (np.all(center >= lo) and np.all(center <= hi)):
            continue  # another workstation's table (3D axes do not clip)
        ax.add_collection3d(Poly3DCollection(_box_faces(center, size), facecolor=(0.75, 0.68, 0.55, 0.25), edgecolor=(0.5, 0.45, 0.35, 0.5), linewidth=0.4))
    for sensor, verts, tris, rgb in scene.curtains:
        polys, colors = [], []
        for t in tris:
            if not np.isfinite(verts[t]).all():
                continue  # a column with the laser off has no surface
            clipped = clip_polygon_to_box(verts[t], lo, hi)
            # fanned into triangles: polygons of unequal length make matplotlib pad its face array
            # with uninitialised values, which its autoscaling then reads (NaN axis limits at random)
            for k in range(1, len(clipped) - 1):
                polys.append(np.stack([clipped[0], clipped[k], clipped[k + 1]]))
                colors.append(_rgb(rgb[t[0]], 0.28))
        if polys:
            ax.add_collection3d(Poly3DCollection(polys, facecolors=colors, edgecolor="none"))

    def inside(p: np.ndarray) -> bool:  # what lies outside the picture's box is left out (3D axes do not clip)
        return bool(np.all(p >= lo) and np.all(p <= hi))

    for _rid, rgb, prims in scene.robots:
        if not inside(np.concatenate([prims.cylinder_centers_world, prims.sphere_centers_world, prims.box_centers_world]).mean(axis=0)):
            continue
        for T, r, length in zip(prims.cylinder_world_from_prim, prims.cylinder_radii_m, prims.cylinder_lengths_m):
            ax.plot_surface(*_cylinder_mesh(T, r, length), color=_rgb(rgb), shade=True, linewidth=0, antialiased=False)
        for centre, r in zip(prims.sphere_centers_world, prims.sphere_radii_m):
            ax.plot_surface(*_sphere_mesh(centre, r), color=_rgb(rgb), shade=True, linewidth=0, antialiased=False)
        for T, h in zip(prims.box_world_from_prim, prims.box_half_sizes_m):
            ax.add_collection3d(Poly3DCollection(_box_faces(T[:3, 3], 2 * h, T), facecolor=_rgb(rgb), edgecolor="none"))
    for shape in scene.actors:
        T = np.asarray(shape.world_from_shape)
        if not inside(T[:3, 3]):
            continue
        if shape.kind == "sphere":
            ax.plot_surface(*_sphere_mesh(T[:3, 3], shape.size_m[0]), color=(0.8, 0.25, 0.8), linewidth=0, antialiased=False)
        elif shape.kind in ("capsule", "cylinder"):
            ax.plot_surface(*_cylinder_mesh(T, shape.size_m[0], shape.size_m[1]), color=(0.8, 0.25, 0.8), linewidth=0, antialiased=False)
        else:
            ax.add_collection3d(Poly3DCollection(_box_faces(T[:3, 3], np.asarray(shape.size_m), T), facecolor=(0.8, 0.25, 0.8, 0.9), edgecolor="none"))
    for sid, origin, corners in scene.sensors:
        segs = clipped_segments([[origin, k] for k in corners] + [[corners[i], corners[(i + 1) % 4]] for i in range(4)])
        if segs:
            ax.add_collection3d(Line3DCollection(segs, colors="0.25", linewidths=0.6))
    h = np.array([p for p in scene.hits_world if inside(p)]).reshape(-1, 3)
    if len(h):
        ax.scatter(h[:, 0], h[:, 1], h[:, 2], s=28, color=_rgb(scene.hit_rgb), edgecolors="black", linewidths=0.6, depthshade=False, zorder=10)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect((1, 1, 0.75))
    ax.set_xlabel("x, m", fontsize=7)
    ax.set_ylabel("y, m", fontsize=7)
    ax.set_zlabel("z, m", fontsize=7)
    ax.tick_params(labelsize=6)


def plot_stop_scene(scene: StopScene, path: Path, *, started_ns: int = 0) -> None:
    """A PNG of the cell at an intrusion stop: every robot's collision geometry at its joints then
    (in its colour, red once stopping), the curtains in force (by owner, red for the stopped
    robot), the hits that tripped the stop, the actors (ground truth) and the sensors' frusta;
    in perspective from the open side and from above."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(11, 5.2))
    for k, (elev, azim, title) in enumerate(((24, -62, "from the open side"), (89, -90, "from above"))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        _draw_scene(ax, scene)
        ax.view_init(elev=elev, azim=azim)
        if elev > 80:
            ax.set_proj_type("ortho")
            ax.set_zticks([])
            ax.set_zlabel("")
        ax.set_title(title, fontsize=9)
    at = f" at {(scene.t_ns - started_ns) / 1e9:.1f} s" if started_ns else ""
    fig.suptitle(f"STOP {scene.robot}{at}: intrusion seen by {scene.sensor}, {len(scene.hits_world)} hits", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def stop_images(rec: Recording, out_dir: Path) -> list[dict[str, Any]]:
    """Draw each intrusion stop's scene into out_dir/stop-<n>.png, in time order; one row per image."""
    rows = []
    scenes = sorted((s for s in rec.stop_scenes.values() if s.incident_id in rec.incidents), key=lambda s: s.t_ns)
    for n, scene in enumerate(scenes, 1):
        name = f"stop-{n}.png"
        plot_stop_scene(scene, out_dir / name, started_ns=rec.started_ns)
        rows.append({"incident_id": scene.incident_id, "robot": scene.robot, "sensor": scene.sensor,
                     "at_s": (scene.t_ns - rec.started_ns) / 1e9, "hits": int(len(scene.hits_world)), "png": name})
    return rows


def render_images(report: dict[str, Any]) -> str:
    """The report's figures as markdown: the incident timeline and the cell at each intrusion stop."""
    lines = []
    if report.get("timeline_png"):
        lines += ["", "## Timeline of one incident", "", f"![timeline]({Path(report['timeline_png']).name})"]
    if report.get("stop_images"):
        lines += ["", "## The cell at each intrusion stop", "",
                  "Collision geometry of every robot at its joints at the permit withdrawal (red: stopping or stopped), "
                  "the curtains in force (by owning robot, red for a stopped one), the hits that tripped the stop "
                  "(black-edged), the actors (magenta, ground truth) and the sensors' fields of view."]
        for row in report["stop_images"]:
            lines += ["", f"### {row['robot']} at {row['at_s']:.1f} s ({row['sensor']}, {row['hits']} hits, incident {row['incident_id']})",
                      "", f"![stop of {row['robot']} at {row['at_s']:.1f} s]({row['png']})"]
    return "\n".join(lines) + ("\n" if lines else "")


def write_report(rec: Recording, out_dir: Path) -> dict[str, Any]:
    """Write report.json, report.md, timeline.png (when a trial exists) and stop-<n>.png (one per
    intrusion stop whose scene the observer caught) into out_dir; report.md embeds the images."""
    out_dir.mkdir(parents=True, exist_ok=True)
    report = build_report(rec)
    trials, _ = match_trials(rec)
    with_stop = [t for t in trials if t.stopped_ms is not None] or trials
    if with_stop:
        plot_incident_timeline(rec, with_stop[0], out_dir / "timeline.png")
        report["timeline_png"] = "timeline.png"  # beside report.json: the run's files move together
    report["stop_images"] = stop_images(rec, out_dir)
    (out_dir / "report.json").write_text(json.dumps(report, indent=2, default=float))
    (out_dir / "report.md").write_text(render_markdown(report) + render_images(report))
    return report
