"""`cellguard decider`: Zenoh around the pure decider core, on one try_recv loop that also runs the deadline ticks."""

from __future__ import annotations

import argparse

import msgspec

from protocol.messages import LAWS, POLICIES, POLICY_OFF
from services.common.cliargs import non_negative, positive
from services.common.zenoh_io import add_zenoh_arguments, warn
from services.decider.core import APPROACH, DEADBAND

WAKE_S = 0.002  # longest the loop waits with nothing to read: bounds the jitter of deadline HOLDs
OFF_WAKE_S = 0.2  # the same with policy off, which has no deadlines
BATCH = 64  # samples handled before the deadlines are checked again
# A resume request is acted on only while it is this fresh (by its stamp against this host's clock): a
# recorded or replayed request must not release a robot later. `cellguard resume` resends for seconds.
RESUME_MAX_AGE_S = 60.0
RESUME_AHEAD_S = 5.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("cell", metavar="CELL", help="cell file (YAML)")
    p.add_argument("--policy", choices=(*POLICIES, POLICY_OFF), help="warning zone: constant (1), adaptive (2, braking distance) or "
                   "adaptive_paper (2 as printed, reproduction only); off: no avoidance, every cycle's joints answered with "
                   "100 %% (measuring runs only); default: the cell's policy.kind")
    p.add_argument("--law", choices=LAWS, help="override law; default: the cell's policy.law")
    p.add_argument("--approach", choices=APPROACH, default="own",
                   help="approaching = own link closes the gap (default, the paper's) or the gap closes at all (relative)")
    p.add_argument("--deadband", type=non_negative, default=DEADBAND, metavar="M/S",
                   help=f"closing speeds up to this are not approaching (default {DEADBAND:g})")
    p.add_argument("--deadline", type=positive, metavar="S",
                   help="hold a robot with no Closest for this long (default: the cell's policy.deadline_s, at least 2 cycles)")
    p.add_argument("--max-age", type=non_negative, metavar="S",
                   help="hold on a Closest whose joint stamp is older than this (default: the cell's max_pose_age_s; "
                        "0 turns the check off, for a controller clock not synchronised to this host)")
    p.add_argument("--aggregate", action="store_true",
                   help="run the aggregator's step in this process: take the workers' reports, publish each Closest (for the "
                        "recorder and the views) and decide on it here, one hop and one process fewer per cycle (no separate "
                        "aggregator may then serve the cell)")
    add_zenoh_arguments(p)


def run(args: argparse.Namespace) -> int:
    from protocol import keys
    from protocol.errors import ProtocolError
    from protocol.messages import CellJoints, Closest, decode
    from services.common.cell import CellError, load_cell
    from protocol.messages import Resume
    from services.common.cycles import AheadGuard
    from services.common.service import Service
    from services.common.zenoh_io import instance_id
    from services.decider.core import Decider

    try:
        cell = load_cell(args.cell)
    except CellError as exc:
        warn(f"error: {exc}")
        return 2
    try:
        core = Decider(cell, args.policy, args.law, approach=args.approach, deadband=args.deadband,
                       deadline_s=args.deadline, max_age_s=args.max_age)
    except ValueError as exc:
        warn(f"error: {exc}")
        return 2

    svc = Service("decider", args)
    clock = svc.clock
    svc.alive(cell.name)
    override_keys = {r: keys.override(cell.name, r) for r in core.robots}
    svc.out.declare(override_keys.values())
    core.start_ns = clock()
    # A Closest older than the newest one taken, or further ahead than the gateway can have counted, never
    # reaches the step: decided on, it would move the robot's override by data of another time.
    ahead = AheadGuard(cell.rate_hz)
    reject = svc.refuse
    me = instance_id()  # named in every Override: the gateway follows one decider and holds on two

    def publish(overrides) -> None:
        for ov in overrides:
            svc.out.put(override_keys[ov.robot], msgspec.structs.replace(ov, decider=me))

    def decoded(sample, cls):
        """(key, parsed key, now, message) of a sample of ``cls`` for this cell; None when refused (malformed, another cell).
        The robot's deadline keeps running on a refusal: bad data ends in HOLD "deadline", never in a speed-up."""
        key = str(sample.key_expr)
        now = clock()
        try:
            k = keys.parse(key)
            msg = decode(sample.payload.to_bytes(), cls)
        except ProtocolError as exc:
            reject("malformed", key, str(exc), now)
            return None
        if msg.cell != cell.name:
            reject("cell", key, f"{cls.__name__} for cell {msg.cell!r}; this decider serves {cell.name!r}", now)
            return None
        return key, k, now, msg

    def on_closest(sample) -> None:
        if (got := decoded(sample, Closest)) is None:
            return
        key, k, now, msg = got
        if msg.robot != k.robot or msg.robot not in override_keys:
            reject("robot", key, f"Closest for robot {msg.robot!r} on the key of {k.robot!r} (cell robots: {', '.join(core.robots)})", now)
        else:
            decide(key, msg, now)

    def decide(key, msg, now) -> None:
        if msg.cycle < (ahead.newest(msg.robot) or 0):
            reject("old", key, f"Closest of {msg.robot} for cycle {msg.cycle} after cycle {ahead.newest(msg.robot)}", now)
        elif (why := ahead.check({msg.robot: msg.cycle}, now)) is not None:
            reject("future", key, why, now)
        else:
            publish(core.on_closest(msg, now))

    def on_resume(sample) -> None:
        key = str(sample.key_expr)
        now = clock()
        try:
            robot = keys.parse(key).robot
            msg = decode(sample.payload.to_bytes(), Resume)
        except ProtocolError as exc:
            reject("resume", key, str(exc), now)
            return
        if msg.cell != cell.name or msg.robot != robot or robot not in override_keys:
            reject("resume", key, f"resume for {msg.cell}/{msg.robot} on {key!r}", now)
            return
        age = (now - msg.stamp_ns) / 1e9
        if not -RESUME_AHEAD_S <= age <= RESUME_MAX_AGE_S:
            reject("resume", key, f"resume of {robot} from {msg.source} stamped {age:.3g} s ago (acted on within {RESUME_MAX_AGE_S:g} s)", now)
            return
        res = core.on_resume(msg, now)
        if res:
            ov = res[0]
            state = "released" if not ov.hold else f"still held ({ov.reason}, distance {ov.distance:.3f} m)"
            print(f"decider: resume of {robot} from {msg.source}: {state}", flush=True)
        publish(res)

    def on_joints(sample) -> None:
        if (got := decoded(sample, CellJoints)) is None:
            return
        key, _, now, msg = got
        for js in msg.robots:  # each robot's joints answered, or refused, on its own
            if js.robot not in override_keys:
                reject("robot", key, f"JointState for robot {js.robot!r} (cell robots: {', '.join(core.robots)})", now)
            else:
                publish(core.on_joints(js, now))

    off = core.policy == POLICY_OFF
    agg = None
    if args.aggregate:
        from services.aggregator.core import Aggregator
        from services.aggregator.main import default_deadline_s, subscribe_reports

        agg = Aggregator(cell, int(default_deadline_s(cell) * 1e9))
        closest_keys = {r: keys.closest(cell.name, r) for r in core.robots}
        svc.out.declare(closest_keys.values())

        def aggregated(closests) -> None:
            for c in closests:
                if not off:  # the override first: the gateway waits for it, the recorder and the views do not
                    decide(closest_keys[c.robot], c, clock())
                svc.out.put(closest_keys[c.robot], c)

        subscribe_reports(svc, agg, aggregated, clock)
        svc.alive(cell.name, service="aggregator")  # this process is the cell's aggregator too
    if off:
        svc.subscribe(keys.joints(cell.name), on_joints)
    else:
        if agg is None:
            svc.subscribe(keys.all_closest(cell.name), on_closest)
        svc.subscribe(keys.all_resume(cell.name), on_resume)
    wake = OFF_WAKE_S if off and agg is None else WAKE_S

    def turn() -> None:
        # Wake on each sample (no polling delay), and at least every WAKE_S for the deadlines.
        svc.take(wake, BATCH)
        if agg is not None:
            aggregated(agg.tick(clock()))  # the cycles whose reports came too late, published incomplete
        publish(core.tick(clock()))

    if agg is not None:
        svc.warn(f"decider: aggregating the workers' reports here, deadline {agg.deadline_ns / 1e6:.1f} ms")
    if off:
        svc.ready(f"decider ready: cell {cell.name}, policy off (no avoidance), robots {', '.join(core.robots)}")
    else:
        svc.ready(f"decider ready: cell {cell.name}, policy {core.policy}, law {core.law}, approach {core.approach}, "
                  f"deadline {core.deadline_s:g} s, robots {', '.join(core.robots)}")
    svc.run(turn, lambda: svc.warn(svc.refusals.summary()))
    return 0

