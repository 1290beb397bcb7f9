"""Subprocess tests of the command line: ``plcsafe router``, the zenoh CLI's plcsafe decoder,
``plcsafe echo``, and clean exit on SIGTERM with live subscribers."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from common import messages as m
from common.bus import SAFETY, Bus, loopback
from common.keys import Keys
from conftest import free_port

REPO = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
KEYS = Keys("plcsafe/testbed")


def _popen(argv: list[str]) -> subprocess.Popen:
    # unbuffered: zenoh-cli prints with plain print(), block-buffered into a pipe
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.communicate(timeout=5)


def _router(port: int) -> subprocess.Popen:
    proc = _popen([sys.executable, "-m", "plcsafe", "router", "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"])
    line = proc.stdout.readline()  # readiness line, printed once the session is open
    assert "router listening on" in line, line + proc.stderr.read()
    return proc


def _publish_until(pred, key: str, msg: m.Message, port: int, timeout_s: float = 10.0) -> None:
    with Bus(loopback(port), KEYS, "test", "pub") as bus:
        pub = bus.publisher(key, SAFETY)
        deadline = time.monotonic() + timeout_s
        while not pred() and time.monotonic() < deadline:
            pub.put(msg)
            time.sleep(0.1)


class Lines:
    """Collects a process's stdout lines on a thread (pipes must not block the test)."""

    def __init__(self, proc: subprocess.Popen):
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._run, args=(proc,), daemon=True)
        self._t.start()

    def _run(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            self.lines.append(line)


JOINTS = m.JointState(stamp_ns=123, seq=7, robot="gp4-a1", names=["joint_1_s", "joint_2_l"], position=[0.5, -0.25], velocity=[0.0, 1.0])


@pytest.mark.subprocess
def test_zenoh_cli_decodes_plcsafe_messages():
    port = free_port()
    router = _router(port)
    cli = _popen([str(BIN / "zenoh"), "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}",
                  "--cfg", "scouting/multicast/enabled:false", "subscribe", "-k", "plcsafe/**", "--decoder", "plcsafe"])
    try:
        lines = Lines(cli)
        _publish_until(lambda: bool(lines.lines), KEYS.joints("gp4-a1"), JOINTS, port)
        assert lines.lines, cli.stderr.read() if cli.poll() is not None else "zenoh printed nothing"
        out = json.loads(lines.lines[0])
        assert out["schema"] == "plcsafe/JointState@1"
        assert out["robot"] == "gp4-a1" and out["seq"] == 7 and out["stamp_ns"] == 123
        assert out["names"] == ["joint_1_s", "joint_2_l"]
        assert out["position"] == [0.5, -0.25] and out["velocity"] == [0.0, 1.0]
    finally:
        _stop(cli)
        _stop(router)


@pytest.mark.subprocess
def test_plcsafe_echo_prints_json_lines():
    port = free_port()
    router = _router(port)
    echo = _popen([str(BIN / "plcsafe"), "echo", "plcsafe/**", "--count", "1", "--connect", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"])
    try:
        _publish_until(lambda: echo.poll() is not None, KEYS.joints("gp4-a1"), JOINTS, port)
        stdout, stderr = echo.communicate(timeout=10)
        line = json.loads(stdout.strip().splitlines()[0])
        assert echo.returncode == 0, stderr
        assert line["key"] == KEYS.joints("gp4-a1") and line["position"] == [0.5, -0.25]
    finally:
        _stop(echo)
        _stop(router)


@pytest.mark.subprocess
def test_process_with_live_subscribers_exits_promptly_on_sigterm():
    port = free_port()
    router = _router(port)
    echo = _popen([str(BIN / "plcsafe"), "echo", "plcsafe/**", "--connect", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"])
    try:
        # it is subscribed once it has printed a message
        lines = Lines(echo)
        _publish_until(lambda: bool(lines.lines), KEYS.joints("gp4-a1"), JOINTS, port)
        assert lines.lines
        for proc in (echo, router):
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=5)
            assert time.monotonic() - t0 < 2.0
            assert proc.returncode == 0
    finally:
        _stop(echo)
        _stop(router)


def test_dispatcher_lists_commands_and_rejects_unknown():
    from plcsafe.cli import main

    assert main([]) == 2
    assert main(["no-such-command"]) == 2
    assert main(["bench", "no-such-bench"]) == 2
