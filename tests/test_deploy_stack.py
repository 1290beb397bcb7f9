"""``plcsafe up/ps/logs/down`` end to end, with real processes: the real ``plcsafe router`` and
stand-in services that declare a liveliness token through ``common.bus.Bus`` (and crash on
demand). Every wait is on state.json or a liveliness token with a deadline; 127.0.0.1 only."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import zenoh
from conftest import free_port, wait_until

from common.bus import loopback, wait_for_liveliness, zenoh_config
from deploy.stack import pid_alive, read_state, supervisor_pid

pytestmark = pytest.mark.subprocess

REPO = Path(__file__).resolve().parent.parent
PREFIX = "plcsafe/testbed"

STAND_IN = '''
"""A stand-in service: declares alive/stand_in/<id>, crashes after --crash-after s if asked."""
import argparse
import sys
import time

from common.bus import Bus, Shutdown, ZenohOptions, add_zenoh_args
from common.keys import Keys

ap = argparse.ArgumentParser()
add_zenoh_args(ap)
ap.add_argument("--prefix", required=True)
ap.add_argument("--id", required=True)
ap.add_argument("--crash-after", type=float, default=0.0)
ap.add_argument("--no-token", action="store_true")
args = ap.parse_args()
shutdown = Shutdown()
if args.no_token:  # never ready
    while not shutdown.wait(0.05):
        pass
    sys.exit(0)
crashed = False
with Bus(ZenohOptions.from_args(args), Keys(args.prefix), "stand_in", args.id, shutdown=shutdown):
    print("up", args.id, flush=True)
    t0 = time.monotonic()
    while not shutdown.wait(0.02):
        if args.crash_after and time.monotonic() - t0 > args.crash_after:
            crashed = True
            break
if crashed:
    print("crash", args.id, flush=True)
    sys.exit(1)
print("bye", args.id, time.time_ns(), flush=True)
'''


def service(name, *extra, ready=None, depends_on=("router",), **kw):
    lines = [
        "[[services]]",
        f'name = "{name}"',
        'host = "here"',
        f'command = ["python", "{{stand_in}}", "--prefix", "{{prefix}}", "--id", "{name}"{"".join(f", {json.dumps(e)}" for e in extra)}]',
        f'ready = "{ready or f"alive/stand_in/{name}"}"',
        f"depends_on = {json.dumps(list(depends_on))}",
    ]
    lines += [f"{k} = {json.dumps(v)}" for k, v in kw.items()]
    return "\n".join(lines) + "\n"


def make_stack(tmp_path: Path, body: str) -> tuple[Path, int]:
    port = free_port()
    script = tmp_path / "stand_in.py"
    script.write_text(STAND_IN)
    text = textwrap.dedent(f"""
        [stack]
        name = "t"
        cell = "testbed"
        router = "tcp/127.0.0.1:{port}"

        [hosts.here]

        [[services]]
        name = "router"
        host = "here"
        command = ["python", "-m", "plcsafe", "router", "--listen", "{{router}}", "--no-multicast-scouting"]
        zenoh_client = false
        ready = "{{router}}"
        """) + body.replace("{stand_in}", str(script))
    path = tmp_path / "stack.toml"
    path.write_text(text)
    return path, port


def plcsafe(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "plcsafe", *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)


def services(run_dir: Path) -> dict:
    state = read_state(run_dir)
    return state["services"] if state else {}


def svc_state(run_dir: Path, name: str) -> dict:
    return services(run_dir).get(name, {})


def kill_everything(run_dir: Path, extra: list[int] = ()) -> None:
    """Test cleanup: whatever is still alive from this run dir."""
    pid = supervisor_pid(run_dir)
    if pid:
        os.kill(pid, signal.SIGKILL)
    for s in services(run_dir).values():
        if s.get("pid") and pid_alive(s["pid"]):
            os.killpg(s["pid"], signal.SIGKILL)
    for p in extra:
        if pid_alive(p):
            os.kill(p, signal.SIGKILL)


def test_detached_stack_restarts_a_killed_service_and_gives_up_on_a_crashing_one(tmp_path):
    stack, port = make_stack(tmp_path, service("steady") + service(
        "flaky", "--crash-after", "0.7", depends_on=["steady"], max_restarts=2, restart_backoff_s=0.2, restart_window_s=60))
    run = tmp_path / "run"
    try:
        up = plcsafe("up", str(stack), "--host", "all", "--run-dir", str(run), "--detach")
        assert up.returncode == 0, up.stdout + up.stderr
        # up --detach returned: the supervisor runs on, everything was ready
        sup = supervisor_pid(run)
        assert sup is not None
        assert (run / "supervisor.pid").read_text().split()[0] == str(sup)
        first = services(run)
        assert first["router"]["ready"] and first["steady"]["ready"]

        # the crashing service is restarted exactly max_restarts times, then left down
        assert wait_until(lambda: svc_state(run, "flaky").get("status") == "failed", timeout_s=30, period_s=0.1), services(run)
        flaky = svc_state(run, "flaky")
        assert flaky["restarts"] == 2 and flaky["pid"] is None and not flaky["ready"]
        log = (run / "logs" / "flaky.log").read_text()
        assert log.count("plcsafe up: start ") == 3 and log.count("crash flaky") == 3
        assert "max_restarts = 2" in log

        # kill -9 the steady service (as if a driver died): it is restarted and ready again,
        # which we check with our own liveliness query, not only with the supervisor's word
        old = svc_state(run, "steady")
        os.kill(old["pid"], signal.SIGKILL)
        assert wait_until(lambda: svc_state(run, "steady").get("restarts") == 1 and svc_state(run, "steady").get("ready"),
                          timeout_s=20, period_s=0.05), services(run)
        new = svc_state(run, "steady")
        assert new["pid"] != old["pid"] and pid_alive(new["pid"]) and new["status"] == "running"
        with zenoh.open(zenoh_config(loopback(port))) as session:
            assert wait_for_liveliness(session, f"{PREFIX}/alive/stand_in/steady", 5.0)
        assert "signal SIGKILL" in (run / "logs" / "steady.log").read_text()

        ps = plcsafe("ps", "--run-dir", str(run))
        assert ps.returncode == 0
        for word in ("router", "steady", "flaky", "running", "failed", str(new["pid"])):
            assert word in ps.stdout, ps.stdout
        logs = plcsafe("logs", "steady", "-n", "2", "--run-dir", str(run))
        assert logs.returncode == 0 and "up steady" in logs.stdout and len(logs.stdout.splitlines()) == 2
        assert plcsafe("logs", "nothing", "--run-dir", str(run)).returncode == 1

        # a second supervisor in the same run dir is refused
        again = plcsafe("up", str(stack), "--host", "all", "--run-dir", str(run), "--detach")
        assert again.returncode == 1 and "already runs" in again.stderr

        pids = [s["pid"] for s in services(run).values() if s["pid"]]
        down = plcsafe("down", "--run-dir", str(run))
        assert down.returncode == 0, down.stderr
        assert not pid_alive(sup) and not any(pid_alive(p) for p in pids)
        final = services(run)
        assert final["router"]["status"] == final["steady"]["status"] == "stopped"
        assert final["flaky"]["status"] == "failed"
        assert "bye steady" in (run / "logs" / "steady.log").read_text()  # SIGTERM, a clean exit
        assert not (run / "supervisor.pid").exists()
        again = plcsafe("down", "--run-dir", str(run))  # idempotent
        assert again.returncode == 0 and "no supervisor running" in again.stdout
    finally:
        kill_everything(run)


def test_foreground_order_readiness_deadline_and_sigterm(tmp_path):
    stack, _port = make_stack(tmp_path, (
        service("base")
        + service("top", depends_on=["base"])
        + service("mute", "--no-token", ready_timeout_s=1.5, max_restarts=1, restart_backoff_s=0.1, stop_timeout_s=2)
        + '[[services]]\nname = "misconfigured"\nhost = "here"\ncommand = ["python", "-c", "raise SystemExit(2)"]\n'
          'zenoh_client = false\nrestart_backoff_s = 0.1\n'
    ))
    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "plcsafe", "up", str(stack), "--host", "all", "--run-dir", str(run)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert wait_until(lambda: svc_state(run, "top").get("ready"), timeout_s=30, period_s=0.05), services(run)
        s = services(run)
        # a service starts only once its dependencies are ready
        assert s["top"]["started_at_s"] >= s["base"]["ready_at_s"] >= s["router"]["ready_at_s"]
        # a service that never shows its token is stopped at its deadline and counted as failed
        assert wait_until(lambda: svc_state(run, "mute").get("status") == "failed", timeout_s=20, period_s=0.1), services(run)
        mute = svc_state(run, "mute")
        assert mute["restarts"] == 1
        assert (run / "logs" / "mute.log").read_text().count("not ready within ready_timeout_s") == 2

        # exit code 2 (bad arguments or configuration) is not worth a restart
        assert wait_until(lambda: svc_state(run, "misconfigured").get("status") == "failed", timeout_s=10, period_s=0.05)
        assert svc_state(run, "misconfigured")["restarts"] == 0 and svc_state(run, "misconfigured")["exit_code"] == 2
        assert "no_restart_exit_codes" in svc_state(run, "misconfigured")["note"]

        pids = {n: v["pid"] for n, v in services(run).items() if v["pid"]}
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0, out
        assert not any(pid_alive(p) for p in pids.values())
        # dependents stop before what they depend on: top, then base (then the router)
        bye = {}
        for name in ("top", "base"):
            line = [ln for ln in (run / "logs" / f"{name}.log").read_text().splitlines() if ln.startswith("bye")]
            assert line, name
            bye[name] = int(line[-1].split()[2])
        assert bye["top"] < bye["base"]
        assert out.index("top: stopping") < out.index("base: stopping") < out.index("router: stopping")
        assert all(v["status"] in ("stopped", "failed") for v in services(run).values())
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        kill_everything(run)


def test_dry_run_and_bad_host(tmp_path):
    stack, port = make_stack(tmp_path, service("steady"))
    dry = plcsafe("up", str(stack), "--host", "all", "--dry-run")
    assert dry.returncode == 0
    assert f"--connect tcp/127.0.0.1:{port} --no-multicast-scouting" in dry.stdout
    assert sys.executable in dry.stdout
    bad = plcsafe("up", str(stack), "--host", "pi-green", "--dry-run")
    assert bad.returncode == 2 and "--host" in bad.stderr and "pi-green" in bad.stderr
    assert plcsafe("ps", "--run-dir", str(tmp_path / "nothing")).returncode == 1


def test_down_after_the_supervisor_was_killed_stops_its_leftovers(tmp_path):
    stack, _port = make_stack(tmp_path, service("steady"))
    run = tmp_path / "run"
    try:
        up = plcsafe("up", str(stack), "--host", "all", "--run-dir", str(run), "--detach")
        assert up.returncode == 0, up.stdout + up.stderr
        sup = supervisor_pid(run)
        pids = [s["pid"] for s in services(run).values()]
        assert len(pids) == 2 and all(pid_alive(p) for p in pids)
        os.kill(sup, signal.SIGKILL)
        assert wait_until(lambda: not pid_alive(sup), timeout_s=10)
        assert all(pid_alive(p) for p in pids)  # orphans: nobody supervises them now
        assert plcsafe("ps", "--run-dir", str(run)).stdout.count("not running") == 1
        down = plcsafe("down", "--run-dir", str(run))
        assert down.returncode == 0 and "stopped 2 leftover" in down.stdout, down.stdout
        assert not any(pid_alive(p) for p in pids)
    finally:
        kill_everything(run)


def test_a_real_service_killed_is_restarted_and_ready_again(tmp_path):
    """The stop arbiter itself (a real plcsafe service), SIGKILLed under the supervisor."""
    incidents = tmp_path / "incidents.jsonl"
    stack, port = make_stack(tmp_path, (
        '[[services]]\nname = "arbiter"\nhost = "here"\n'
        f'command = ["python", "-m", "services.stop_arbiter", "--cell", "{{cell}}", "--id", "main", "--incident-log", "{incidents}"]\n'
        'ready = "alive/stop_arbiter/main"\ndepends_on = ["router"]\nrestart_backoff_s = 0.2\nready_timeout_s = 60\n'
    ))
    run = tmp_path / "run"
    try:
        up = plcsafe("up", str(stack), "--host", "all", "--run-dir", str(run), "--detach", "--wait-timeout", "90", timeout=120)
        assert up.returncode == 0, up.stdout + up.stderr + (run / "logs" / "arbiter.log").read_text()
        old = svc_state(run, "arbiter")
        os.kill(old["pid"], signal.SIGKILL)
        assert wait_until(lambda: svc_state(run, "arbiter").get("restarts") == 1 and svc_state(run, "arbiter").get("ready"),
                          timeout_s=60, period_s=0.05), services(run)
        assert svc_state(run, "arbiter")["pid"] != old["pid"]
        with zenoh.open(zenoh_config(loopback(port))) as session:
            assert wait_for_liveliness(session, f"{PREFIX}/alive/stop_arbiter/main", 5.0)
        assert plcsafe("down", "--run-dir", str(run)).returncode == 0
        assert svc_state(run, "arbiter")["status"] == "stopped"
        assert svc_state(run, "arbiter")["exit_code"] == 0  # it honoured SIGTERM
    finally:
        kill_everything(run)


def test_a_stale_pid_file_is_not_a_supervisor(tmp_path):
    me = os.getpid()
    ticks = int(Path(f"/proc/{me}/stat").read_text().rsplit(")", 1)[1].split()[19])
    (tmp_path / "supervisor.pid").write_text(f"{me} {ticks}\n")
    assert supervisor_pid(tmp_path) == me
    (tmp_path / "supervisor.pid").write_text(f"{me} {ticks + 1}\n")  # same pid, another process
    assert supervisor_pid(tmp_path) is None
    (tmp_path / "supervisor.pid").write_text("garbage\n")
    assert supervisor_pid(tmp_path) is None


def test_a_host_router_relays_readiness_to_the_central_one(tmp_path):
    """Host 'edge' has its own router (connected to the central one); its service's token is
    seen by the supervisor through the edge router and by a client of the central router."""
    edge_port = free_port()
    stack, port = make_stack(tmp_path, (
        '[hosts.edge]\nrouter = "tcp/127.0.0.1:%d"\n' % edge_port
        + '[[services]]\nname = "edge-router"\nhost = "edge"\n'
          'command = ["python", "-m", "plcsafe", "router", "--listen", "{router}", "--connect", "{central_router}", "--no-multicast-scouting"]\n'
          'zenoh_client = false\nready = "{router}"\ndepends_on = ["router"]\n'
        + service("far", depends_on=["edge-router"]).replace('host = "here"', 'host = "edge"')
        + service("near", depends_on=["far"])  # on the central router, waits for the edge's token
    ))
    run = tmp_path / "run"
    try:
        up = plcsafe("up", str(stack), "--host", "all", "--run-dir", str(run), "--detach")
        assert up.returncode == 0, up.stdout + up.stderr
        assert f"--connect tcp/127.0.0.1:{edge_port}" in " ".join(svc_state(run, "far")["argv"])
        assert f"--connect tcp/127.0.0.1:{port}" in " ".join(svc_state(run, "near")["argv"])
        with zenoh.open(zenoh_config(loopback(port))) as session:
            assert wait_for_liveliness(session, f"{PREFIX}/alive/stand_in/far", 5.0)
        assert plcsafe("down", "--run-dir", str(run)).returncode == 0
    finally:
        kill_everything(run)


def test_a_client_started_before_its_router_waits_for_it(tmp_path):
    """The appended --cfg connect/timeout_ms:-1: no crash loop when the router comes up late
    (as on a sensor Pi that boots before the workstation)."""
    gate_port = free_port()
    gate = f"import socket, time; time.sleep(2); s = socket.socket(); s.bind(('127.0.0.1', {gate_port})); s.listen(); time.sleep(600)"
    stack, _port = make_stack(tmp_path, (
        f'[[services]]\nname = "gate"\nhost = "here"\ncommand = ["python", "-c", "{gate}"]\n'
        f'zenoh_client = false\nready = "tcp/127.0.0.1:{gate_port}"\nstop_timeout_s = 1\n'
        + service("early", depends_on=[])
    ))
    text = stack.read_text()
    stack.write_text(text.replace('name = "router"\nhost = "here"\n', 'name = "router"\nhost = "here"\ndepends_on = ["gate"]\n'))
    run = tmp_path / "run"
    try:
        up = plcsafe("up", str(stack), "--host", "all", "--run-dir", str(run), "--detach")
        assert up.returncode == 0, up.stdout + up.stderr
        s = services(run)
        assert s["early"]["restarts"] == 0, (run / "logs" / "early.log").read_text()
        assert s["early"]["started_at_s"] < s["router"]["started_at_s"]  # it really started first
        assert s["early"]["ready"] and s["early"]["ready_at_s"] >= s["router"]["ready_at_s"]
        assert plcsafe("down", "--run-dir", str(run)).returncode == 0
    finally:
        kill_everything(run)


def test_a_tls_stack_runs_with_identities_and_refuses_to_start_without(tmp_path):
    """A tls/ stack: without its identities 'up' stops before starting anything and says how
    to make them; with them the real router and arbiter run over mTLS, the arbiter's permits
    reach a certified client, and a plain TCP client gets nowhere. --insecure warns."""
    from deploy.certs import Pki, issue_stack
    from deploy.stackfile import load_stack

    port = free_port()
    stack = tmp_path / "stack.toml"
    stack.write_text(textwrap.dedent(f"""
        [stack]
        name = "t"
        cell = "testbed"
        router = "tls/127.0.0.1:{port}"
        tls_dir = "{tmp_path / 'pki'}"

        [hosts.here]

        [[services]]
        name = "router"
        host = "here"
        command = ["python", "-m", "plcsafe", "router", "--listen", "{{router}}", "--no-multicast-scouting"]
        identity = "router.main"
        zenoh_client = false
        ready = "{{router}}"

        [[services]]
        name = "arbiter"
        host = "here"
        command = ["python", "-m", "services.stop_arbiter", "--cell", "{{cell}}", "--id", "main", "--incident-log", "{tmp_path / 'incidents.jsonl'}"]
        identity = "arbiter.main"
        ready = "alive/stop_arbiter/main"
        depends_on = ["router"]
        ready_timeout_s = 60
        """))
    run = tmp_path / "run"
    refused = plcsafe("up", str(stack), "--host", "all", "--run-dir", str(run), "--detach")
    assert refused.returncode == 2 and "plcsafe certs init" in refused.stderr and "router.main" in refused.stderr
    assert not (run / "state.json").exists()
    dry = plcsafe("up", str(stack), "--host", "all", "--insecure", "--dry-run")
    assert dry.returncode == 0 and "WARNING: TLS and access control are OFF" in dry.stderr
    assert f"--connect tcp/127.0.0.1:{port}" in dry.stdout and "--tls" not in dry.stdout

    pki = Pki(tmp_path / "pki")
    pki.init("testbed")
    issue_stack(pki, load_stack(stack))
    pki.issue("observer", "test")
    try:
        up = plcsafe("up", str(stack), "--host", "all", "--run-dir", str(run), "--detach", "--wait-timeout", "90", timeout=120)
        assert up.returncode == 0, up.stdout + up.stderr + (run / "logs" / "arbiter.log").read_text()
        assert "WARNING" not in up.stderr
        got: list[bytes] = []
        with zenoh.open(zenoh_config(loopback(port, tls_dir=str(pki.identity_dir("observer.test"))))) as session:
            session.declare_subscriber(f"{PREFIX}/robot/*/permit", lambda s: got.append(s.payload.to_bytes()))
            assert wait_until(lambda: len(got) >= 3, timeout_s=10)
        with pytest.raises(zenoh.ZError):
            zenoh.open(zenoh_config(loopback(port)))
        assert plcsafe("down", "--run-dir", str(run)).returncode == 0
    finally:
        kill_everything(run)
