"""One code path, two clocks: the stop arbiter's runtime service, unchanged, on a virtual clock
with in-memory dispatch (no Zenoh, no sleep), against a cell played by another service."""

from __future__ import annotations

import numpy as np

from common.messages import Detection, JointState, Permit, RobotStatus
from common.runtime import Input, QoS, Runtime, Service, Timer, VirtualClock
from common.runtime.memory import MemoryBus, MemoryTransport, lockstep
from services.stop_arbiter.core import WATCHED_SERVICES
from services.stop_arbiter.incidents import read_incidents
from services.stop_arbiter.node import ArbiterService
from test_arbiter_support import HOME, T0, base_cell

A = {"gp4-a1", "gp4-a2"}
B = {"gp4-b1", "gp4-b2"}


class CellPlayer(Service):
    """Every robot's joints and every sensor's detections each frame; a robot whose permit is
    refused reports itself stopped; ``silent`` sensors stop sending from ``silent_from_ns``."""

    name = "cell_player"

    def __init__(self, cell, silent: set[str], silent_from_ns: int):
        self.cell, self.keys, self.node_id = cell, cell.keys, "p"
        self.silent, self.silent_from_ns = silent, silent_from_ns
        self.seq = 0
        self.permits: list[tuple[int, str, bool]] = []  # (virtual receive time, robot, allowed)

    def inputs(self):
        return [Input(self.keys.permit(r.id), Permit, self._permit) for r in self.cell.robots]

    def timers(self):
        return [Timer(self._frame, period_s=1.0 / self.cell.sensors[0].fps)]

    def _permit(self, msg: Permit, now_ns: int):
        self.permits.append((now_ns, msg.robot, msg.allowed))
        if msg.allowed:
            return []
        return [(self.keys.status(msg.robot), RobotStatus(stamp_ns=now_ns, seq=self.seq, robot=msg.robot, mode="stopped", speed_mps=0.0), QoS.STATE)]

    def _frame(self, now_ns: int):
        self.seq += 1
        outs = []
        for r in self.cell.robots:
            names = list(self.cell.robot_models[r.id].joint_names)
            outs.append((self.keys.joints(r.id), JointState(stamp_ns=now_ns, seq=self.seq, robot=r.id, names=names, position=HOME, velocity=np.zeros(6)), QoS.SAFETY))
        for s in self.cell.sensors:
            if s.id in self.silent and now_ns >= self.silent_from_ns:
                continue
            outs.append((self.keys.detections(s.id), Detection(
                stamp_ns=now_ns, seq=self.seq, sensor=s.id, device="sim", frame_seq=self.seq, curtain_seq=self.seq, capture_ns=now_ns - 1_000_000,
                kind="safety", points_world=np.zeros((0, 3), np.float32), intensities=np.zeros(0, np.float32),
                owners=np.zeros(0, np.int16), robots=list(s.guards), curtain_age_ns=0, healthy=True,
            ), QoS.SAFETY))
        return outs


def _run(tmp_path, name: str):
    cell = base_cell()
    clock = VirtualClock(T0)
    mem = MemoryBus(clock)
    for s in cell.sensors:  # the drivers and planners are up
        for service in WATCHED_SERVICES:
            mem.token(cell.keys.alive(service, s.id), True)
    silent_from = T0 + 2_000_000_000
    player = CellPlayer(cell, {"plc-blue"}, silent_from)
    arbiter = ArbiterService(cell, incident_log=tmp_path / f"{name}.jsonl", start_ns=T0)
    with Runtime(arbiter, MemoryTransport(mem, cell.keys), clock) as a, Runtime(player, MemoryTransport(mem, cell.keys), clock) as p:
        lockstep([a, p], clock, until_ns=T0 + 3_000_000_000)
    return cell, player, silent_from, read_incidents(tmp_path / f"{name}.jsonl")


def test_the_arbiter_service_runs_in_virtual_time_and_stops_on_a_silent_sensor(tmp_path):
    cell, player, silent_from, incidents = _run(tmp_path, "a")
    robots = A | B
    first_allowed = {r: min((t for t, rr, ok in player.permits if rr == r and ok), default=None) for r in robots}
    assert all(t is not None and t < silent_from for t in first_allowed.values()), first_allowed  # every robot ran
    # plc-blue goes silent: workstation A stops once the detection deadline has passed, B runs on
    deadline_ns = int(cell.safety.detection_deadline_frames / cell.sensor("plc-blue").fps * 1e9)
    last_frame = max(t for t, _, _ in player.permits if t < silent_from)
    withdrawn = {r: min((t for t, rr, ok in player.permits if rr == r and not ok and t >= silent_from), default=None) for r in robots}
    for r in A:
        assert withdrawn[r] is not None, r
        # a turn comes at least every frame (the player's timer) and every heartbeat
        assert silent_from + deadline_ns - 2 * player_period(cell) < withdrawn[r] <= silent_from + deadline_ns + player_period(cell), (r, withdrawn[r] - silent_from)
    assert all(withdrawn[r] is None for r in B)
    assert last_frame < silent_from
    # the incident went to the log (the writer thread drains on close), with the virtual stamp
    stops = [i for i in incidents.values() if i["robot"] in A]
    assert {i["robot"] for i in stops} == A
    assert all(i["permit_withdrawn_ns"] == withdrawn[i["robot"]] for i in stops)


def player_period(cell) -> int:
    return int(1e9 / cell.sensors[0].fps)


def test_virtual_time_makes_a_run_reproducible(tmp_path):
    _, first, _, _ = _run(tmp_path, "first")
    _, second, _, _ = _run(tmp_path, "second")
    assert first.permits == second.permits and len(first.permits) > 100
