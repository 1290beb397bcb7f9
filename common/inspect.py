"""Reading plcsafe traffic as JSON: the decoder plugin for the ``zenoh`` command of
zenoh-cli, and ``plcsafe echo KEY`` which does the same without zenoh-cli.

``zenoh subscribe -k 'plcsafe/**' --decoder plcsafe`` prints every message as one JSON line
(arrays as lists; large arrays summarised by shape, dtype, min and max). A payload that does
not decode prints as a JSON line with its error, never a traceback.
"""

from __future__ import annotations

import argparse
import json

from common.errors import DecodeError
from common.messages import decode, to_jsonable


def render(key: str, value: bytes, *, max_array: int = 64) -> str:
    """One JSON line for a payload on key."""
    try:
        msg = decode(value)
    except DecodeError as err:
        return json.dumps({"key": key, "error": type(err).__name__, "field": err.field, "reason": err.reason})
    return json.dumps({"key": key, **to_jsonable(msg, max_array=max_array)}, allow_nan=False)


def zenoh_cli_decoder(key: str, value: bytes) -> str:
    """Entry point ``zenoh_cli.codecs.decoders:plcsafe``: (key, payload) -> JSON text.
    zenoh-cli hands over a KeyExpr and possibly ZBytes: normalise both."""
    if not isinstance(value, (bytes, bytearray, memoryview)):
        value = value.to_bytes() if hasattr(value, "to_bytes") else bytes(value)
    return render(str(key), bytes(value))


def echo_main(argv: list[str]) -> int:
    """``plcsafe echo KEY``: print every message under KEY as a JSON line until interrupted."""
    from common.bus import Bus, Shutdown, ZenohOptions, add_zenoh_args
    from common.keys import Keys

    ap = argparse.ArgumentParser(prog="plcsafe echo", description=echo_main.__doc__)
    ap.add_argument("key", help="key expression, e.g. 'plcsafe/testbed/**'")
    ap.add_argument("--count", type=int, default=0, help="exit after this many messages (0 = run until interrupted)")
    ap.add_argument("--max-array", type=int, default=64, help="arrays larger than this are summarised")
    add_zenoh_args(ap)
    args = ap.parse_args(argv)
    shutdown = Shutdown()
    seen = 0
    with Bus(ZenohOptions.from_args(args), Keys("plcsafe"), "echo", "cli", shutdown=shutdown) as bus:
        bus.subscribe(args.key, raw=True)
        while not shutdown.is_set():
            for item in bus.poll(0.2):
                print(render(item.key, item.payload, max_array=args.max_array), flush=True)
                seen += 1
                if args.count and seen >= args.count:
                    return 0
    return 0
