"""`cellguard worker CELL --robot R [--shard K/N]`: the Zenoh shell around the worker's step."""

from __future__ import annotations

import sys
import time
from collections import deque

from protocol import keys
from protocol.errors import ProtocolError
from protocol.messages import CellJoints, ObstaclePose, decode
from services.common.cell import CellError
from services.common.service import Service
from services.common.zenoh_io import add_zenoh_arguments, instance_id

JOINTS, POSE = 0, 1


def add_arguments(p) -> None:
    p.add_argument("cell", metavar="CELL", help="cell file, or with --cell-from-network the cell's name")
    p.add_argument("--robot", required=True, help="robot id")
    p.add_argument("--shard", default="0/1", metavar="K/N", help="this worker's shard K (0-based) of N (default 0/1: all links)")
    p.add_argument("--cell-from-network", action="store_true", help="fetch the cell from the cellguard/<cell>/cell queryable")
    add_zenoh_arguments(p)


def run(args) -> int:
    from services.worker.core import Worker, parse_shard

    try:
        shard = parse_shard(args.shard)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from services.common.cellshare import service_cell

    session = None
    try:
        cell, session = service_cell(args)
        cell.robot(args.robot)
        worker = Worker(cell, args.robot, shard)
    except (CellError, KeyError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        if session is not None:
            session.close()
        return 2
    svc = Service("worker", args, session=session, refusals=f"worker {args.robot}/{worker.shard}")

    def take(tag, sample) -> None:
        where = str(sample.key_expr)
        try:
            k = keys.parse(where)
        except ProtocolError as exc:
            return svc.refuse("key", where, str(exc))
        try:
            if tag == JOINTS:
                # every robot's joints of a cycle in one sample: each robot's taken, or refused, on its own
                msg = decode(sample.payload.to_bytes(), CellJoints)
                now = time.monotonic_ns()
                for js in msg.robots:
                    why = worker.on_joints(js, now)
                    if why:
                        svc.refuse(worker.state.last_refusal, where, why)
                return
            msg = decode(sample.payload.to_bytes(), ObstaclePose)
            if msg.obstacle != k.obstacle:
                return svc.refuse("key", where, f"pose of {msg.obstacle!r} on the key of {k.obstacle!r}")
            why = worker.on_obstacle(msg, time.time_ns())
        except ProtocolError as exc:
            return svc.refuse("malformed", where, str(exc))
        if why:
            svc.refuse(worker.state.last_refusal, where, why)

    svc.subscribe(keys.joints(cell.name), lambda s: take(JOINTS, s))
    svc.subscribe(keys.all_obstacle_poses(cell.name), lambda s: take(POSE, s))
    svc.alive(cell.name, f"{args.robot}-{worker.shard}-{instance_id()}")
    key = keys.distance(cell.name, args.robot, worker.shard)
    svc.out.declare([key])

    worker.warm_up()
    svc.ready(f"worker {args.robot} shard {worker.shard} ready: {len(worker.links)} links")
    reports = inexact = 0
    held: deque[tuple[int, int]] = deque(maxlen=20_000)  # (own joints received -> report published, compute), the latest
    wait = 0.2

    def turn() -> None:
        nonlocal reports, inexact, wait
        # Take everything queued, then compute only the newest cycle: never a backlog.
        svc.take(wait)
        now = time.monotonic_ns()
        if worker.ready(now):
            t_in = worker.state.own_arrival_ns
            rep = worker.compute(time.perf_counter_ns)
            svc.out.put(key, rep)
            reports += 1
            inexact += not rep.all_exact
            held.append((time.monotonic_ns() - t_in, rep.compute_ns))
            wait = 0.2
        elif worker.ready(None):
            wait = max(worker.wait_left_ns(now) / 1e9, 0.0001)  # waiting for the other robots' joints
        else:
            wait = 0.2

    svc.run(turn, lambda: svc.warn(svc.refusals.summary()))  # the summary before the teardown, which may end this process
    timing = ""
    if held:
        import numpy as np

        a = np.array(list(held)[len(held) // 10:] or list(held), dtype=float) / 1e6
        timing = (f"; in the worker p50 {np.median(a[:, 0]):.2f} ms p99 {np.percentile(a[:, 0], 99):.2f} ms"
                  f" (compute p50 {np.median(a[:, 1]):.2f} ms)")
    print(f"worker {args.robot}/{worker.shard}: {reports} reports ({inexact} ended on a bound, budget "
          f"{worker.budget_ns / 1e6:.2f} ms), {svc.refusals.total} inputs refused{timing}", flush=True)
    return 0
