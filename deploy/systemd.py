"""``plcsafe deploy systemd``: render the systemd units of one host of a stack.

For every service of the host that names a unit (``systemd.unit = "plcsafe-plc-driver@plc-blue"``
in the stack file) it writes, into ``--out DIR``:

- the unit file from ``deploy/systemd/`` (``plcsafe-plc-driver@.service``), with the install
  prefix, cell, router and user filled in: sane defaults and all the hardening;
- a drop-in ``<unit>.service.d/10-stack.conf`` carrying what the stack says about that
  instance: the exact command (``ExecStart=``), environment, restart policy and start limits,
  stop timeout, ordering after its same-host dependencies, and the driver's devices;
- ``sysusers.d/plcsafe.conf`` (the dedicated system user), ``units.txt`` (the units to
  enable) and ``install.sh`` (copies, creates the user, enables and starts them);
- with ``--pki DIR``, ``tls/<identity>/``: the host's identities from ``plcsafe certs``, which
  ``install.sh`` installs under ``/etc/plcsafe/tls`` (key readable by the service group only).
  In a TLS stack every service runs with ``--tls /etc/plcsafe/tls/<identity>``; ``install.sh``
  refuses to start a unit whose identity is not installed.

Nothing here starts a process or imports a service.
"""

from __future__ import annotations

import argparse
import re
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from common.errors import ConfigError
from common.tls import INSECURE_WARNING
from deploy.stackfile import ServiceSpec, Stack, load_stack

TEMPLATES_DIR = Path(__file__).resolve().parent / "systemd"
DEFAULT_PREFIX = "/opt/plcsafe"
DEFAULT_USER = "plcsafe"
DEFAULT_TLS_DIR = "/etc/plcsafe/tls"

_PLAIN = re.compile(r"^[A-Za-z0-9_./:=@+,\[\]-]+$")


def quote_word(word: str) -> str:
    """One ExecStart= argument: specifiers (%) and variables ($) escaped, quoted if needed."""
    if any(ord(c) < 32 or ord(c) == 127 for c in word):
        raise ValueError(f"argument {word!r}: control characters cannot go into a unit file")
    w = word.replace("%", "%%").replace("$", "$$")
    if _PLAIN.match(w):
        return w
    return '"' + w.replace("\\", "\\\\").replace('"', '\\"') + '"'


def quote_env(key: str, value: str) -> str:
    """One Environment= assignment, quoted (Environment= expands specifiers, not variables)."""
    if not re.match(r"^[A-Za-z_][A-Za-z0-9_]*$", key):
        raise ValueError(f"environment variable name {key!r} is not valid for systemd")
    if any(ord(c) < 32 or ord(c) == 127 for c in value):
        raise ValueError(f"environment {key}: control characters cannot go into a unit file")
    text = f"{key}={value}".replace("%", "%%")
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _seconds(value: float) -> str:
    ms = round(value * 1000)
    return f"{ms // 1000}s" if ms % 1000 == 0 else f"{ms}ms"


@dataclass(frozen=True)
class Rendered:
    """What was rendered for a host: files written and the instance units to enable."""

    out: Path
    files: tuple[Path, ...]
    units: tuple[str, ...]  # e.g. plcsafe-plc-driver@plc-blue.service
    skipped: tuple[str, ...]  # services of the host without a systemd unit


def template_name(unit: str) -> str:
    """plcsafe-plc-driver@plc-blue -> plcsafe-plc-driver@.service; plcsafe-router -> plcsafe-router.service."""
    base, at, _inst = unit.partition("@")
    return f"{base}{at}.service"


def render_template(name: str, stack: Stack, host: str, *, prefix: str, user: str, tls_dir: str = DEFAULT_TLS_DIR) -> str:
    """A unit template from deploy/systemd with its @PLACEHOLDERS@ filled."""
    path = TEMPLATES_DIR / name
    try:
        text = path.read_text()
    except OSError:
        known = sorted(p.name for p in TEMPLATES_DIR.glob("*.service"))
        raise ConfigError(stack.path, "systemd.unit", name, f"a unit with a template in deploy/systemd: {known}") from None
    values = {
        "@PREFIX@": prefix,
        "@BIN@": f"{prefix}/.venv/bin",
        "@CELL@": quote_word(stack.cell),
        "@ROUTER@": quote_word(stack.router_of(host)),
        "@USER@": user,
        "@GROUP@": user,
        "@STACK@": stack.name,
        "@TLS_DIR@": tls_dir,
    }
    for k, v in values.items():
        text = text.replace(k, v)
    left = re.findall(r"@[A-Z_]+@", text)
    if left:
        raise ValueError(f"{path}: unknown placeholders {sorted(set(left))}")
    return text


def render_dropin(svc: ServiceSpec, stack: Stack, *, prefix: str, tls_dir: str = DEFAULT_TLS_DIR) -> str:
    """The drop-in that makes one instance run exactly what the stack says."""
    bin_dir = f"{prefix}/.venv/bin"
    argv = stack.argv(svc, python=f"{bin_dir}/python", tls_dir=tls_dir)
    local = {s.name: s for s in stack.on_host(svc.host)}
    after = [f"{local[d].systemd.unit}.service" for d in svc.depends_on if d in local and local[d].systemd.unit]
    remote = [d for d in svc.depends_on if d not in local or not local[d].systemd.unit]
    restart = {"on-failure": "on-failure", "always": "always", "no": "no"}[svc.restart]
    lines = [
        f"# {svc.systemd.unit}.service: service {svc.name!r} of stack {stack.name!r} ({stack.path.name}), host {svc.host!r}.",
        "# Rendered by 'plcsafe deploy systemd'; edit the stack file and render again rather than this file.",
    ]
    if remote:
        lines.append(f"# Depends on {', '.join(remote)} on another host: systemd cannot order across hosts; the")
        lines.append("# service itself waits for the bus (and the arbiter keeps the robots stopped meanwhile).")
    lines += [
        "",
        "[Unit]",
        f"StartLimitIntervalSec={_seconds(svc.restart_window_s)}",
        f"StartLimitBurst={svc.max_restarts + 1}",
    ]
    if after:
        lines += [f"After={' '.join(after)}", f"Wants={' '.join(after)}"]
    lines += [
        "",
        "[Service]",
        "ExecStart=",
        "ExecStart=" + " ".join(quote_word(w) for w in argv),
        f"Restart={restart}",
        f"RestartSec={_seconds(svc.restart_backoff_s)}",
        f"TimeoutStopSec={_seconds(svc.stop_timeout_s)}",
    ]
    if svc.no_restart_exit_codes:
        lines.append("RestartPreventExitStatus=" + " ".join(str(c) for c in svc.no_restart_exit_codes))
    env = stack.environment(svc)
    lines += [f"Environment={quote_env(k, v)}" for k, v in env.items()]
    for dev in svc.systemd.devices:
        lines.append(f"DeviceAllow={dev} rw")
    if svc.systemd.groups:
        lines.append("SupplementaryGroups=" + " ".join(svc.systemd.groups))
    if svc.systemd.realtime_priority is not None:
        # systemd sets the policy before dropping privileges; RestrictRealtime=no so that no
        # seccomp rule stands between the unit and the scheduling class it was given
        lines += ["CPUSchedulingPolicy=fifo", f"CPUSchedulingPriority={svc.systemd.realtime_priority}", "RestrictRealtime=no"]
    return "\n".join(lines) + "\n"


def sysusers(user: str) -> str:
    return (f"# The dedicated, unprivileged user of every plcsafe service (systemd-sysusers).\n"
            f'u {user} - "plcsafe services" /var/lib/plcsafe -\n')


def install_script(units: list[str], user: str, identities: list[str] = (), tls_dir: str = DEFAULT_TLS_DIR) -> str:
    q = " ".join(shlex.quote(u) for u in units)
    tls = ""
    if identities:
        ids = " ".join(shlex.quote(i) for i in identities)
        t = shlex.quote(tls_dir)
        tls = f"""# the identities (plcsafe certs): readable by root and the service group only
install -d -m 0755 {t}
for cn in {ids}; do
  if [ -d "$here/tls/$cn" ]; then
    install -d -m 0750 -o root -g {user} {t}/"$cn"
    install -m 0644 "$here/tls/$cn/ca.pem" "$here/tls/$cn/cert.pem" {t}/"$cn"/
    install -m 0640 -o root -g {user} "$here/tls/$cn/key.pem" {t}/"$cn"/key.pem
    if [ -f "$here/tls/$cn/access_control.json5" ]; then install -m 0644 "$here/tls/$cn/access_control.json5" {t}/"$cn"/; fi
  fi
  if [ ! -f {t}/"$cn"/key.pem ]; then
    echo "install.sh: no identity $cn in {tls_dir} (render with --pki DIR, or copy it from the PKI: see docs/deploy.md)" >&2
    exit 1
  fi
done
"""
    return f"""#!/bin/sh
# Install the rendered plcsafe units on this host (as root): copy them, create the '{user}'
# user, install the TLS identities, enable and start the instances. Rendered by 'plcsafe deploy systemd'.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
install -d /etc/systemd/system /etc/sysusers.d
for f in "$here"/*.service; do install -m 0644 "$f" /etc/systemd/system/; done
for d in "$here"/*.service.d; do
  [ -d "$d" ] || continue
  install -d "/etc/systemd/system/$(basename "$d")"
  install -m 0644 "$d"/*.conf "/etc/systemd/system/$(basename "$d")/"
done
install -m 0644 "$here/sysusers.d/plcsafe.conf" /etc/sysusers.d/plcsafe.conf
systemd-sysusers /etc/sysusers.d/plcsafe.conf
{tls}systemctl daemon-reload
systemctl enable --now {q}
"""


def render_host(stack: Stack, host: str, out: Path, *, prefix: str = DEFAULT_PREFIX, user: str = DEFAULT_USER,
                tls_dir: str = DEFAULT_TLS_DIR, pki: Path | None = None) -> Rendered:
    """Write the units of one host of the stack into out (created; our files overwritten); with
    pki (a plcsafe certs directory), also the host's identities under out/tls."""
    if host == "all":
        raise ConfigError(stack.path, "--host", host, f"one host ({sorted(stack.hosts)}): units are rendered per machine")
    if not prefix.startswith("/"):
        raise ConfigError(stack.path, "--prefix", prefix, "an absolute path (systemd needs absolute executables)")
    services = stack.on_host(host)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    units: list[str] = []
    skipped: list[str] = []
    templates: set[str] = set()
    for svc in services:
        unit = svc.systemd.unit
        if unit is None:
            skipped.append(svc.name)
            continue
        if f"{unit}.service" in units:
            raise ConfigError(stack.path, f"services[{svc.name}].systemd.unit", unit, "a unit used by one service of the host only")
        tname = template_name(unit)
        if tname not in templates:
            path = out / tname
            path.write_text(render_template(tname, stack, host, prefix=prefix, user=user, tls_dir=tls_dir))
            files.append(path)
            templates.add(tname)
        dropin_dir = out / f"{unit}.service.d"
        dropin_dir.mkdir(exist_ok=True)
        path = dropin_dir / "10-stack.conf"
        try:
            text = render_dropin(svc, stack, prefix=prefix, tls_dir=tls_dir)
        except ValueError as exc:
            raise ConfigError(stack.path, f"services[{svc.name}]", svc.command, str(exc)) from None
        path.write_text(text)
        files.append(path)
        units.append(f"{unit}.service")
    identities = [s.identity for s in services if s.systemd.unit and s.identity] if stack.tls else []
    if pki is not None:
        for cn in identities:
            src = pki / cn
            if not (src / "key.pem").is_file():
                raise ConfigError(stack.path, "--pki", str(pki), f"the identity {cn} (plcsafe certs issue --dir {pki} --stack {stack.path})")
            dst = out / "tls" / cn
            dst.mkdir(parents=True, exist_ok=True, mode=0o700)
            for f in sorted(src.iterdir()):
                shutil.copyfile(f, dst / f.name)
                (dst / f.name).chmod(0o600 if f.name == "key.pem" else 0o644)
                files.append(dst / f.name)
    (out / "sysusers.d").mkdir(exist_ok=True)
    for path, text in ((out / "sysusers.d" / "plcsafe.conf", sysusers(user)),
                       (out / "units.txt", "".join(f"{u}\n" for u in units)),
                       (out / "install.sh", install_script(units, user, identities, tls_dir))):
        path.write_text(text)
        files.append(path)
    (out / "install.sh").chmod(0o755)
    return Rendered(out, tuple(files), tuple(units), tuple(skipped))


def verify(rendered: Rendered) -> tuple[int, str]:
    """Run ``systemd-analyze verify`` on the rendered instance units: (return code, output).
    Warnings count as failures: an unknown key is only a warning to systemd."""
    exe = shutil.which("systemd-analyze")
    if exe is None:
        return (127, "systemd-analyze not found (Debian package: systemd)")
    paths = [str(rendered.out / u) for u in rendered.units]
    if not paths:
        return (0, "")
    proc = subprocess.run([exe, "verify", *paths], capture_output=True, text=True, timeout=120)
    text = (proc.stdout + proc.stderr).strip()
    return (proc.returncode or (1 if text else 0), text)


def main(argv: list[str]) -> int:
    """``plcsafe deploy systemd --stack STACK --host H --out DIR [--prefix P]``."""
    ap = argparse.ArgumentParser(prog="plcsafe deploy", description="Render deployment files for a host of a stack.")
    sub = ap.add_subparsers(dest="what", required=True)
    sd = sub.add_parser("systemd", help="systemd units (templates + per-instance drop-ins) for one host")
    sd.add_argument("--stack", default="testbed", help="stack file or name in deploy/stacks (default: testbed)")
    sd.add_argument("--host", required=True, help="the host to render for")
    sd.add_argument("--out", required=True, type=Path, help="output directory")
    sd.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"install prefix holding .venv (default: {DEFAULT_PREFIX})")
    sd.add_argument("--user", default=DEFAULT_USER, help=f"the dedicated service user (default: {DEFAULT_USER})")
    sd.add_argument("--router", default=None, metavar="ENDPOINT", help="override the stack's router endpoint")
    sd.add_argument("--tls-dir", default=DEFAULT_TLS_DIR, help=f"where the identities are installed on the host (default: {DEFAULT_TLS_DIR})")
    sd.add_argument("--pki", default=None, type=Path, help="the plcsafe certs directory: copy the host's identities into OUT/tls for install.sh")
    sd.add_argument("--verify", action="store_true", help="run systemd-analyze verify on the result")
    args = ap.parse_args(argv)
    try:
        stack = load_stack(args.stack)
        if args.router:
            stack = stack.with_router(args.router)
        rendered = render_host(stack, args.host, args.out, prefix=args.prefix.rstrip("/") or "/", user=args.user,
                               tls_dir=args.tls_dir.rstrip("/") or "/", pki=args.pki)
    except ConfigError as exc:
        print(f"plcsafe deploy: {exc}", file=sys.stderr)
        return 2
    print(f"rendered {len(rendered.units)} units for host {args.host} of stack {stack.name} into {rendered.out}:")
    for u in rendered.units:
        print(f"  {u}")
    for name in rendered.skipped:
        print(f"  (service {name!r} has no systemd.unit in the stack: not rendered)")
    if not stack.tls:
        print(f"WARNING: {INSECURE_WARNING}", file=sys.stderr)
    elif args.pki is None:
        print(f"the units use the identities in {args.tls_dir} on {args.host}: install them first, or render with --pki DIR")
    print(f"install on {args.host} with: sudo {rendered.out / 'install.sh'}")
    if args.verify:
        code, text = verify(rendered)
        print(text or "systemd-analyze verify: no findings")
        return 0 if code == 0 else 1
    return 0
