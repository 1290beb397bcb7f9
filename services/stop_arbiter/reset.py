"""``plcsafe reset <robot> --operator NAME``: ask the arbiter to resume a manual-reset robot.

Publishes a ResetRequest signed with the operator's key (``--key FILE``, default
``<keys_dir>/operators/<NAME>.key``; on a simulated cell without configured keys one is made in
the development keys directory) on ``arbiter/reset`` and waits for the arbiter's ResetReply on
``arbiter/reset/reply``. The arbiter refuses a request it cannot authenticate. Exit code 0 if
accepted, 1 if refused (the reply says why: the cause that still holds, or why the request was
not authenticated), 2 if no reply came before the deadline or the arguments are bad.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from common.bus import STATE, Bus, ZenohOptions, add_zenoh_args, now_ns
from common.config import load_cell
from common.errors import ConfigError
from common.keys import check_id
from common.messages import ResetReply
from common.signing import SigningKey, cell_keys_dir, ensure_dev_keys, sign_reset


def operator_key(cell, operator: str, key_file: str | None) -> SigningKey:
    """The operator's signing key: ``key_file``, else ``<keys_dir>/operators/<operator>.key``;
    in a development keys directory a missing one is made (and said so on stderr)."""
    if key_file:
        return SigningKey.load(Path(key_file))
    path, dev = cell_keys_dir(cell)
    if dev:
        keydir = ensure_dev_keys(path, lambda text: print(text, file=sys.stderr))
        if not keydir.operator_key_path(operator).exists():
            key, written = keydir.issue_operator_key(operator)
            print(f"plcsafe reset: made development key {key.key_id} for operator {operator!r} in {written}", file=sys.stderr)
            return key
        return SigningKey.load(keydir.operator_key_path(operator))
    from common.signing import KeyDir

    key_path = KeyDir(path).operator_key_path(operator)
    if not key_path.exists():
        raise ConfigError(key_path, "--key", "<missing>", f"operator {operator!r}'s private key; 'plcsafe keys issue operator NAME' makes one")
    return SigningKey.load(key_path)


def request_reset(cell, opts: ZenohOptions, robot: str, operator: str, timeout_s: float, key: SigningKey) -> ResetReply | None:
    """Send one reset request, signed with the operator's key, and return the arbiter's reply (None on timeout)."""
    keys = cell.keys
    with Bus(opts, keys, "plcsafe_reset", f"pid{os.getpid()}") as bus:  # operator names need not be key-safe
        replies = bus.subscribe(keys.arbiter_reset_reply)
        sent_ns = now_ns()
        bus.put(keys.arbiter_reset, sign_reset(key, cell.name, robot=robot, operator=operator, stamp_ns=sent_ns), STATE)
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
    ap.add_argument("--operator", required=True, help="who resets (recorded by the arbiter; must own the signing key)")
    ap.add_argument("--key", default=None, metavar="FILE", help="the operator's private key (default: <keys_dir>/operators/<operator>.key)")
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
        key = operator_key(cell, args.operator, args.key)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    reply = request_reset(cell, opts, args.robot, args.operator, args.timeout_s, key)
    if reply is None:
        print(f"reset {args.robot}: no reply from the stop arbiter within {args.timeout_s:g} s", file=sys.stderr)
        return 2
    print(f"reset {reply.robot}: {'accepted' if reply.accepted else 'refused'}: {reply.reason}")
    return 0 if reply.accepted else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
