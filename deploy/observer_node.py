"""``plcsafe observe``: the demo's observer as a runtime service (the worked example of
docs/architecture.md).

The core is :class:`deploy.observe.Observer`, used through its public API only: ``record(msg,
recv_ns)`` for every message, ``renderable`` for the view, ``rec`` for the recording. This
module adds the declarations (the keys it watches, a status line every few seconds) and the
entry point; the runtime does the rest (bus, readiness, shutdown, counting, logging).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from common.cli import add_common_args, load_service_cell, service_main, setup_logging, zenoh_options
from common.config import Cell
from common.messages import Message
from common.runtime import Input, Liveliness, Outputs, Service, Timer
from deploy.observe import Observer

log = logging.getLogger("plcsafe.observer")

STATUS_PERIOD_S = 5.0


class ObserverService(Service):
    """Everything the Observer records comes in through the runtime; nothing goes out."""

    name = "observer"

    def __init__(self, cell: Cell, observer: Observer, *, node_id: str = "main"):
        self.cell, self.keys, self.observer, self.node_id = cell, cell.keys, observer, node_id

    def inputs(self) -> list[Input | Liveliness]:
        k = self.keys
        keys = [k.sim_world, k.sim_intrusion, k.arbiter_state, k.arbiter_incident]
        keys += [key for s in self.cell.sensors for key in (k.detections(s.id), k.curtain(s.id), k.health(s.id))]
        keys += [k.status(r.id) for r in self.cell.robots]
        return [Input(key, Message, self._record) for key in keys]

    def timers(self) -> list[Timer]:
        return [Timer(self._status, period_s=STATUS_PERIOD_S)]

    def start(self, now_ns: int) -> Outputs:
        self.observer.rec.started_ns = now_ns
        return []

    def stop(self, now_ns: int) -> Outputs:
        self.observer.__exit__(None, None, None)  # attributes what waits, closes the record
        self.observer.rec.ended_ns = now_ns  # on the runtime's clock (virtual in lockstep)
        return []

    def _record(self, msg: Message, now_ns: int) -> Outputs:
        self.observer.record(msg, now_ns)
        return []

    def _status(self, now_ns: int) -> Outputs:
        if self.observer.state:
            log.info("states: %s", {r: s for r, (s, _) in self.observer.state.items()})
        return []


@service_main
def main(argv: list[str]) -> int:
    """``plcsafe observe``: watch a running cell, log its robots' states, write a report on exit."""
    from common.bus import Shutdown
    from common.runtime import run

    ap = argparse.ArgumentParser(prog="plcsafe observe", description="Watch a running cell (never talks back); write a report on SIGINT/SIGTERM.")
    ap.add_argument("--cell", default="testbed", help="cell TOML file or the name of one in deploy/cells (default: testbed)")
    ap.add_argument("--id", default="main", help="instance id (liveliness alive/observer/<id>)")
    ap.add_argument("--out", default=None, metavar="DIR", help="write report.md/report.json of what was seen here on exit")
    add_common_args(ap, realtime=False)
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    cell = load_service_cell(args.cell)
    observer = Observer(cell, zenoh_options(args))
    rc = run(ObserverService(cell, observer, node_id=args.id), observer.opts, shutdown=Shutdown())
    if args.out:
        from deploy.report import write_report

        write_report(observer.rec, Path(args.out))
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
