"""``plcsafe keys ...``: make, list, rotate and revoke a cell's signing keys (docs/security.md).

::

    plcsafe keys init                      the first permit key of a cell (and 'active')
    plcsafe keys issue permit              another permit key, for a rotation (not active yet)
    plcsafe keys issue operator NAME       an operator's key pair for 'plcsafe reset'
    plcsafe keys activate KEY_ID           the arbiter signs with KEY_ID from now on (no restart)
    plcsafe keys revoke permit KEY_ID      remove a permit key (never the active one)
    plcsafe keys revoke operator NAME      remove an operator's key
    plcsafe keys list                      what the directory holds

The directory is ``--dir DIR``, else the cell's ``signing.keys_dir`` (``--cell``, default
testbed; a simulated cell without one uses the development directory run/keys). Exit code 0 on
success, 2 on a bad argument or a refused operation (the message says why).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common.config import load_cell
from common.errors import ConfigError
from common.signing import KeyDir, cell_keys_dir


def _keydir(args: argparse.Namespace) -> KeyDir:
    if args.dir:
        return KeyDir(Path(args.dir))
    path, _dev = cell_keys_dir(load_cell(args.cell))
    return KeyDir(path)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="plcsafe keys", description=__doc__.splitlines()[0])
    ap.add_argument("--cell", default="testbed", help="cell TOML file or name whose signing.keys_dir to use (default: testbed)")
    ap.add_argument("--dir", default=None, metavar="DIR", help="the keys directory (overrides --cell)")
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("init", help="make the first permit key")
    issue = sub.add_parser("issue", help="make another key")
    issue.add_argument("kind", choices=("permit", "operator"))
    issue.add_argument("name", nargs="?", help="operator name (issue operator)")
    act = sub.add_parser("activate", help="sign permits with this key from now on")
    act.add_argument("key_id")
    rev = sub.add_parser("revoke", help="remove a key")
    rev.add_argument("kind", choices=("permit", "operator"))
    rev.add_argument("which", help="permit key id, or operator name")
    sub.add_parser("list", help="list the keys")
    args = ap.parse_args(argv)
    try:
        keydir = _keydir(args)
        return _run(args, keydir)
    except (ConfigError, ValueError, FileExistsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace, keydir: KeyDir) -> int:
    if args.cmd == "init":
        if keydir.permit_key_ids:
            raise ValueError(f"{keydir.permit_dir} already holds permit keys {keydir.permit_key_ids}; use 'plcsafe keys issue permit' to add one")
        key = keydir.issue_permit_key()
        keydir.activate(key.key_id)
        print(f"permit key {key.key_id}: private {keydir.permit_dir / (key.key_id + '.key')} (arbiter host only, mode 0600), "
              f"public {keydir.permit_dir / (key.key_id + '.pub')} (every robot side); active")
        return 0
    if args.cmd == "issue":
        if args.kind == "permit":
            key = keydir.issue_permit_key()
            print(f"permit key {key.key_id}: install {keydir.permit_dir / (key.key_id + '.pub')} on every robot side, "
                  f"then 'plcsafe keys activate {key.key_id}'")
            return 0
        if not args.name:
            raise ValueError("issue operator: the operator's NAME is required")
        key, path = keydir.issue_operator_key(args.name)
        print(f"operator {args.name!r}: key {key.key_id}; private {path} (give it to the operator only), "
              f"public {path.with_suffix('.pub')} (the arbiter host's {keydir.operators_dir})")
        return 0
    if args.cmd == "activate":
        keydir.activate(args.key_id)
        print(f"permit key {args.key_id} active: the arbiter signs with it within a second")
        return 0
    if args.cmd == "revoke":
        removed = keydir.revoke_permit_key(args.which) if args.kind == "permit" else keydir.revoke_operator(args.which)
        print("removed " + ", ".join(str(p) for p in removed) + "; remove the same files from every other host that holds them")
        return 0
    try:
        active = keydir.current().key_id
    except ConfigError as exc:  # a robot side's copy holds no private key: nothing is active here
        active = None
        if any(keydir.permit_dir.glob("*.key")):
            print(f"warning: {exc}", file=sys.stderr)
    print(f"keys directory {keydir.path}")
    for kid in keydir.permit_key_ids:
        private = (keydir.permit_dir / f"{kid}.key").exists()
        print(f"  permit   {kid}{'  active' if kid == active else ''}{'' if private else '  (public only)'}")
    for kid, name in sorted(keydir.operators.items(), key=lambda kv: kv[1]):
        print(f"  operator {kid}  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
