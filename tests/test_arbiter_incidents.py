"""The incident log: durable lines, merge by incident id, torn lines, the writer thread's order."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from common.messages import Incident
from services.stop_arbiter.incidents import IncidentLog, IncidentWriter, alive_path, read_alive, read_incidents, read_lines, write_alive


def incident(n: int, stopped_ns: int = 0) -> Incident:
    return Incident(
        stamp_ns=1000 + n, seq=n, incident_id=f"main-gp4-a1-{n}", robot="gp4-a1", cause="intrusion", sensor="plc-blue",
        first_hit_capture_ns=10, detection_ns=20, permit_withdrawn_ns=30, robot_stopped_ns=stopped_ns,
        hit_points_world=np.array([[1.0, 2.0, 3.0]], dtype=np.float32), detail="intrusion (plc-blue)",
    )


def test_a_stopped_line_supersedes_the_stop_line(tmp_path):
    path = tmp_path / "run" / "incidents.jsonl"  # the directory is created
    with IncidentLog(path) as log:
        log.append(incident(1), "stop")
        log.append(incident(2), "stop")
        log.append(incident(1, stopped_ns=99), "stopped")
    records = read_incidents(path)
    assert sorted(records) == ["main-gp4-a1-1", "main-gp4-a1-2"]
    assert records["main-gp4-a1-1"]["event"] == "stopped" and records["main-gp4-a1-1"]["robot_stopped_ns"] == 99
    assert records["main-gp4-a1-2"]["robot_stopped_ns"] == 0
    assert records["main-gp4-a1-2"]["hit_points_world"] == [[1.0, 2.0, 3.0]]
    assert [r["event"] for r in read_lines(path)] == ["stop", "stop", "stopped"]


def test_a_torn_last_line_is_skipped_and_the_log_reopens_for_append(tmp_path):
    path = tmp_path / "incidents.jsonl"
    with IncidentLog(path) as log:
        log.append(incident(1), "stop")
    line = json.dumps({"event": "stop", "incident_id": "main-gp4-a1-2"})
    with open(path, "a") as f:
        f.write(line[: len(line) // 2])  # a crash in the middle of a write
    assert list(read_incidents(path)) == ["main-gp4-a1-1"]
    with IncidentLog(path) as log:  # a restarted arbiter appends after the torn line
        log.append(incident(3), "stop")
    assert sorted(read_incidents(path)) == ["main-gp4-a1-1", "main-gp4-a1-3"]
    assert read_incidents(tmp_path / "missing.jsonl") == {}


def test_the_writer_publishes_each_incident_only_once_it_is_on_disk_in_order(tmp_path):
    path = tmp_path / "incidents.jsonl"
    seen: list[tuple[str, int, bool]] = []

    with IncidentLog(path) as log:
        def on_written(inc: Incident) -> None:
            on_disk = [(r["incident_id"], r["robot_stopped_ns"]) for r in read_lines(path)]
            seen.append((inc.incident_id, inc.robot_stopped_ns, (inc.incident_id, inc.robot_stopped_ns) in on_disk))

        writer = IncidentWriter(log, on_written)
        for n in range(20):
            writer.submit(incident(n), "stop")
        writer.submit(incident(0, stopped_ns=5), "stopped")
        writer.close()
    assert [s[0] for s in seen] == [f"main-gp4-a1-{n}" for n in range(20)] + ["main-gp4-a1-0"]
    assert all(s[2] for s in seen)
    assert read_incidents(path)["main-gp4-a1-0"]["robot_stopped_ns"] == 5


@pytest.mark.skipif(os.geteuid() != 0, reason="mounting a tmpfs needs root")
def test_a_full_disk_loses_no_record_the_writer_holds_them_until_space_returns(tmp_path):
    """On a real full filesystem (a 64 KiB tmpfs): the lines that fail stay in memory, in order,
    the incidents are still published, and all are on disk once space is freed — also while the
    alive record beside the log is rewritten more often than the retry period."""
    import subprocess
    import time

    mnt = tmp_path / "fs"
    mnt.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)], check=True)
    try:
        path = mnt / "incidents.jsonl"
        published: list[str] = []
        with IncidentLog(path) as log:
            writer = IncidentWriter(log, lambda inc: published.append(inc.incident_id), retry_s=0.05)
            alive = alive_path(path)
            write_alive(alive, {"alive_ns": 0})  # its one block, before the disk fills
            # filled before the first line: tmpfs allocates pages, and the free tail of the log's
            # own last page would take a few more lines
            filler = mnt / "filler"
            fd = os.open(filler, os.O_WRONLY | os.O_CREAT)
            for size in (4096, 1):
                try:
                    while True:
                        os.write(fd, b"\0" * size)
                except OSError:
                    pass
            os.close(fd)
            for n in range(0, 6):
                writer.submit(incident(n), "stop")
            writer.submit(incident(1, stopped_ns=7), "stopped")
            deadline = time.monotonic() + 5
            while len(published) < 7 and time.monotonic() < deadline:
                writer.submit_alive(alive, {"alive_ns": time.time_ns()})
                time.sleep(0.01)
            assert len(published) == 7  # every stop is heard of, disk or not
            assert writer.unwritten == 7 and read_incidents(path) == {}
            filler.unlink()
            deadline = time.monotonic() + 1.0  # 20 retry periods
            while writer.unwritten and time.monotonic() < deadline:
                writer.submit_alive(alive, {"alive_ns": time.time_ns()})
                time.sleep(0.01)
            assert not writer.unwritten  # written by the retries, not only by the last try at close
            writer.close()
            assert read_alive(alive)["alive_ns"] > 0
        records = read_incidents(path)
        assert sorted(records) == [f"main-gp4-a1-{n}" for n in range(6)]
        assert records["main-gp4-a1-1"]["robot_stopped_ns"] == 7  # order kept: the later line wins
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)
