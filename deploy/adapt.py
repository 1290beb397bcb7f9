"""The demo on a slower machine: measure whether every process keeps up, and lower the load until
it does (``plcsafe demo``; docs/experiments.md, "The demo on a slower machine").

A demo run starts with a warm-up: the services and the simulator run, no actor has appeared yet,
and the observer measures what the run will depend on — the simulator's world rate, the age of
the joints the planners plan with and whether any were flagged stale, each sensor's safety-frame
rate against its camera's schedule, how far each driver's Detections lag their capture, and any
watchdog stop. ``decide`` turns those measurements into a verdict: keep the load, or lower it
to the first ``Load`` down the ladder whose estimated cost fits what the machine delivered
(camera rate, then image decimation, then the number of simulated sensors). The demo restarts
the stack at that load and measures again, so the figure that decides is always a measurement,
never the estimate. The run itself is checked the same way at its end: when a person's or a
hand's intrusion found its robot stopped by a watchdog (``intrusions_lost_to_watchdogs``), the
machine did not keep up where it mattered, and the demo runs again lower. The report lists
every check and what it lowered.

Pure functions over a ``deploy.report.Recording`` and plain values: no Zenoh, no processes.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import ConfigError
from deploy.report import STAYING_KINDS, Recording, match_trials

# A process keeps up when it delivers at least this share of its rate...
KEEP_UP_SHARE = 0.9
# ...its Detections are published within this many frame periods of their capture (a driver
# that falls behind works off its buffered slots, and the lag grows)...
DRIVER_LAG_FRAMES = 3.0
# ...and the joints a curtain was planned with are at most this share of the joint watchdog old.
JOINT_AGE_SHARE = 0.5
# A lower load is chosen to cost at most this share of what the machine delivered at the last one.
HEADROOM = 0.8
# Causes of stops that say a process did not keep up (an intrusion is not one: no actor is out yet).
WATCHDOG_CAUSES = ("stale_detections", "curtain_stale", "curtain_flagged", "joints", "liveliness", "health_fault", "decode_error")


@dataclass(frozen=True)
class Load:
    """What the simulated cell asks of the machine."""

    fps: float  # every sensor's camera rate
    decimate: int  # simulated image decimation
    sensors: tuple[str, ...]  # the sensors simulated

    def cost(self, base: "Load") -> float:
        """The drivers' work relative to base: frames/s x pixels per frame x sensors (imaging a
        frame dominates a driver's time and scales with its pixels)."""
        return (self.fps / base.fps) * (base.decimate / self.decimate) ** 2 * (len(self.sensors) / len(base.sensors))

    def text(self) -> str:
        return f"{self.fps:g} Hz cameras, images decimated by {self.decimate}, sensors {', '.join(self.sensors)}"


def ladder(base: Load, keep_sensor: str | None = None, *, fps_steps: tuple[float, ...] = (45.0, 30.0),
           decimate_steps: tuple[int, ...] = (3, 4)) -> list[Load]:
    """The loads to try, from base down: lower camera rates first (the latency grows by a frame
    period, detection stays), then coarser images (small objects may be missed), then one sensor
    (keep_sensor, else the first; half the cell goes unguarded) — each step costing less than the
    one before."""
    out = [base]
    fpss = [base.fps] + [f for f in fps_steps if f < base.fps]
    decs = [base.decimate] + [d for d in decimate_steps if d > base.decimate]
    sensor_sets = [base.sensors]
    if len(base.sensors) > 1:
        sensor_sets.append((keep_sensor if keep_sensor in base.sensors else base.sensors[0],))
    for sensors in sensor_sets:
        for dec in decs:
            for fps in fpss:
                load = Load(fps, dec, sensors)
                if load.cost(base) < out[-1].cost(base) - 1e-9:
                    out.append(load)
    return out


@dataclass
class Warmup:
    """What a warm-up measured (rates in Hz, ages and lags in ms)."""

    seconds: float
    world_hz: float
    world_wanted_hz: float
    safety_hz: dict[str, float] = field(default_factory=dict)
    safety_wanted_hz: dict[str, float] = field(default_factory=dict)
    driver_lag_ms_p95: dict[str, float] = field(default_factory=dict)
    frame_period_ms: float = 0.0
    joint_age_ms_p95: float = 0.0
    joint_budget_ms: float = 0.0
    flagged_curtains: int = 0
    watchdog_stops: dict[str, int] = field(default_factory=dict)

    def shortfalls(self) -> dict[str, float]:
        """Each check that failed -> the share of its need the machine delivered (< 1)."""
        out = {}
        if self.world_hz < KEEP_UP_SHARE * self.world_wanted_hz:
            out["world rate"] = self.world_hz / self.world_wanted_hz
        for s, want in self.safety_wanted_hz.items():
            got = self.safety_hz.get(s, 0.0)
            if got < KEEP_UP_SHARE * want:
                out[f"{s} safety frames"] = got / want
        for s, lag in self.driver_lag_ms_p95.items():
            if lag > DRIVER_LAG_FRAMES * self.frame_period_ms:
                out[f"{s} detection lag"] = DRIVER_LAG_FRAMES * self.frame_period_ms / lag
        if self.joint_age_ms_p95 > JOINT_AGE_SHARE * self.joint_budget_ms:
            out["joint age"] = JOINT_AGE_SHARE * self.joint_budget_ms / self.joint_age_ms_p95
        if self.flagged_curtains:
            out["stale joints flagged"] = min(out.values(), default=KEEP_UP_SHARE)
        if self.watchdog_stops:
            out["watchdog stops"] = min(out.values(), default=KEEP_UP_SHARE)
        return out

    def text(self) -> str:
        frames = ", ".join(f"{s} {self.safety_hz.get(s, 0.0):.1f}/{w:.1f}" for s, w in self.safety_wanted_hz.items())
        lag = ", ".join(f"{s} {v:.0f}" for s, v in self.driver_lag_ms_p95.items())
        stops = f"; watchdog stops {self.watchdog_stops}" if self.watchdog_stops else ""
        return (f"world {self.world_hz:.0f}/{self.world_wanted_hz:.0f} Hz; safety frames/s {frames}; detection lag p95 ms {lag}; "
                f"joint age p95 {self.joint_age_ms_p95:.0f} ms (budget {self.joint_budget_ms:.0f}); flagged curtains {self.flagged_curtains}{stops}")


def measure_warmup(rec: Recording, since_ns: int, until_ns: int, *, world_wanted_hz: float, safety_share: float, fps: float,
                   joint_budget_s: float) -> Warmup:
    """The warm-up's figures from what the observer recorded between since_ns and until_ns."""
    span_s = max(1e-9, (until_ns - since_ns) / 1e9)
    worlds = [t for t in rec.world_stamps_ns if since_ns <= t < until_ns]
    w = Warmup(seconds=span_s, world_hz=len(worlds) / span_s, world_wanted_hz=world_wanted_hz, frame_period_ms=1e3 / fps,
               joint_budget_ms=joint_budget_s * 1e3)
    for s in rec.sensor_modes:
        dets = [d for d in rec.detections.get(s, []) if since_ns <= d.capture_ns < until_ns]
        w.safety_wanted_hz[s] = fps * safety_share
        w.safety_hz[s] = len(dets) / span_s
        lags = [(d.stamp_ns - d.capture_ns) / 1e6 for d in dets if d.stamp_ns]
        w.driver_lag_ms_p95[s] = float(np.percentile(lags, 95)) if lags else float("inf")
    curtains = [c for cs in rec.curtains.values() for c in cs if since_ns <= c.stamp_ns < until_ns]
    ages = [c.joint_age_ns / 1e6 for c in curtains if c.joint_age_ns]
    w.joint_age_ms_p95 = float(np.percentile(ages, 95)) if ages else 0.0
    w.flagged_curtains = sum(1 for c in curtains if c.flagged)
    for inc in rec.incidents.values():
        if inc.cause in WATCHDOG_CAUSES and since_ns <= inc.permit_withdrawn_ns < until_ns:
            w.watchdog_stops[inc.cause] = w.watchdog_stops.get(inc.cause, 0) + 1
    return w


@dataclass(frozen=True)
class Decision:
    """Keep the load (next is None) or restart at next; why, in words for the report."""

    load: Load
    next: Load | None
    why: str


def decide(load: Load, warmup: Warmup, loads: list[Load]) -> Decision:
    """Keep load when every process kept up in the warm-up; else the first load further down
    ``loads`` whose cost is at most HEADROOM x (the share the worst-off process got) x the current
    one's, or the last of the ladder when none is that cheap; keep the current one (and say it
    does not keep up) when it is the last already."""
    short = warmup.shortfalls()
    if not short:
        return Decision(load, None, f"kept up: {warmup.text()}")
    worst = min(short.values())
    what = ", ".join(f"{k} {v:.0%}" for k, v in sorted(short.items(), key=lambda kv: kv[1]))
    base = loads[0]
    below = loads[loads.index(load) + 1:] if load in loads else []
    if not below:
        return Decision(load, None, f"did not keep up ({what}) and nothing is left to lower: {warmup.text()}")
    budget = HEADROOM * worst * load.cost(base)
    nxt = next((c for c in below if c.cost(base) <= budget), below[-1])
    return Decision(load, nxt, f"did not keep up ({what}): lowering to {nxt.text()}")


def intrusions_lost_to_watchdogs(rec: Recording) -> list[str]:
    """The intrusions of people and hands (``report.STAYING_KINDS``) that found their robot
    already stopped by a watchdog (a cause in WATCHDOG_CAUSES, withdrawn in the 5 s before):
    the run did not keep up where it mattered, and its latency table lacks them. Actor ids."""
    _, unmatched = match_trials(rec)
    watchdog = [i for i in rec.incidents.values() if i.cause in WATCHDOG_CAUSES]
    lost = []
    for e in unmatched:
        if rec.actor_kinds.get(e.actor, "human") not in STAYING_KINDS:
            continue
        if any(i.robot in e.robots and 0 <= e.intrusion_ns - i.permit_withdrawn_ns <= 5e9 for i in watchdog):
            lost.append(e.actor)
    return lost


# --------------------------------------------------------------------------- run files


def with_fps(cell_text: str, fps: float, path: Path) -> str:
    """A cell file's text with every sensor's camera rate set to fps."""
    text, n = re.subn(r"(?m)^fps = [^#\n]*", f"fps = {fps:g} ", cell_text)
    if not n:
        raise ConfigError(path, "sensors.fps", "<missing>", "every sensor to set fps explicitly so a run can lower it")
    return text


def shifted_scenario(text: str, delay_s: float) -> str:
    """A scenario's text with every actor starting delay_s later and its duration delay_s longer
    (the warm-up runs before the first actor appears)."""
    text = re.sub(r"(?m)^(start_s = )([0-9.]+)", lambda m: f"{m.group(1)}{float(m.group(2)) + delay_s:.2f}", text)
    return re.sub(r"(?m)^(duration_s = )([0-9.]+)", lambda m: f"{m.group(1)}{float(m.group(2)) + delay_s:.1f}", text)


def summary(attempts: list[tuple[str, Decision, Warmup]]) -> dict[str, Any]:
    """The adaptation's record for the report: every check's phase ("warm-up", "run"), load,
    figures and verdict."""
    return {"attempts": [{"phase": phase, "load": {"fps": d.load.fps, "decimate": d.load.decimate, "sensors": list(d.load.sensors)},
                          "measured": w.__dict__, "shortfalls": w.shortfalls(), "verdict": d.why} for phase, d, w in attempts]}
