"""`cellguard resume CELL ROBOT`: ask the decider to release a robot's HOLD; exit 0 when released, 1 when still held."""

from __future__ import annotations

import argparse
import time

from services.common.cliargs import positive
from services.common.zenoh_io import add_zenoh_arguments, warn

RESEND_S = 0.25  # the request is resent (same stamp: the decider acts once) until released or timed out
FIRST_OVERRIDE_S = 2.0  # how long to wait for the robot's current override before asking


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("cell", metavar="CELL", help="cell file (YAML)")
    p.add_argument("robot", metavar="ROBOT", help="robot id in the cell")
    p.add_argument("--timeout", type=positive, default=3.0, metavar="S",
                   help="how long to wait for the robot's override to show the release (default 3)")
    p.add_argument("--source", metavar="NAME", help="who asks, recorded with the request (default cellguard-resume@<host>-<pid>)")
    add_zenoh_arguments(p)


def _describe(ov) -> str:
    return f"override {ov.value:.2f}, reason {ov.reason}, distance {ov.distance:.3f} m (d_min {ov.d_min:.3f} m), cycle {ov.cycle}"


def run(args: argparse.Namespace) -> int:
    import zenoh

    from protocol import keys
    from protocol.errors import ProtocolError
    from protocol.messages import Override, decode
    from services.common.cell import CellError, load_cell
    from services.common.zenoh_io import Outbox, instance_id, open_session
    from protocol.messages import Resume

    try:
        cell = load_cell(args.cell)
    except CellError as exc:
        warn(f"error: {exc}")
        return 2
    if args.robot not in {r.id for r in cell.robots}:
        warn(f"error: cell {cell.name!r} has no robot {args.robot!r} (robots: {', '.join(r.id for r in cell.robots)})")
        return 2
    robot = args.robot
    session = open_session(args)
    out = Outbox(session)
    sub = session.declare_subscriber(keys.override(cell.name, robot), zenoh.handlers.FifoChannel(1024))
    try:
        if not _decider_alive(session, keys, cell.name):
            warn(f"error: no decider is running for cell {cell.name} (no {keys.prefix(cell.name)}/alive/decider/* token)")
            return 1

        def next_override(until: float):
            while time.monotonic() < until:
                sample = sub.try_recv()
                if sample is None:
                    time.sleep(0.005)
                    continue
                try:
                    return decode(sample.payload.to_bytes(), Override)
                except ProtocolError:
                    continue
            return None

        end = time.monotonic() + args.timeout
        current = next_override(min(end, time.monotonic() + FIRST_OVERRIDE_S))
        if current is None:
            warn(f"{robot}: no override from the decider within {FIRST_OVERRIDE_S:g} s (is the cell's pipeline running?)")
            return 1
        if not current.hold:
            print(f"{robot} is not held: {_describe(current)}", flush=True)
            return 0
        req = Resume(cell=cell.name, robot=robot, stamp_ns=time.time_ns(), source=args.source or f"cellguard-resume@{instance_id()}")
        key = keys.resume(cell.name, robot)
        last, sent_at = current, 0.0
        while time.monotonic() < end:
            if time.monotonic() - sent_at >= RESEND_S:
                out.put(key, req)
                sent_at = time.monotonic()
            ov = next_override(min(end, sent_at + RESEND_S))
            if ov is None:
                continue
            last = ov
            if not ov.hold:
                print(f"{robot} released: {_describe(ov)}", flush=True)
                return 0
        warn(f"{robot} still held after {args.timeout:g} s: {_describe(last)}")
        return 1
    finally:
        try:
            sub.undeclare()
        except Exception:
            pass
        out.close()
        session.close()


def _decider_alive(session, keys, cell: str, within: float = 2.0) -> bool:
    """Whether a decider's liveliness token is visible (asked again while a fresh session learns the routes)."""
    end = time.monotonic() + within
    while True:
        try:
            for reply in session.liveliness().get(keys.all_alive(cell), timeout=0.5):
                ok = getattr(reply, "ok", None)
                if ok is None:
                    continue
                try:
                    if keys.parse(str(ok.key_expr)).service == "decider":
                        return True
                except Exception:
                    continue
        except Exception:
            return True  # cannot tell: ask anyway, the override stream decides
        if time.monotonic() >= end:
            return False
        time.sleep(0.1)
