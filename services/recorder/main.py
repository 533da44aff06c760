"""`cellguard record`: one subscriber on `cellguard/<cell>/**` drained into the MCAP trace writer, on one loop."""

from __future__ import annotations

import argparse
import os
import socket
import sys
import time
from datetime import timedelta

from services.common.zenoh_io import add_zenoh_arguments

QUEUE = 65536  # samples Zenoh may hold for us: ~20 s of every two_arm topic, so a slow disk stalls instead of losing
BATCH = 2000  # samples taken per turn before the loop looks at liveliness and the flush clock
IDLE_S = 0.002  # sleep when nothing came; the queue holds what arrives meanwhile
DRAIN_S = 2.0  # at most this long spent writing what is still queued when asked to stop
RECOVERY_QUERY_S = 0.2  # how often each publisher's cache is asked for what this recorder may have missed
VIZ_HZ = 50.0  # the derived 3D view's rate: smooth to the eye, a fifth of a 250 Hz loop's work


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("cell", metavar="CELL", help="cell file (YAML); its text and file hashes are embedded in the trace")
    p.add_argument("-o", "--output", required=True, metavar="FILE.mcap", help="trace to write")
    p.add_argument("--force", action="store_true", help="overwrite FILE if it exists (default: refuse)")
    p.add_argument("--flush-interval", type=_interval, default=0.25, metavar="S",
                   help="longest a received sample stays in memory before it is in the file, i.e. what kill -9 may lose (default 0.25)")
    p.add_argument("--chunk-kib", type=_kib, default=64, metavar="KIB", help="zstd chunk size (default 64)")
    p.add_argument("--no-viz", action="store_true",
                   help="do not add the 3D view channels: cellguard/<cell>/viz/closest (foxglove.SceneUpdate of each Closest), "
                        "cellguard/<cell>/viz/bodies (the bodies' meshes, once) and cellguard/<cell>/viz/transforms "
                        "(foxglove.FrameTransforms of the joint cycles)")
    p.add_argument("--viz-hz", type=_viz_hz, default=VIZ_HZ, metavar="HZ",
                   help=f"the 3D view channels' rate per robot, at most (default {VIZ_HZ:g}; 0: every Closest and joint cycle). "
                        "Every message is recorded whatever the rate")
    add_zenoh_arguments(p)


def _interval(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {s!r}") from None
    if not 0.01 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"must be between 0.01 and 1 s, got {s}")
    return v


def _viz_hz(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected Hz, got {s!r}") from None
    if not (v == 0 or 1 <= v <= 10000):
        raise argparse.ArgumentTypeError(f"must be 0 (every cycle) or between 1 and 10000 Hz, got {s}")
    return v


def _kib(s: str) -> int:
    if not s.isdigit() or not 1 <= int(s) <= 65536:
        raise argparse.ArgumentTypeError(f"expected KiB between 1 and 65536, got {s!r}")
    return int(s)


def run(args: argparse.Namespace) -> int:
    import zenoh
    import zenoh.ext as zext

    from protocol import keys
    from services.common.cell import CellError, load_cell
    from services.common.service import Service
    from services.recorder.core import TraceWriter
    from services.recorder.provenance import make_provenance

    try:
        cell = load_cell(args.cell)
    except CellError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return 2
    out_path = args.output
    if os.path.exists(out_path) and not args.force:
        print(f"error: {out_path} exists (give --force to overwrite it)", file=sys.stderr, flush=True)
        return 2
    parent = os.path.dirname(os.path.abspath(out_path))
    if not os.path.isdir(parent):
        print(f"error: cannot write {out_path}: folder {parent} does not exist", file=sys.stderr, flush=True)
        return 2

    # Log times follow the shell's clock (wall time advancing with the monotonic clock), so they never go back.
    svc = Service("recorder", args)
    clock = svc.clock
    prov = make_provenance(cell, sys.argv, socket.gethostname(), clock())
    try:
        f = open(out_path, "wb" if args.force else "xb")
    except OSError as exc:
        svc.close()
        print(f"error: cannot write {out_path}: {exc.strerror or exc}", file=sys.stderr, flush=True)
        return 1

    viz = None if args.no_viz else (cell.policy.d_min, cell.policy.d_max)
    try:
        tw = TraceWriter(f, chunk_size=args.chunk_kib * 1024, flush_interval_ns=int(args.flush_interval * 1e9), viz=viz,
                         bodies=None if args.no_viz else cell, viz_period_ns=int(1e9 / args.viz_hz) if args.viz_hz else 0)
        tw.add_provenance(prov, clock())
        tw.add_bodies(clock())
    except OSError as exc:
        svc.close()
        print(f"error: cannot write {out_path}: {exc.strerror or exc}", file=sys.stderr, flush=True)
        return 1
    fifo = zenoh.handlers.FifoChannel
    # Every cellguard publisher numbers its samples and keeps the newest (zenoh_io.RECOVERY_SAMPLES): a sample lost on
    # the way here is asked for again and written when it comes; one no longer in that cache is counted and named.
    # Each publisher's cache is also asked every RECOVERY_QUERY_S for what is newer than the last sample in hand, so
    # a lost last sample is found too. (Recovery on the publishers' heartbeats instead stopped delivering, for good,
    # a publisher whose loss went beyond its cache, in 5 of 8 runs of the test here: zenoh 1.10.)
    sub = svc.hold(zext.declare_advanced_subscriber(svc.session, keys.everything(cell.name), fifo(QUEUE),
                                                    recovery=zext.RecoveryConfig(periodic_queries=timedelta(seconds=RECOVERY_QUERY_S))))

    def on_miss(miss) -> None:  # on a Zenoh thread: count, and say it (rate-limited) from there
        tw.lost += miss.nb
        svc.log("lost", f"recorder: {miss.nb} sample(s) of publisher {miss.source} lost beyond recovery "
                        f"({tw.lost} so far): the trace lacks them")

    svc.hold(sub.sample_miss_listener(on_miss))
    live = svc.hold(svc.session.liveliness().declare_subscriber(keys.all_alive(cell.name), fifo(1024), history=True))
    svc.alive(cell.name)
    put = zenoh.SampleKind.PUT

    def take(s) -> None:
        now = clock()
        payload = s.payload.to_bytes() if s.kind == put else b""
        problem = tw.write(str(s.key_expr), payload, now, str(s.encoding))
        if problem:
            svc.log("bad", f"recorder: recorded raw: {problem}", now)

    def drain(limit: int) -> int:
        n = 0
        while n < limit:
            s = sub.try_recv()
            if s is None:
                break
            take(s)
            n += 1
        while True:
            s = live.try_recv()
            if s is None:
                break
            tw.write_liveliness(str(s.key_expr), s.kind == put, clock())
        return n

    started = clock()
    svc.ready(f"recorder ready: {keys.everything(cell.name)} -> {out_path}")
    failure = None
    try:
        while not svc.stop.is_set():
            n = drain(BATCH)
            tw.tick(clock())
            if n == 0:
                time.sleep(IDLE_S)
        # What Zenoh already handed us is part of the run: write it before closing.
        end = time.monotonic() + DRAIN_S
        while drain(BATCH) and time.monotonic() < end:
            pass
    except OSError as exc:  # full disk, lost mount: what was flushed stays readable
        failure = exc
    finally:
        svc.undeclare()
        now = clock()
        if failure is None:
            try:
                tw.finish(now)
            except OSError as exc:
                failure = exc
        try:
            f.close()
        except OSError:
            pass
    secs = (now - started) / 1e9
    if failure is not None:
        print(f"error: writing {out_path} failed after {secs:.1f} s ({failure.strerror or failure}); "
              f"it reads back up to the last flush with services.common.trace.read_messages", file=sys.stderr, flush=True)
    else:
        print(f"recorder: {tw.summary_line()}, in {secs:.1f} s -> {out_path}", flush=True)
    svc.close()  # the file is complete: only the Zenoh teardown is left
    return 1 if failure is not None else 0
