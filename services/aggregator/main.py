"""`cellguard aggregator CELL`: the Zenoh shell around the aggregator's step."""

from __future__ import annotations

import sys
import time

from protocol import keys
from protocol.errors import ProtocolError
from protocol.messages import DistanceReport, decode
from services.common.cell import CellError
from services.common.loglimit import Refusals
from services.common.zenoh_io import Inbox, Outbox, add_zenoh_arguments, warn, instance_id, liveliness_token, open_session, stop_flag

REPORT = 0


def add_arguments(p) -> None:
    p.add_argument("cell", metavar="CELL", help="cell file, or with --cell-from-network the cell's name")
    p.add_argument("--deadline-ms", type=float, default=None, metavar="MS",
                   help="wait this long for all shards of a cycle before publishing it incomplete (default: 4 cycles of the cell rate)")
    p.add_argument("--cell-from-network", action="store_true", help="fetch the cell from the cellguard/<cell>/cell queryable")
    add_zenoh_arguments(p)


def run(args) -> int:
    from services.aggregator.core import Aggregator

    from services.common.cellshare import service_cell

    try:
        cell, session = service_cell(args)
    except CellError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    # Four cycles: a worker that skips a cycle (it always works on the newest) still lands in time.
    deadline_s = (args.deadline_ms / 1000.0) if args.deadline_ms else 4.0 / cell.rate_hz
    if not deadline_s > 0:
        print("error: --deadline-ms must be > 0", file=sys.stderr)
        return 2
    agg = Aggregator(cell, int(deadline_s * 1e9))
    session = session or open_session(args)
    stop = stop_flag()
    inbox = Inbox(session)
    # Only the reports: they carry the witness velocities and which cycles they used (every
    # other subscription would cost this process about 0.1 ms of CPU a sample).
    inbox.subscribe(keys.all_distances(cell.name), REPORT)
    out = Outbox(session)
    token = liveliness_token(session, keys.alive(cell.name, "aggregator", instance_id()))
    refusals = Refusals("aggregator")

    def refuse(kind: str, where: str, problem: str) -> None:
        line = refusals.refuse(kind, where, problem, time.monotonic_ns())
        if line:
            warn(line)

    def take(sample) -> list:
        where = str(sample.key_expr)
        try:
            k = keys.parse(where)
        except ProtocolError as exc:
            refuse("key", where, str(exc))
            return []
        try:
            msg = decode(sample.payload.to_bytes(), DistanceReport)
        except ProtocolError as exc:
            refuse("malformed", where, str(exc))
            return []
        if (msg.robot, msg.shard) != (k.robot, k.shard):
            refuse("key", where, f"report of {msg.robot}/{msg.shard} on the key of {k.robot}/{k.shard}")
            return []
        closest, why = agg.on_report(msg, time.time_ns())
        if why:
            refuse(agg.last_refusal, where, why)
        return closest

    print(f"aggregator ready: {len(cell.robots)} robots, deadline {deadline_s * 1e3:.1f} ms", flush=True)
    published = incomplete = 0
    # Wake at least a few times per deadline so incomplete cycles go out on time.
    wait = max(min(deadline_s / 4, 0.05), 0.0005)
    try:
        while not stop.is_set():
            item = inbox.get(wait)
            while item is not None:
                for c in take(item[1]):
                    out.put(keys.closest(cell.name, c.robot), c)
                    published += 1
                item = inbox.get_nowait()
            for c in agg.tick(time.time_ns()):
                out.put(keys.closest(cell.name, c.robot), c)
                published += 1
                incomplete += 1
    finally:
        warn(refusals.summary())  # before the teardown, which may end this process
        from services.common.zenoh_io import shutdown_watchdog

        with shutdown_watchdog("aggregator"):
            inbox.close()
            out.close()
            token.undeclare()
            session.close()
    print(f"aggregator: {published} closest published ({incomplete} incomplete), {refusals.total} inputs refused", flush=True)
    return 0
