"""A sensor host on this machine: a network namespace joined to the root namespace by one veth
pair with a private /30 of its own, and nothing else (no route out of it, no forwarding).

``HostNamespace`` creates it on enter and deletes it (the pair goes with it) on exit, also
when the bench fails or is interrupted. ``cut()`` / ``restore()`` take the namespace's end of
the link down and up: the router's address stops answering, as when the host's cable is pulled.
Needs root (CAP_NET_ADMIN).
"""

from __future__ import annotations

import os
import subprocess


def _ip(*args: str, ns: str | None = None, check: bool = True) -> subprocess.CompletedProcess:
    argv = ["ip", "netns", "exec", ns, "ip", *args] if ns else ["ip", *args]
    return subprocess.run(argv, capture_output=True, text=True, check=check, timeout=10)


class HostNamespace:
    """``ip netns`` namespace ``name`` with veth ``<tag>r`` (root side, ``root_ip``) and
    ``<tag>n`` (inside, ``host_ip``) on a /30."""

    def __init__(self, name: str, tag: str, subnet: str = "10.231.77.0"):
        a, b, c, d = (int(x) for x in subnet.split("."))
        if d % 4:
            raise ValueError(f"{subnet}: not the start of a /30")
        self.name, self.root_if, self.host_if = name, f"{tag}r"[:15], f"{tag}n"[:15]
        self.root_ip, self.host_ip = f"{a}.{b}.{c}.{d + 1}", f"{a}.{b}.{c}.{d + 2}"
        self.up = False

    @staticmethod
    def available() -> str | None:
        """None when namespaces can be made here, else why not."""
        if os.geteuid() != 0:
            return "needs root (CAP_NET_ADMIN) for ip netns"
        try:
            subprocess.run(["ip", "netns", "list"], capture_output=True, check=True, timeout=5)
        except (OSError, subprocess.SubprocessError) as exc:
            return f"ip netns unavailable: {exc}"
        return None

    def __enter__(self) -> "HostNamespace":
        busy = subprocess.run(["ip", "-br", "addr"], capture_output=True, text=True, timeout=5).stdout
        if self.root_ip in busy.split() or any(w.startswith(self.root_ip + "/") for w in busy.split()):
            raise RuntimeError(f"{self.root_ip} is already in use on this machine: choose another --subnet")
        try:
            _ip("netns", "add", self.name)
            _ip("link", "add", self.root_if, "type", "veth", "peer", "name", self.host_if)
            _ip("link", "set", self.host_if, "netns", self.name)
            _ip("addr", "add", f"{self.root_ip}/30", "dev", self.root_if)
            _ip("link", "set", self.root_if, "up")
            _ip("addr", "add", f"{self.host_ip}/30", "dev", self.host_if, ns=self.name)
            _ip("link", "set", self.host_if, "up", ns=self.name)
            _ip("link", "set", "lo", "up", ns=self.name)
        except subprocess.CalledProcessError as exc:
            self.close()
            raise RuntimeError(f"network namespace {self.name}: {' '.join(exc.cmd)}: {exc.stderr.strip()}") from None
        self.up = True
        return self

    def exec_argv(self, argv: list[str]) -> list[str]:
        """argv run inside the namespace (``ip netns exec`` execs it: the pid is the command's)."""
        return ["ip", "netns", "exec", self.name, *argv]

    def cut(self) -> None:
        _ip("link", "set", self.host_if, "down", ns=self.name)

    def restore(self) -> None:
        _ip("link", "set", self.host_if, "up", ns=self.name)

    def close(self) -> None:
        _ip("netns", "del", self.name, check=False)  # takes the veth pair with it
        _ip("link", "del", self.root_if, check=False)
        self.up = False

    def __exit__(self, *exc: object) -> None:
        self.close()
