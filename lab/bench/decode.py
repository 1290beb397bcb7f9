"""``plcsafe bench decode [--json]``: what decoding one Detection costs, fast path against generic.

Encodes a Detection of ``--hits`` hits (the arbiter bench's 64 by default, 2 robots) once, then
times ``common.messages.decode`` on it with the Detection's fast path (its arrays checked by
``_fast_array``) and with ``fast=False`` (every array through pydantic's wrap validator),
interleaved round by round in one process so both see the same machine load. Each figure is the
median over ``--rounds`` rounds of the mean of ``--number`` decodes, in µs per message. A
shared machine moves both; read the ratio, and the probe beside the absolute figures.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import timeit

import numpy as np

from common import messages
from lab.probe import probe_record


def sample_detection(hits: int, seed: int = 0) -> messages.Detection:
    """A safety-frame Detection of ``hits`` finite hits owned by two robots (or by none)."""
    rng = np.random.default_rng(seed)
    return messages.Detection(
        stamp_ns=1, seq=1, sensor="plc-blue", device="sim", frame_seq=1, curtain_seq=1, capture_ns=1, kind="safety",
        points_world=rng.uniform(-2.0, 2.0, (hits, 3)).astype(np.float32), intensities=rng.uniform(0, 1, hits).astype(np.float32),
        owners=rng.integers(-1, 2, hits).astype(np.int16), robots=["gp4-a1", "gp4-a2"], curtain_age_ns=1, healthy=True,
    )


def measure(hits: int, rounds: int, number: int) -> dict:
    payload = messages.encode(sample_detection(hits))
    if messages.encode(messages.decode(payload)) != messages.encode(messages.decode(payload, fast=False)):
        raise RuntimeError("the fast and the generic path decode the Detection differently")
    fast_us, generic_us = [], []
    for _ in range(rounds):
        fast_us.append(timeit.timeit(lambda: messages.decode(payload), number=number) / number * 1e6)
        generic_us.append(timeit.timeit(lambda: messages.decode(payload, fast=False), number=number) / number * 1e6)
    fast, generic = statistics.median(fast_us), statistics.median(generic_us)
    return {
        "hits": hits, "payload_bytes": len(payload), "rounds": rounds, "number": number,
        "fast_us": round(fast, 2), "generic_us": round(generic, 2), "saved_us": round(generic - fast, 2),
        "speedup": round(generic / fast, 2),
        "fast_us_min": round(min(fast_us), 2), "generic_us_min": round(min(generic_us), 2),
    }


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="plcsafe bench decode", description=__doc__.split("\n\n")[0])
    ap.add_argument("--hits", type=int, default=64, help="hits in the Detection (default 64)")
    ap.add_argument("--rounds", type=int, default=21, help="interleaved rounds (default 21)")
    ap.add_argument("--number", type=int, default=2000, help="decodes per round and path (default 2000)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.hits < 0 or args.rounds < 1 or args.number < 1:
        print("error: --hits must be >= 0, --rounds and --number >= 1", file=sys.stderr)
        return 2
    result = measure(args.hits, args.rounds, args.number)
    result["probe"] = probe_record()
    if args.json:
        print(json.dumps(result))
    else:
        print(f"decode one Detection ({result['hits']} hits, {result['payload_bytes']} bytes): fast {result['fast_us']} µs, "
              f"generic {result['generic_us']} µs -> {result['saved_us']} µs saved ({result['speedup']}x)")
        print(f"  machine-speed probe: {result['probe']['loop_3m_s']} s for the 3 M-iteration loop")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
