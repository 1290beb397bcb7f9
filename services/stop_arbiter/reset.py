"""``plcsafe reset <robot> --operator NAME``: ask the arbiter to resume a manual-reset robot.

Publishes a ResetRequest on ``arbiter/reset`` and waits for the arbiter's ResetReply on
``arbiter/reset/reply``. Exit code 0 if accepted, 1 if refused (the reply says why: the
cause that still holds), 2 if no reply came before the deadline or the arguments are bad.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from common.bus import STATE, Bus, ZenohOptions, add_zenoh_args, now_ns
from common.config import load_cell
from common.errors import ConfigError
from common.keys import check_id
from common.messages import ResetReply, ResetRequest


def request_reset(cell, opts: ZenohOptions, robot: str, operator: str, timeout_s: float) -> ResetReply | None:
    """Send one reset request and return the arbiter's reply (None on timeout)."""
    keys = cell.keys
    with Bus(opts, keys, "plcsafe_reset", f"pid{os.getpid()}") as bus:  # operator names need not be key-safe
        replies = bus.subscribe(keys.arbiter_reset_reply)
        sent_ns = now_ns()
        bus.put(keys.arbiter_reset, ResetRequest(stamp_ns=sent_ns, seq=0, robot=robot, operator=operator), STATE)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for item in bus.poll(min(0.1, max(0.0, deadline - time.monotonic()))):
                msg = item.message
                if item.sub is replies and isinstance(msg, ResetReply) and msg.robot == robot and msg.operator == operator and msg.stamp_ns >= sent_ns:
                    return msg
    return None


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="plcsafe reset", description=__doc__.splitlines()[0])
    ap.add_argument("robot", help="robot id")
    ap.add_argument("--operator", required=True, help="who resets (recorded by the arbiter)")
    ap.add_argument("--cell", default="testbed", help="cell TOML file or name (default: testbed)")
    ap.add_argument("--timeout-s", type=float, default=3.0, help="how long to wait for the reply (default 3)")
    add_zenoh_args(ap)
    args = ap.parse_args(argv)
    try:
        cell = load_cell(args.cell)
        check_id("robot", args.robot)
        if not args.operator.strip():
            raise ValueError("--operator must not be empty")
        opts = ZenohOptions.from_args(args)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    reply = request_reset(cell, opts, args.robot, args.operator, args.timeout_s)
    if reply is None:
        print(f"reset {args.robot}: no reply from the stop arbiter within {args.timeout_s:g} s", file=sys.stderr)
        return 2
    print(f"reset {reply.robot}: {'accepted' if reply.accepted else 'refused'}: {reply.reason}")
    return 0 if reply.accepted else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
