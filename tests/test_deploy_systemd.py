"""Rendered systemd units: every host of the testbed stack, checked by a small unit parser
(always) and by ``systemd-analyze verify`` where it is installed (Debian package systemd).

The units are rendered with the repository as the install prefix, so the executables that
verify insists on exist (``<repo>/.venv/bin/python``)."""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.errors import ConfigError
from deploy.stackfile import load_stack
from deploy.systemd import TEMPLATES_DIR, quote_env, quote_word, render_host, template_name, verify

REPO = Path(__file__).resolve().parent.parent
SYSTEMD_ANALYZE = shutil.which("systemd-analyze")

# every key our units may use; a key outside this set is a typo systemd would only warn about
KNOWN = {
    "Unit": {"Description", "Documentation", "After", "Wants", "StartLimitIntervalSec", "StartLimitBurst"},
    "Service": {
        "Type", "ExecStart", "User", "Group", "WorkingDirectory", "StateDirectory", "LogsDirectory", "CacheDirectory", "Environment",
        "Restart", "RestartSec", "RestartPreventExitStatus", "TimeoutStartSec", "TimeoutStopSec", "KillSignal", "NoNewPrivileges",
        "CapabilityBoundingSet", "AmbientCapabilities", "ProtectSystem", "ProtectHome", "PrivateTmp", "PrivateDevices",
        "DevicePolicy", "DeviceAllow", "SupplementaryGroups", "ProtectKernelTunables", "ProtectKernelModules",
        "ProtectKernelLogs", "ProtectControlGroups", "ProtectClock", "ProtectHostname", "ProtectProc",
        "RestrictAddressFamilies", "RestrictNamespaces", "CPUSchedulingPolicy", "CPUSchedulingPriority", "RestrictRealtime", "RestrictSUIDSGID", "LockPersonality",
        "RemoveIPC", "SystemCallArchitectures", "SystemCallFilter", "SystemCallErrorNumber", "UMask",
    },
    "Install": {"WantedBy"},
}


def parse_unit(text: str) -> list[tuple[str, str, str]]:
    """(section, key, value) in file order; duplicate keys kept (systemd allows them)."""
    out, section, pending = [], None, ""
    for raw in text.splitlines():
        line = pending + raw.strip()
        pending = ""
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            continue
        key, sep, value = line.partition("=")
        assert sep and section, f"not a key=value line in a section: {raw!r}"
        out.append((section, key.strip(), value.strip()))
    return out


def effective(entries: list[tuple[str, str, str]]) -> dict[tuple[str, str], list[str]]:
    """Values after drop-ins: an empty assignment resets the list (ExecStart=, After=...)."""
    eff: dict[tuple[str, str], list[str]] = {}
    for section, key, value in entries:
        if value == "":
            eff[(section, key)] = [""]
        else:
            eff.setdefault((section, key), [])
            eff[(section, key)] = [v for v in eff[(section, key)] if v != ""] + [value]
    return eff


def unit_entries(out: Path, unit: str) -> list[tuple[str, str, str]]:
    entries = parse_unit((out / template_name(unit.removesuffix(".service"))).read_text())
    dropins = sorted((out / f"{unit}.d").glob("*.conf"))
    assert dropins, unit
    for d in dropins:
        entries += parse_unit(d.read_text())
    return entries


def last(eff, section, key):
    values = eff.get((section, key))
    assert values, f"[{section}] {key}= missing"
    return values[-1]


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    stack = load_stack("testbed")
    out = tmp_path_factory.mktemp("units")
    return stack, {h: render_host(stack, h, out / h, prefix=str(REPO)) for h in stack.hosts}


def test_each_host_gets_its_units(rendered):
    stack, by_host = rendered
    assert set(by_host["pi-blue"].units) == {"plcsafe-curtain-planner@plc-blue.service", "plcsafe-plc-driver@plc-blue.service"}
    assert set(by_host["pi-red"].units) == {"plcsafe-curtain-planner@plc-red.service", "plcsafe-plc-driver@plc-red.service"}
    assert set(by_host["workstation"].units) == {"plcsafe-router.service", "plcsafe-stop-arbiter@main.service",
                                                 "plcsafe-reconstructor@main.service"}
    assert by_host["workstation"].skipped == ()  # the simulator is never deployed
    for r in by_host.values():
        assert (r.out / "units.txt").read_text().split() == list(r.units)
        script = (r.out / "install.sh").read_text()
        assert all(u in script for u in r.units) and "systemd-sysusers" in script
        assert (r.out / "install.sh").stat().st_mode & 0o111
        assert "u plcsafe " in (r.out / "sysusers.d" / "plcsafe.conf").read_text()


def test_the_safety_path_runs_under_sched_fifo_and_the_reconstructor_does_not(rendered):
    stack, _ = rendered
    prio = {s.name: s.systemd.realtime_priority for s in stack.services if s.systemd.unit}
    assert prio["router"] == prio["arbiter"] == 30
    assert prio["planner-blue"] == prio["planner-red"] == 28 > prio["driver-blue"] == prio["driver-red"] == 25
    assert prio["reconstructor"] is None


def test_units_parse_with_the_required_keys(rendered):
    stack, by_host = rendered
    for host, r in by_host.items():
        by_unit = {f"{s.systemd.unit}.service": s for s in stack.on_host(host) if s.systemd.unit}
        for unit in r.units:
            svc = by_unit[unit]
            entries = unit_entries(r.out, unit)
            for section, key, _ in entries:
                assert key in KNOWN.get(section, ()), f"{unit}: unexpected [{section}] {key}"
            eff = effective(entries)
            assert "network-online.target" in " ".join(eff[("Unit", "After")])
            assert last(eff, "Unit", "StartLimitBurst") == str(svc.max_restarts + 1)
            assert last(eff, "Unit", "StartLimitIntervalSec") in (f"{svc.restart_window_s:g}s",)
            assert last(eff, "Service", "Type") in ("exec", "simple")
            assert last(eff, "Service", "Restart") == "on-failure"
            assert last(eff, "Service", "RestartPreventExitStatus") == " ".join(map(str, svc.no_restart_exit_codes))
            assert last(eff, "Service", "TimeoutStopSec") == f"{svc.stop_timeout_s:g}s"
            assert last(eff, "Service", "KillSignal") == "SIGTERM"
            assert last(eff, "Service", "User") == last(eff, "Service", "Group") == "plcsafe"
            assert last(eff, "Service", "StateDirectory") == "plcsafe"
            if "curtain-planner" in unit or "stop-arbiter" in unit:  # compiled kernels need a writable cache on a read-only install
                assert last(eff, "Service", "CacheDirectory") == "plcsafe"
                assert "NUMBA_CACHE_DIR=/var/cache/plcsafe/" in " ".join(eff[("Service", "Environment")])
            for key, value in [("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"), ("ProtectHome", "yes"),
                               ("PrivateTmp", "yes"), ("ProtectKernelTunables", "yes"), ("ProtectKernelModules", "yes"),
                               ("ProtectControlGroups", "yes"), ("LockPersonality", "yes"), ("RestrictSUIDSGID", "yes")]:
                assert last(eff, "Service", key) == value, (unit, key)
            rt = svc.systemd.realtime_priority  # the safety path runs under SCHED_FIFO, set by systemd
            assert last(eff, "Service", "RestrictRealtime") == ("yes" if rt is None else "no"), unit
            if rt is not None:
                assert (last(eff, "Service", "CPUSchedulingPolicy"), last(eff, "Service", "CPUSchedulingPriority")) == ("fifo", str(rt)), unit
            assert eff[("Service", "CapabilityBoundingSet")] == [""]  # no capabilities at all
            families = set(last(eff, "Service", "RestrictAddressFamilies").split())
            assert {"AF_INET", "AF_INET6", "AF_UNIX"} <= families and "AF_PACKET" not in families
            assert ("Service", "MemoryDenyWriteExecute") not in eff
            if "plc-driver" in unit:
                assert ("Service", "PrivateDevices") not in eff
                assert last(eff, "Service", "DevicePolicy") == "closed"
            else:
                assert last(eff, "Service", "PrivateDevices") == "yes"
            # the effective command is exactly the stack's, with the prefix's interpreter
            exec_start = eff[("Service", "ExecStart")]
            assert len(exec_start) == 1, exec_start
            argv = [w.replace("%%", "%").replace("$$", "$") for w in shlex.split(exec_start[0])]
            assert argv == stack.argv(svc, python=f"{REPO}/.venv/bin/python", tls_dir="/etc/plcsafe/tls")
            assert argv[-2:] == ["--tls", f"/etc/plcsafe/tls/{svc.identity}"]  # TLS by default, the identity installed
            assert Path(argv[0]).exists()
            assert last(eff, "Install", "WantedBy") == "multi-user.target"


def test_same_host_dependencies_become_ordering(rendered):
    _stack, by_host = rendered
    eff = effective(unit_entries(by_host["pi-blue"].out, "plcsafe-plc-driver@plc-blue.service"))
    assert "plcsafe-curtain-planner@plc-blue.service" in " ".join(eff[("Unit", "After")])
    assert "plcsafe-curtain-planner@plc-blue.service" in " ".join(eff[("Unit", "Wants")])
    eff = effective(unit_entries(by_host["workstation"].out, "plcsafe-stop-arbiter@main.service"))
    assert "plcsafe-router.service" in " ".join(eff[("Unit", "Wants")])


def test_templates_have_no_unfilled_placeholders(rendered):
    _stack, by_host = rendered
    for r in by_host.values():
        for f in r.files:
            assert not re.search(r"@[A-Z_]+@", f.read_text()), f
    for t in TEMPLATES_DIR.glob("*.service"):
        assert re.search(r"@[A-Z_]+@", t.read_text()), t  # the templates do carry them
    assert sorted(p.name for p in TEMPLATES_DIR.glob("*.service")) == [
        "plcsafe-curtain-planner@.service", "plcsafe-plc-driver@.service", "plcsafe-reconstructor@.service",
        "plcsafe-router.service", "plcsafe-stop-arbiter@.service"]


def test_systemd_analyze_verify_passes(rendered):
    """The 'done when': rendered units pass verification (parser above when systemd is absent)."""
    _stack, by_host = rendered
    for host, r in by_host.items():
        code, text = verify(r)
        if SYSTEMD_ANALYZE is None:
            assert code == 127 and "systemd" in text
        else:
            assert code == 0 and text == "", f"{host}: {text}"


def test_verification_catches_a_broken_unit(rendered, tmp_path):
    stack, _ = rendered
    r = render_host(stack, "pi-blue", tmp_path / "broken", prefix=str(REPO))
    dropin = r.out / "plcsafe-plc-driver@plc-blue.service.d" / "10-stack.conf"
    dropin.write_text(dropin.read_text().replace("Restart=on-failure", "Restart=on-failure\nRestartz=1"))
    with pytest.raises(AssertionError, match="Restartz"):
        test_units_parse_with_the_required_keys((stack, {"pi-blue": r}))
    if SYSTEMD_ANALYZE is not None:
        code, text = verify(r)
        assert code != 0 and "Restartz" in text


def test_devices_and_environment_reach_the_dropin(tmp_path):
    stack_file = tmp_path / "s.toml"
    stack_file.write_text("""
[stack]
name = "hw"
cell = "testbed"
router = "tcp/10.0.0.1:7447"
env = { PLCSAFE_SITE = "bay 3 (50% duty)" }
[hosts.pi]
[[services]]
name = "driver"
host = "pi"
command = ["python", "-m", "services.plc_driver", "--cell", "{cell}", "--id", "plc-blue", "--note", "a \\"quoted\\" $word"]
restart = "always"
max_restarts = 2
restart_window_s = 30
restart_backoff_s = 1.5
systemd.unit = "plcsafe-plc-driver@plc-blue"
systemd.devices = ["/dev/video0", "char-spidev"]
systemd.groups = ["video"]
systemd.realtime_priority = 30
""")
    stack = load_stack(stack_file)
    r = render_host(stack, "pi", tmp_path / "out", prefix=str(REPO))
    eff = effective(unit_entries(r.out, "plcsafe-plc-driver@plc-blue.service"))
    assert eff[("Service", "DeviceAllow")] == ["/dev/video0 rw", "char-spidev rw"]
    assert last(eff, "Service", "SupplementaryGroups") == "video"
    assert last(eff, "Service", "CPUSchedulingPolicy") == "fifo" and last(eff, "Service", "CPUSchedulingPriority") == "30"
    assert last(eff, "Service", "RestrictRealtime") == "no"
    assert last(eff, "Service", "Restart") == "always"
    assert last(eff, "Service", "RestartSec") == "1500ms"
    assert last(eff, "Unit", "StartLimitBurst") == "3" and last(eff, "Unit", "StartLimitIntervalSec") == "30s"
    env = [shlex.split(v)[0].replace("%%", "%") for v in eff[("Service", "Environment")]]
    assert "PLCSAFE_SITE=bay 3 (50% duty)" in env
    argv = [w.replace("%%", "%").replace("$$", "$") for w in shlex.split(last(eff, "Service", "ExecStart"))]
    assert argv[-7:-4] == ["--note", 'a "quoted" $word', "--connect"] and "tcp/10.0.0.1:7447" in argv
    if SYSTEMD_ANALYZE is not None:
        code, text = verify(r)
        assert code == 0 and text == "", text


@given(st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=0x2FF, exclude_characters="\x7f"), min_size=1))
def test_quote_word_round_trips(word):
    quoted = quote_word(word)
    assert [w.replace("%%", "%").replace("$$", "$") for w in shlex.split(quoted)] == [word]


def test_quoting_rejects_control_characters():
    with pytest.raises(ValueError):
        quote_word("a\nb")
    with pytest.raises(ValueError):
        quote_env("A", "x\ty")
    with pytest.raises(ValueError):
        quote_env("1A", "x")


def test_bad_requests(tmp_path):
    stack = load_stack("testbed")
    with pytest.raises(ConfigError) as exc:
        render_host(stack, "all", tmp_path)
    assert exc.value.field == "--host"
    with pytest.raises(ConfigError) as exc:
        render_host(stack, "pi-blue", tmp_path, prefix="opt/plcsafe")
    assert exc.value.field == "--prefix"


def test_cli_renders_and_verifies(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "plcsafe", "deploy", "systemd", "--stack", "testbed", "--host", "pi-red",
                           "--out", str(tmp_path), "--prefix", str(REPO), "--router", "tls/192.168.10.1:7447",
                           *(["--verify"] if SYSTEMD_ANALYZE else [])],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "plcsafe-plc-driver@plc-red.service" in proc.stdout
    assert "--connect tls/192.168.10.1:7447" in (tmp_path / "plcsafe-plc-driver@plc-red.service.d" / "10-stack.conf").read_text()
    bad = subprocess.run([sys.executable, "-m", "plcsafe", "deploy", "systemd", "--host", "pi-green", "--out", str(tmp_path)],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "pi-green" in bad.stderr


def test_a_host_bundle_carries_its_identities_and_install_refuses_without(tmp_path):
    """--pki copies exactly the host's identities (key mode 0600) and install.sh installs them
    (key readable by the service group only); without them it stops before enabling a unit."""
    from deploy.certs import Pki, issue_stack

    stack = load_stack("testbed")
    pki = Pki(tmp_path / "pki")
    pki.init("testbed")
    issue_stack(pki, stack)
    r = render_host(stack, "pi-blue", tmp_path / "out", prefix=str(REPO), pki=pki.root)
    assert sorted(p.name for p in (r.out / "tls").iterdir()) == ["driver.plc-blue", "planner.plc-blue"]
    assert oct((r.out / "tls" / "driver.plc-blue" / "key.pem").stat().st_mode & 0o777) == "0o600"
    script = (r.out / "install.sh").read_text()
    assert "for cn in planner.plc-blue driver.plc-blue; do" in script
    assert "install -m 0640 -o root -g plcsafe" in script and script.index("exit 1") < script.index("systemctl enable")
    subprocess.run(["sh", "-n", str(r.out / "install.sh")], check=True)
    with pytest.raises(ConfigError) as exc:
        render_host(stack, "pi-red", tmp_path / "out2", prefix=str(REPO), pki=tmp_path / "empty")
    assert exc.value.field == "--pki"
