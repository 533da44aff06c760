"""`cellguard aggregator CELL`: the Zenoh shell around the aggregator's step."""

from __future__ import annotations

import sys
import time

from protocol import keys
from protocol.errors import ProtocolError
from protocol.messages import DistanceReport, decode
from services.common.cell import CellError
from services.common.service import Service
from services.common.zenoh_io import add_zenoh_arguments


def add_arguments(p) -> None:
    p.add_argument("cell", metavar="CELL", help="cell file, or with --cell-from-network the cell's name")
    p.add_argument("--deadline-ms", type=float, default=None, metavar="MS",
                   help="wait this long for all shards of a cycle before publishing it incomplete (default: 4 cycles of the cell rate)")
    p.add_argument("--cell-from-network", action="store_true", help="fetch the cell from the cellguard/<cell>/cell queryable")
    add_zenoh_arguments(p)


def subscribe_reports(svc, agg, emit, clock) -> None:
    """Feed every shard's DistanceReport of ``agg``'s cell to ``agg``; ``emit(closests)`` gets what each completes.

    Only the reports: they carry the witness velocities and which cycles they used (every other
    subscription would cost the process about 0.1 ms of CPU a sample). A report on a key that is not
    its own robot's and shard's, or that does not decode, is refused and never reaches the step.
    """
    def on_report(sample) -> None:
        where = str(sample.key_expr)
        try:
            k = keys.parse(where)
        except ProtocolError as exc:
            return svc.refuse("key", where, str(exc))
        try:
            msg = decode(sample.payload.to_bytes(), DistanceReport)
        except ProtocolError as exc:
            return svc.refuse("malformed", where, str(exc))
        if (msg.robot, msg.shard) != (k.robot, k.shard):
            return svc.refuse("key", where, f"report of {msg.robot}/{msg.shard} on the key of {k.robot}/{k.shard}")
        closest, why = agg.on_report(msg, clock())
        if why:
            svc.refuse(agg.last_refusal, where, why)
        emit(closest)

    svc.subscribe(keys.all_distances(agg.cell.name), on_report)


def default_deadline_s(cell) -> float:
    """Four cycles: a worker that skips a cycle (it always works on the newest) still lands in time."""
    return 4.0 / cell.rate_hz


def run(args) -> int:
    from services.aggregator.core import Aggregator

    from services.common.cellshare import service_cell

    try:
        cell, session = service_cell(args)
    except CellError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    deadline_s = (args.deadline_ms / 1000.0) if args.deadline_ms else default_deadline_s(cell)
    if not deadline_s > 0:
        print("error: --deadline-ms must be > 0", file=sys.stderr)
        return 2
    agg = Aggregator(cell, int(deadline_s * 1e9))
    svc = Service("aggregator", args, session=session)
    count = {"published": 0, "incomplete": 0}

    def publish(closest, incomplete: bool = False) -> None:
        for c in closest:
            svc.out.put(keys.closest(cell.name, c.robot), c)
            count["published"] += 1
            count["incomplete"] += incomplete

    svc.out.declare(keys.closest(cell.name, r.id) for r in cell.robots)
    subscribe_reports(svc, agg, publish, time.time_ns)
    svc.alive(cell.name)
    # Wake at least a few times per deadline so incomplete cycles go out on time.
    wait = max(min(deadline_s / 4, 0.05), 0.0005)

    def turn() -> None:
        svc.take(wait)
        publish(agg.tick(time.time_ns()), incomplete=True)

    svc.ready(f"aggregator ready: {len(cell.robots)} robots, deadline {deadline_s * 1e3:.1f} ms")
    svc.run(turn, lambda: svc.warn(svc.refusals.summary()))  # the summary before the teardown, which may end this process
    print(f"aggregator: {count['published']} closest published ({count['incomplete']} incomplete), "
          f"{svc.refusals.total} inputs refused", flush=True)
    return 0
