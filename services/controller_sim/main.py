"""`cellguard sim`: the controller simulator process (TCP ASCII server, Zenoh truth and obstacle poses)."""

from __future__ import annotations

import argparse
import selectors
import sys
import time

from services.common.cliargs import positive
from services.common.zenoh_io import add_zenoh_arguments, warn

MAX_CATCH_UP = 50  # ticks run back to back after a stall before the rest are skipped
TRUTH_TICKS = 10  # ticks per SimTruth sample: 50 samples/s at 500 Hz for every subscriber, each tick within 20 ms


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("cell", metavar="CELL", help="cell file (YAML)")
    p.add_argument("--port", type=int, required=True, help="TCP port to serve the ASCII protocol on")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--tick-hz", type=_rate, default=500.0, metavar="HZ", help="controller tick rate (default 500)")
    p.add_argument("--override-ramp", type=positive, default=4.0, metavar="PER_S",
                   help="fastest change of the applied override, fraction per second (default 4.0: 0 to 100%% in 0.25 s)")
    p.add_argument("--truth", action="store_true",
                   help=f"publish SimTruth: the joints of every robot at every tick, {TRUTH_TICKS} ticks per sample")
    p.add_argument("--no-obstacles", action="store_true", help="do not play the cell's scripted dynamic obstacles")
    p.add_argument("--obstacle-hz", type=_rate, default=100.0, metavar="HZ", help="obstacle pose rate (default 100)")
    p.add_argument("--start", choices=("run", "hold"), default="run",
                   help="run: programs start at once at 100%%; hold: robots wait held until RESUME (default run)")
    add_zenoh_arguments(p)


def _rate(s: str) -> float:
    v = positive(s)
    if v > 20000:
        raise argparse.ArgumentTypeError(f"at most 20000 Hz, got {s}")
    return v


def run(args: argparse.Namespace) -> int:
    from protocol import keys
    from services.common.cell import CellError, load_cell
    from services.common.service import Service
    from services.controller_sim.core import ControllerSim
    from services.controller_sim.server import LineServer

    try:
        cell = load_cell(args.cell)
    except CellError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return 2
    if not 0 <= args.port <= 65535:
        print(f"error: --port {args.port} is not a TCP port", file=sys.stderr, flush=True)
        return 2

    sim = ControllerSim(cell, tick_hz=args.tick_hz, ramp=args.override_ramp, start_held=args.start == "hold")
    # select() takes microsecond timeouts; epoll's are milliseconds, too coarse for a 2 ms tick.
    sel = selectors.SelectSelector()
    server = LineServer(sel, sim.handle_line, warn)
    svc = Service("sim", args)
    clock = svc.clock
    svc.alive(cell.name)
    truth_key = keys.sim_truth(cell.name)
    pose_keys = {o.id: keys.obstacle_pose(cell.name, o.id) for o in sim.dynamic}
    play_obstacles = bool(pose_keys) and not args.no_obstacles
    pose_period = int(1e9 / args.obstacle_hz)

    # Listen only once everything else is up: a client connecting earlier would wait unanswered
    # and could time out (a gateway reconnecting to a restarted controller does exactly that).
    try:
        host, port = server.listen(args.host, args.port)
    except OSError as exc:
        print(f"error: sim cannot listen on {args.host}:{args.port}: {exc.strerror or exc}", file=sys.stderr, flush=True)
        svc.close()
        return 1
    now = clock()
    sim.start_ns = sim.time_ns = now
    next_pose = now
    ticks = []  # truth of the ticks not yet published

    def publish_truth() -> None:
        if ticks:
            svc.out.put(truth_key, sim.truth(ticks), block=True)
            ticks.clear()

    def turn() -> None:
        nonlocal next_pose
        now = clock()
        n = 0
        while sim.due(now):
            sim.step()
            if args.truth:
                ticks.append(sim.truth_tick())
                if len(ticks) >= TRUTH_TICKS:
                    publish_truth()
            n += 1
            if n >= MAX_CATCH_UP:
                warn(f"sim stalled for {(now - sim.time_ns) / 1e6:.0f} ms: robots paused, ticks skipped")
                sim.resync(now)
                break
        if play_obstacles and now >= next_pose:
            for pose in sim.obstacle_poses(now):
                svc.out.put(pose_keys[pose.obstacle], pose)
            next_pose += pose_period
            if next_pose <= now:
                next_pose = now + pose_period
        wake = sim.next_tick_ns
        if play_obstacles:
            wake = min(wake, next_pose)
        timeout = min(max(wake - clock(), 0) / 1e9, 0.05)
        for key, mask in sel.select(timeout):
            key.data.on_event(key, mask)
        server.expire(time.monotonic())

    svc.ready(f"sim listening on {host}:{port}")
    def finish() -> None:
        publish_truth()  # the last ticks are judged too
        server.close()

    svc.run(turn, finish)
    return 0
