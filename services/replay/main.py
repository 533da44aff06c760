"""`cellguard replay`: a recorded trace back onto Zenoh (same keys, payloads, encodings, timing), on one loop."""

from __future__ import annotations

import argparse
import time

from services.common.cliargs import non_negative
from services.common.zenoh_io import add_zenoh_arguments, warn

SLEEP_MAX_S = 0.05  # longest single sleep, so a stop signal is seen promptly
LINGER_S = 0.2  # after the last put, before closing: lets the transport deliver what it still queues


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE.mcap", help="trace written by `cellguard record` (a cut one too)")
    p.add_argument("--speed", type=non_negative, default=1.0, metavar="X",
                   help="time scale: 2 = twice as fast, 0 = as fast as possible (default 1)")
    p.add_argument("--only", action="append", default=[], metavar="KEYEXPR",
                   help="republish only topics matching this Zenoh key expression (repeatable), e.g. 'cellguard/two_arm/robot/*/closest'")
    p.add_argument("--replace", default="", metavar="SERVICES",
                   help="comma-separated services whose outputs are left out so live ones recompute them: "
                        "gateway (joints, commands), worker (distances), aggregator (closest), decider (overrides), sim (truth, obstacle poses)")
    p.add_argument("--wait", type=_seconds, default=1.0, metavar="S",
                   help="wait up to S for a subscriber to match before starting, so the first messages are not lost (default 1)")
    p.add_argument("--check", action="store_true",
                   help="offline, no Zenoh: re-run the workers', aggregator's and decider's steps on the recorded inputs and "
                        "compare with the recorded outputs; exit 1 naming the key and cycle of the first difference")
    add_zenoh_arguments(p)


def _seconds(s: str) -> float:
    v = non_negative(s)
    if v > 60:
        raise argparse.ArgumentTypeError(f"at most 60 s, got {s}")
    return v


def _parsed(topic: str):
    from protocol import keys
    from protocol.errors import ProtocolError

    try:
        return keys.parse(topic)
    except ProtocolError:
        return None


def run(args: argparse.Namespace) -> int:
    if args.check:
        from services.common.cell import CellError
        from services.common.trace import TraceError
        from services.replay.check import Mismatch, check

        try:
            result = check(args.file)
        except Mismatch as exc:
            warn(f"replay --check: difference on {exc.key} at cycle {exc.cycle}: {exc.what}")
            return 1
        except (CellError, TraceError, OSError) as exc:
            warn(f"error: {exc}")
            return 2
        print(result.line(), flush=True)
        return 0

    import os

    import zenoh

    from services.common.service import Service
    from services.common.trace import TraceError, read_channels, read_messages
    from services.replay.core import Pacer, Selection, Tally, channel_encoding, channel_kind, parse_replace

    if not os.path.isfile(args.file):
        warn(f"error: {args.file}: no such file")
        return 2
    try:
        drop = parse_replace(args.replace)
    except ValueError as exc:
        warn(f"error: --replace: {exc}")
        return 2
    try:
        sel = Selection(args.only, drop)
    except Exception as exc:  # zenoh says what is wrong with the expression
        warn(f"error: --only: invalid key expression ({exc})")
        return 2
    try:
        channels = read_channels(args.file)
    except TraceError as exc:
        warn(f"error: {args.file}: {exc}")
        return 2

    svc = Service("replay", args)
    stop = svc.stop
    for c in sorted({k.cell for k in map(_parsed, (c.topic for c in channels.values())) if k is not None}):
        svc.alive(c)
    # BLOCK: a replay at speed 0 outruns the transport; waiting beats dropping recorded data.
    block = zenoh.CongestionControl.BLOCK
    pubs = {}

    def publisher(ch):
        enc = channel_encoding(ch.message_encoding, ch.metadata)
        pubs[ch.topic] = svc.hold(svc.session.declare_publisher(ch.topic, encoding=zenoh.Encoding(enc), congestion_control=block))
        return pubs[ch.topic]

    for ch in channels.values():
        if ch.topic not in pubs and sel.keep(ch.topic, channel_kind(ch.topic, ch.metadata)):
            publisher(ch)

    if pubs and args.wait > 0:
        end = time.monotonic() + args.wait
        while not stop.is_set() and time.monotonic() < end and not any(p.matching_status.matching for p in pubs.values()):
            time.sleep(0.01)

    pacer = Pacer(args.speed)
    tally = Tally()
    started = time.monotonic()
    try:
        for _schema, ch, msg in read_messages(args.file):
            if stop.is_set():
                break
            pub = pubs.get(ch.topic)
            if pub is None:
                if not sel.keep(ch.topic, channel_kind(ch.topic, ch.metadata)):
                    tally.add(msg.log_time, False)
                    continue
                pub = publisher(ch)  # a channel the pre-scan did not list (a file still being written)
            due = pacer.due_ns(msg.log_time, time.monotonic_ns())
            while not stop.is_set():
                wait = (due - time.monotonic_ns()) / 1e9
                if wait <= 0:
                    break
                time.sleep(min(wait, SLEEP_MAX_S))
            if stop.is_set():
                break
            pub.put(msg.data)
            tally.add(msg.log_time, True)
    except TraceError as exc:
        warn(f"error: {args.file}: {exc}")
        return 2
    finally:
        if tally.sent:
            time.sleep(LINGER_S)
        svc.close()
    how = " (stopped)" if stop.is_set() else ""
    print(f"replay: {tally.sent} messages in {time.monotonic() - started:.2f} s, recorded span {tally.span_s:.2f} s, "
          f"{tally.left_out} left out{how}", flush=True)
    return 0
