"""A sensor host on this machine: a network namespace joined to the root namespace by one veth
pair with a private /30 of its own, and nothing else (no route out of it, no forwarding).

``HostNamespace`` creates it on enter and deletes it (the pair goes with it) on exit, also
when the bench fails or is interrupted. ``cut()`` / ``restore()`` take the namespace's end of
the link down and up: the router's address stops answering, as when the host's cable is pulled.
Needs root (CAP_NET_ADMIN).
"""

from __future__ import annotations

import ctypes
import fcntl
import os
import socket
import struct
import subprocess
import threading
import time

CLONE_NEWNET, SIOCGIFFLAGS, SIOCSIFFLAGS, IFF_UP = 0x40000000, 0x8913, 0x8914, 0x1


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

    def cut(self) -> int:
        """Take the host's end down; returns the wall-clock ns stamped just before the ioctl
        that does it (``ip netns exec ... ip link set down`` took 4-23 ms here on a loaded
        machine, which a stamp taken before it would have charged to the fault's deadline)."""
        return self._set_up(False)

    def restore(self) -> int:
        return self._set_up(True)

    def _set_up(self, up: bool) -> int:
        """SIOCSIFFLAGS on the host's end, from a thread that entered the namespace (setns
        changes only the calling thread's namespace; the thread ends with the call)."""
        out: dict[str, object] = {}

        def run() -> None:
            libc = ctypes.CDLL(None, use_errno=True)
            try:
                fd = os.open(f"/var/run/netns/{self.name}", os.O_RDONLY)
                try:
                    if libc.setns(fd, CLONE_NEWNET) != 0:
                        raise OSError(ctypes.get_errno(), f"setns into {self.name}")
                finally:
                    os.close(fd)
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                    req = struct.pack("16sH", self.host_if.encode(), 0)
                    flags = struct.unpack("16sH", fcntl.ioctl(s, SIOCGIFFLAGS, req + b"\0" * 22)[:18])[1]
                    flags = flags | IFF_UP if up else flags & ~IFF_UP
                    out["t_ns"] = time.time_ns()
                    fcntl.ioctl(s, SIOCSIFFLAGS, struct.pack("16sH", self.host_if.encode(), flags) + b"\0" * 22)
            except OSError as exc:
                out["error"] = exc

        t = threading.Thread(target=run, name=f"netns-{self.name}")
        t.start()
        t.join()
        if "error" in out:
            raise RuntimeError(f"network namespace {self.name}: {self.host_if} {'up' if up else 'down'}: {out['error']}")
        return int(out["t_ns"])  # type: ignore[arg-type]

    def close(self) -> None:
        _ip("netns", "del", self.name, check=False)  # takes the veth pair with it
        _ip("link", "del", self.root_if, check=False)
        self.up = False

    def __exit__(self, *exc: object) -> None:
        self.close()
