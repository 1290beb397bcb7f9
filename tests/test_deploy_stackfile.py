"""Stack files: validation with errors that name the file, field and value; dependency order;
command resolution; the restart policy (pure, no processes)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.errors import ConfigError
from deploy.stackfile import STACKS_DIR, ServiceSpec, decide_restart, load_stack, parse_endpoint

BASE = """
[stack]
name = "t"
cell = "testbed"
router = "tcp/127.0.0.1:7447"

[hosts.here]
[hosts.there]
"""

ROUTER = """
[[services]]
name = "router"
host = "here"
command = ["python", "-m", "plcsafe", "router", "--listen", "{router}"]
zenoh_client = false
ready = "{router}"
"""


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "stack.toml"
    p.write_text(text)
    return p


# --------------------------------------------------------------------------- the shipped stacks


def test_testbed_stack_is_the_papers_testbed():
    stack = load_stack("testbed")
    assert stack.path == STACKS_DIR / "testbed.toml"
    assert set(stack.hosts) == {"workstation", "pi-blue", "pi-red"}
    assert stack.prefix == "plcsafe/testbed"
    names = [s.name for s in stack.services]
    assert names[0] == "router"
    by_host = {h: {s.name for s in stack.on_host(h)} for h in stack.hosts}
    assert {"router", "arbiter", "reconstructor"} <= by_host["workstation"]
    for colour in ("blue", "red"):
        host = by_host[f"pi-{colour}"]
        assert host == {f"planner-{colour}", f"driver-{colour}"}
        driver = stack.service(f"driver-{colour}")
        assert stack.ready_target(driver) == ("alive", f"plcsafe/testbed/alive/plc_driver/plc-{colour}")
        assert names.index(f"planner-{colour}") < names.index(f"driver-{colour}")
    # one arbiter for the cell
    arbiters = [s for s in stack.services if "services.stop_arbiter" in s.command]
    assert len(arbiters) == 1 and stack.ready_target(arbiters[0])[1].endswith("/stop_arbiter/main")
    assert [s.name for s in stack.on_host("all")] == names
    # the simulated testbed runs only when the whole cell is simulated on one machine
    assert "sim" in names and stack.service("sim").simulation_only
    assert "sim" not in by_host["workstation"]


def test_testbed_commands_resolve_to_this_interpreter_and_the_router():
    stack = load_stack("testbed")
    for svc in stack.services:
        argv = stack.argv(svc)
        assert argv[0] == sys.executable
        assert not any("{" in a for a in argv), argv
        # the testbed runs with TLS: every service, the router too, with its identity
        assert stack.router.startswith("tls/") and argv[-2:] == ["--tls", f"pki/{svc.identity}"]
        if svc.name == "router":
            assert "--connect" not in argv and argv[argv.index("--listen") + 1] == stack.router
            assert stack.ready_target(svc) == ("tcp", stack.router)
        else:
            assert argv[-7:-2] == ["--connect", stack.router, "--no-multicast-scouting", "--cfg", "connect/timeout_ms:-1"]
            assert "router" in svc.depends_on
            if "--cell" in argv:
                assert argv[argv.index("--cell") + 1] == "testbed"


def test_router_override_changes_every_client():
    stack = load_stack("testbed").with_router("tls/127.0.0.1:17001")
    for svc in stack.services:
        assert "tls/127.0.0.1:17001" in stack.argv(svc)
    with pytest.raises(ConfigError) as exc:
        load_stack("testbed").with_router("udp/1.2.3.4")
    assert exc.value.field == "--router" and exc.value.value == "udp/1.2.3.4"
    # leaving TLS takes the one explicit step, never a changed endpoint
    with pytest.raises(ConfigError, match="--insecure"):
        load_stack("testbed").with_router("tcp/127.0.0.1:17001")
    plain = load_stack("testbed").insecure().with_router("tcp/127.0.0.1:17001")
    assert all("--tls" not in plain.argv(svc) for svc in plain.services)


def test_a_tls_stack_needs_an_identity_for_every_client(tmp_path):
    text = BASE.replace('router = "tcp/127.0.0.1:7447"', 'router = "tls/127.0.0.1:7447"') + ROUTER.replace(
        'zenoh_client = false', 'zenoh_client = false\nidentity = "router.main"') + """
[[services]]
name = "arbiter"
host = "here"
command = ["python", "-m", "services.stop_arbiter"]
"""
    with pytest.raises(ConfigError) as exc:
        load_stack(write(tmp_path, text))
    assert exc.value.field == "services[arbiter].identity"
    stack = load_stack(write(tmp_path, text + 'identity = "arbiter.main"\n'))
    assert stack.argv(stack.service("arbiter"))[-2:] == ["--tls", "pki/arbiter.main"]
    assert stack.argv(stack.service("router"))[-2:] == ["--tls", "pki/router.main"]
    with pytest.raises(ConfigError) as exc:
        load_stack(write(tmp_path, text.replace("[hosts.there]", '[hosts.there]\nrouter = "tcp/127.0.0.1:7500"')))
    assert exc.value.field == "hosts.there.router"


def test_up_record_adds_a_recorder_after_the_router(tmp_path):
    stack = load_stack("testbed").with_recorder("pi-blue", out=str(tmp_path / "cell.mcap"), incidents=str(tmp_path / "inc"))
    names = [s.name for s in stack.services]
    assert names.index("recorder") == names.index("router") + 1
    rec = stack.service("recorder")
    assert rec.host == stack.service("router").host and rec.depends_on == ["router"]
    argv = stack.argv(rec)
    assert argv[:4] == [sys.executable, "-m", "plcsafe", "record"] and stack.router in argv
    assert rec.identity == "observer.recorder" and argv[argv.index("--tls") + 1] == stack.identity_dir("observer.recorder")
    assert argv[argv.index("--out") + 1] == str(tmp_path / "cell.mcap") and argv[argv.index("--incidents") + 1] == str(tmp_path / "inc")
    assert stack.ready_target(rec) == ("alive", "plcsafe/testbed/alive/recorder/main")
    with pytest.raises(ConfigError) as exc:
        stack.with_recorder("all", out="again.mcap")
    assert exc.value.value == "recorder"


def test_every_shipped_stack_loads():
    files = sorted(STACKS_DIR.glob("*.toml"))
    assert files
    for f in files:
        stack = load_stack(f)
        assert stack.services, f


# --------------------------------------------------------------------------- forms and resolution


def test_table_form_equals_array_form(tmp_path):
    a = load_stack(write(tmp_path, BASE + ROUTER + """
[[services]]
name = "svc"
host = "there"
command = ["plcsafe", "arbiter", "--id", "main", "--host-name", "{host}"]
ready = "alive/stop_arbiter/main"
depends_on = ["router"]
env = { A = "{stack}-{cell}" }
"""))
    (tmp_path / "b").mkdir()
    b = load_stack(write(tmp_path / "b", BASE + """
[services.router]
host = "here"
command = ["python", "-m", "plcsafe", "router", "--listen", "{router}"]
zenoh_client = false
ready = "{router}"

[services.svc]
host = "there"
command = ["plcsafe", "arbiter", "--id", "main", "--host-name", "{host}"]
ready = "alive/stop_arbiter/main"
depends_on = ["router"]
env = { A = "{stack}-{cell}" }
"""))
    assert a.services == b.services
    svc = a.service("svc")
    assert a.argv(svc)[:3] == [sys.executable, "-m", "plcsafe"]
    assert a.argv(svc)[3:7] == ["arbiter", "--id", "main", "--host-name"] and a.argv(svc)[7] == "there"
    assert a.environment(svc) == {"A": "t-testbed"}
    assert a.argv(svc, python="/opt/plcsafe/.venv/bin/python")[0] == "/opt/plcsafe/.venv/bin/python"


def test_literal_braces_are_escaped(tmp_path):
    stack = load_stack(write(tmp_path, BASE + """
[[services]]
name = "s"
host = "here"
command = ["python", "-c", "print({{1: 2}})"]
zenoh_client = false
"""))
    assert stack.argv(stack.service("s"))[2] == "print({1: 2})"


def test_cell_path_is_relative_to_the_stack_file(tmp_path):
    cell = Path(__file__).resolve().parent.parent / "deploy" / "cells" / "testbed.toml"
    (tmp_path / "cells").mkdir()
    (tmp_path / "cells" / "mine.toml").write_text(cell.read_text())
    stack = load_stack(write(tmp_path, BASE.replace('cell = "testbed"', 'cell = "cells/mine.toml"') + ROUTER))
    assert stack.cell == str(tmp_path / "cells" / "mine.toml")


# --------------------------------------------------------------------------- errors


BAD = [
    # (snippet appended after BASE + ROUTER, field, value)
    ('[[services]]\nname = "x"\nhost = "here"\ncommand = ["a"]\nrestrat = "no"\n', "services[x].restrat", "no"),
    ('[[services]]\nname = "x"\nhost = "here"\ncommand = ["a"]\nrestart = "sometimes"\n', "services[x].restart", "sometimes"),
    ('[[services]]\nname = "x"\nhost = "nowhere"\ncommand = ["a"]\n', "services[x].host", "nowhere"),
    ('[[services]]\nname = "x"\nhost = "here"\ncommand = ["a"]\ndepends_on = ["ghost"]\n', "services[x].depends_on", "ghost"),
    ('[[services]]\nname = "x"\nhost = "here"\ncommand = ["a", "{sensor}"]\n', "services[x].command[1]", "{sensor}"),
    ('[[services]]\nname = "x"\nhost = "here"\ncommand = []\n', "services[x].command", []),
    ('[[services]]\nname = "x"\nhost = "here"\ncommand = ["a"]\nmax_restarts = -1\n', "services[x].max_restarts", -1),
    ('[[services]]\nname = "x"\nhost = "here"\ncommand = ["a"]\nready = "tcp/nohost"\n', "services[x].ready", "tcp/nohost"),
    ('[[services]]\nname = "x"\nhost = "here"\ncommand = ["a"]\nready = "/alive/x/y"\n', "services[x].ready", "/alive/x/y"),
    ('[[services]]\nname = "router"\nhost = "here"\ncommand = ["a"]\n', "services[router].name", "router"),
    ('[[services]]\nname = "x y"\nhost = "here"\ncommand = ["a"]\n', "services[x y].name", "x y"),
    ('[[services]]\nname = "x"\nhost = "here"\ncommand = ["a"]\nrestart_backoff_s = 5\nrestart_backoff_max_s = 1\n', "services[x].restart_backoff_max_s", 1.0),
    ('[[services]]\nname = "sim"\nhost = "here"\ncommand = ["a"]\nsimulation_only = true\n'
     '[[services]]\nname = "x"\nhost = "here"\ncommand = ["a"]\ndepends_on = ["sim"]\n', "services[x].depends_on", "sim"),
    ('[[services]]\nname = "x"\nhost = "here"\ncommand = ["a"]\ndepends_on = ["y"]\n'
     '[[services]]\nname = "y"\nhost = "here"\ncommand = ["a"]\ndepends_on = ["x"]\n', "depends_on", None),
]


@pytest.mark.parametrize("snippet,field,value", BAD)
def test_bad_service_names_file_field_value(tmp_path, snippet, field, value):
    path = write(tmp_path, BASE + ROUTER + snippet)
    with pytest.raises(ConfigError) as exc:
        load_stack(path)
    err = exc.value
    assert err.file == str(path)
    assert field in err.field, err
    if value is not None:
        assert err.value == value, err
    assert str(path) in str(err)


def test_cycle_is_reported_with_its_path(tmp_path):
    with pytest.raises(ConfigError) as exc:
        load_stack(write(tmp_path, BASE + BAD[-1][0]))
    assert "x -> y -> x" in str(exc.value) or "y -> x -> y" in str(exc.value)


@pytest.mark.parametrize("text,field", [
    (BASE.replace('router = "tcp/127.0.0.1:7447"', 'router = "127.0.0.1:7447"'), "stack.router"),
    (BASE.replace('name = "t"', 'name = "a/b"'), "stack.name"),
    (BASE.replace('cell = "testbed"', 'cell = "no-such-cell"'), "stack.cell"),
    ("[stack]\nname = 't'\n", "hosts"),
    (BASE + "[unknown]\n", "unknown"),
    (BASE + "[[services]\n", "<file>"),
])
def test_bad_stack_section(tmp_path, text, field):
    with pytest.raises(ConfigError) as exc:
        load_stack(write(tmp_path, text))
    assert exc.value.field == field and exc.value.file == str(tmp_path / "stack.toml")


def test_missing_stack_file_lists_the_shipped_ones(tmp_path):
    with pytest.raises(ConfigError) as exc:
        load_stack("no-such-stack")
    assert "testbed" in str(exc.value)


def test_unknown_host_on_the_command_line():
    with pytest.raises(ConfigError) as exc:
        load_stack("testbed").on_host("pi-green")
    assert exc.value.field == "--host" and exc.value.value == "pi-green"


@pytest.mark.parametrize("ep,expected", [
    ("tcp/127.0.0.1:7447", ("127.0.0.1", 7447)),
    ("tcp/[::1]:80", ("::1", 80)),
    ("tcp/workstation.local:7447", ("workstation.local", 7447)),
])
def test_parse_endpoint(ep, expected):
    assert parse_endpoint(ep) == expected


@pytest.mark.parametrize("ep", ["udp/1.2.3.4:5", "tcp/1.2.3.4", "tcp/1.2.3.4:0", "tcp/1.2.3.4:70000", "tcp/:80"])
def test_parse_endpoint_rejects(ep):
    with pytest.raises(ValueError):
        parse_endpoint(ep)


# --------------------------------------------------------------------------- dependency order


@st.composite
def dags(draw):
    n = draw(st.integers(1, 12))
    deps = [sorted(draw(st.sets(st.integers(0, i - 1), max_size=i)) if i else []) for i in range(n)]
    perm = draw(st.permutations(range(n)))  # file order differs from dependency order
    return [(f"s{i}", [f"s{d}" for d in deps[i]]) for i in perm]


@settings(max_examples=60, deadline=None)
@given(dags())
def test_order_puts_every_service_after_its_dependencies(tmp_path_factory, services):
    tmp = tmp_path_factory.mktemp("dag")
    body = "".join(f'[[services]]\nname = "{n}"\nhost = "here"\ncommand = ["a"]\ndepends_on = {d!r}\n'.replace("'", '"')
                   for n, d in services)
    stack = load_stack(write(tmp, BASE + body))
    order = [s.name for s in stack.services]
    assert sorted(order) == sorted(n for n, _ in services)
    for name, deps in services:
        for d in deps:
            assert order.index(d) < order.index(name)


# --------------------------------------------------------------------------- restart policy


def spec(**kw) -> ServiceSpec:
    return ServiceSpec(name="s", host="h", command=["a"], **kw)


@settings(max_examples=200, deadline=None)
@given(
    max_restarts=st.integers(0, 6),
    window_s=st.floats(1.0, 100.0),
    backoff_s=st.floats(0.0, 2.0),
    gaps=st.lists(st.floats(0.0, 30.0), min_size=1, max_size=40),
)
def test_never_more_than_max_restarts_in_a_window(max_restarts, window_s, backoff_s, gaps):
    s = spec(max_restarts=max_restarts, restart_window_s=window_s, restart_backoff_s=backoff_s,
             restart_backoff_max_s=max(backoff_s, 4.0))
    t, restarts = 0.0, []
    for gap in gaps:  # the service crashes `gap` seconds after each (re)start
        t += gap
        d = decide_restart(s, 1, False, restarts, t)
        if not d.restart:
            assert len([r for r in restarts if t - r < window_s]) >= max_restarts
            break
        assert backoff_s <= d.delay_s or d.delay_s == s.restart_backoff_max_s
        assert d.delay_s <= s.restart_backoff_max_s
        t += d.delay_s
        restarts.append(t)
        assert len([r for r in restarts if t - r < window_s]) <= max_restarts


def test_backoff_doubles_then_caps():
    s = spec(max_restarts=10, restart_window_s=1000, restart_backoff_s=0.5, restart_backoff_max_s=3.0)
    delays, restarts = [], []
    for t in range(6):
        d = decide_restart(s, 1, False, restarts, float(t))
        delays.append(d.delay_s)
        restarts.append(float(t))
    assert delays == [0.5, 1.0, 2.0, 3.0, 3.0, 3.0]


@pytest.mark.parametrize("policy,code,failed,restart", [
    ("on-failure", 1, False, True),
    ("on-failure", -9, False, True),   # killed by a signal
    ("on-failure", 0, False, False),   # clean exit
    ("on-failure", 0, True, True),     # exited 0 but never became ready
    ("on-failure", 2, False, False),   # a usage/configuration error: restarting will not help
    ("always", 2, False, False),
    ("on-failure", 2, True, True),     # ...unless it is the supervisor that stopped it
    ("always", 0, False, True),
    ("no", 1, False, False),
    ("no", 0, True, False),
])
def test_policy(policy, code, failed, restart):
    assert decide_restart(spec(restart=policy), code, failed, [], 0.0).restart is restart


def test_old_restarts_leave_the_window():
    s = spec(max_restarts=2, restart_window_s=10.0)
    assert not decide_restart(s, 1, False, [1.0, 2.0], 5.0).restart
    assert decide_restart(s, 1, False, [1.0, 2.0], 11.5).restart


def test_a_host_with_its_own_router(tmp_path):
    stack = load_stack(write(tmp_path, BASE.replace("[hosts.there]", '[hosts.there]\nrouter = "tcp/127.0.0.1:7500"') + ROUTER + """
[[services]]
name = "edge-router"
host = "there"
command = ["plcsafe", "router", "--listen", "{router}", "--connect", "{central_router}"]
zenoh_client = false
ready = "{router}"
depends_on = ["router"]

[[services]]
name = "far"
host = "there"
command = ["plcsafe", "planner"]
ready = "alive/curtain_planner/x"
depends_on = ["edge-router"]

[[services]]
name = "near"
host = "here"
command = ["plcsafe", "arbiter"]
depends_on = ["router"]
"""))
    assert stack.router_of("there") == "tcp/127.0.0.1:7500" and stack.router_of("here") == "tcp/127.0.0.1:7447"
    edge = stack.argv(stack.service("edge-router"))
    assert edge[-4:] == ["--listen", "tcp/127.0.0.1:7500", "--connect", "tcp/127.0.0.1:7447"]
    assert stack.ready_target(stack.service("edge-router")) == ("tcp", "tcp/127.0.0.1:7500")
    assert stack.argv(stack.service("far"))[-5:-2] == ["--connect", "tcp/127.0.0.1:7500", "--no-multicast-scouting"]
    assert stack.argv(stack.service("near"))[-5:-2] == ["--connect", "tcp/127.0.0.1:7447", "--no-multicast-scouting"]
    # --router moves the central router only
    moved = stack.with_router("tcp/127.0.0.1:7600")
    assert moved.argv(moved.service("edge-router"))[-1] == "tcp/127.0.0.1:7600"
    assert moved.router_of("there") == "tcp/127.0.0.1:7500"


def test_bad_host_router(tmp_path):
    with pytest.raises(ConfigError) as exc:
        load_stack(write(tmp_path, BASE.replace("[hosts.there]", '[hosts.there]\nrouter = "7500"')))
    assert exc.value.field == "hosts.there.router" and exc.value.value == "7500"
