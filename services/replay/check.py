"""`cellguard replay TRACE --check`: re-run the workers', aggregator's and decider's steps on a trace's inputs, offline.

Each recorded output is recomputed from the recorded inputs it was made from, by the same step
code the services run: a DistanceReport from the joint states (and obstacle poses) it names,
a Closest from its cycle's reports and joints, an Override from its Closest (or the deadline
tick, or the resume request) at the decider time it carries. Overrides must be bit-identical,
distances equal to 1e-9 m. The cell comes from the trace itself.

A report whose query ran out of its time budget (``exact`` false; for the own pair, ``self_pair.exact``)
holds proven lower bounds that depend on how far the search got in the time it had, which no replay
reproduces: it is taken as given (the aggregator and decider checks use it as recorded) and checked as
a bound, the exact value recomputed without a budget being no smaller than each recorded distance
(overall and per link, or the own pair's). An exact own pair is recomputed the same.

The one thing of the decider's past a trace may lack is its start-up: a decider holds each robot it has not heard
from one deadline after it starts, and a recorder that joined a moment later has not got that HOLD. A robot's first
recorded decision on a Closest that a decider which never held it does not reproduce is made again from the state
that HOLD leaves; when that reproduces it, the robot is named in the result line as held before the recording began.

A trace whose recorder lost samples beyond recovery (``lost`` in its summary) lacks them: the check says so beside
its result, and beside a difference, which may be one of them missing.

A record on a message key that does not decode is input to no step and output of none that could be
compared: the check counts such records and fails on them (Undecodable) after checking the rest.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

import msgspec

from protocol import keys
from protocol.errors import ProtocolError
from protocol.messages import POLICY_OFF, TYPE_OF_KIND, Closest, DistanceReport, Override, encode, decode
from services.common.trace import META_SUMMARY, TraceError, read_info, read_messages, trace_cell

DIST_TOL = 1e-9
FLOAT_TOL = 1e-9


class Mismatch(Exception):
    def __init__(self, key: str, cycle: int, what: str):
        super().__init__(f"{key} cycle {cycle}: {what}")
        self.key, self.cycle, self.what = key, cycle, what


@dataclass
class CheckResult:
    reports: int = 0
    closest: int = 0
    overrides: int = 0
    bounds: int = 0  # inexact reports: recomputed exact values >= the recorded bounds
    skipped: dict = field(default_factory=lambda: defaultdict(int))  # outputs whose inputs the trace lacks
    undecodable: dict = field(default_factory=lambda: defaultdict(int))  # records on message keys that do not decode, per kind
    first_undecodable: str = ""  # where the first of them is, and why
    held_before_trace: list = field(default_factory=list)  # robots held for the deadline at start-up before the recording began
    lost: int = 0  # samples the recorder lost beyond recovery, by the trace's summary

    def line(self) -> str:
        s = f"replay --check: {self.reports} distance reports, {self.closest} closest, {self.overrides} overrides recomputed and equal"
        if self.bounds:
            s += f" ({self.bounds} reports ended on a bound when their budget ran out: each recorded bound <= the exact value recomputed)"
        if self.held_before_trace:
            s += (f" ({', '.join(sorted(self.held_before_trace))}: held for the start-up deadline before the recording began, "
                  "as the first recorded decision shows)")
        if self.skipped:
            s += " (not checkable, inputs not in the trace: " + ", ".join(f"{n} {k}" for k, n in sorted(self.skipped.items())) + ")"
        if self.lost:
            s += f" ({lost_note(self.lost)})"
        return s


def lost_note(n: int) -> str:
    return f"the recorder lost {n} sample(s) beyond recovery: the trace lacks them"


def _lost(info) -> int:
    """What the trace's summary says its recorder lost (0 for a trace cut short, or from before it was counted)."""
    try:
        return int(info.metadata.get(META_SUMMARY, {}).get("lost", 0))
    except ValueError:
        return 0


class Undecodable(TraceError):
    """Records on message keys of the trace do not decode: the check cannot vouch for them, so it does not pass.

    Everything else was checked and found equal (``result`` has the counts of both).
    """

    def __init__(self, result: CheckResult):
        n = sum(result.undecodable.values())
        kinds = ", ".join(f"{c} {k}" for k, c in sorted(result.undecodable.items()))
        super().__init__(f"replay --check: undecodable records on message keys: {n} ({kinds}), the first {result.first_undecodable}; "
                         f"the check cannot vouch for them. Of the rest: {result.line().partition(': ')[2]}")
        self.result = result


def _load(path: str, res: CheckResult | None = None):
    """The trace's messages on cellguard message keys, decoded, as (log time, key, topic, message) in log-time order.

    A record on such a key that does not decode is counted in ``res.undecodable`` (when given), never dropped silently.
    """
    out = []
    for _schema, ch, m in read_messages(path):
        try:
            k = keys.parse(ch.topic)
        except ProtocolError:
            continue
        cls = TYPE_OF_KIND.get(k.kind)
        if cls is None:
            continue
        try:
            out.append((m.log_time, k, ch.topic, decode(m.data, cls)))
        except ProtocolError as exc:
            if res is not None:
                if not res.undecodable:
                    res.first_undecodable = f"on {ch.topic} at log time {m.log_time}: {exc}"
                res.undecodable[k.kind] += 1
    out.sort(key=lambda x: x[0])
    return out


def check(path: str) -> CheckResult:
    """Raise Mismatch at the first difference, else Undecodable when records on message keys do not decode;
    return the counts otherwise."""
    info = read_info(path)  # once: the cell and what the recorder lost
    cell = trace_cell(path, info)
    res = CheckResult()
    msgs = _load(path, res)
    try:
        _check_workers(cell, msgs, res)
        _check_aggregator(cell, msgs, res)
        _check_decider(cell, msgs, res)
    except Mismatch as exc:
        lost = _lost(info)
        if lost:
            raise Mismatch(exc.key, exc.cycle, f"{exc.what} ({lost_note(lost)}; a difference may be one of them missing)") from None
        raise
    res.lost = _lost(info)
    if res.undecodable:
        raise Undecodable(res)
    return res


# ----------------------------------------------------------------------------- workers


def _check_workers(cell, msgs, res: CheckResult) -> None:
    from services.common.engine import Scene
    from services.worker.core import Worker

    joints = {(js.robot, js.cycle): js for _, k, _, m in msgs if k.kind == "joints" for js in m.robots}
    poses = {(m.obstacle, m.stamp_ns): m for _, k, _, m in msgs if k.kind == "obstacle_pose"}
    scene = Scene(cell)
    workers = {}
    for _, k, topic, rep in msgs:
        if k.kind != "distance":
            continue
        w = workers.get((rep.robot, rep.shard))
        if w is None:
            w = workers[(rep.robot, rep.shard)] = Worker(cell, rep.robot, keys.parse_shard_name(rep.shard), scene=scene)
        js = {r: joints.get((r, c)) for r, c in rep.inputs.items()}
        ps = {o: poses.get((o, st)) for o, st in rep.poses.items()}
        if rep.robot not in js or any(v is None for v in js.values()) or any(v is None for v in ps.values()):
            res.skipped["distance reports"] += 1
            continue
        w.restore(rep, js, ps)
        got = w.compute()
        if rep.exact:
            _same_report(topic, rep, got)
        else:
            _bound_report(topic, rep, got)
        _self_pair_report(topic, rep, got)
        res.bounds += not rep.all_exact
        res.reports += 1


def _same_report(topic: str, want: DistanceReport, got: DistanceReport) -> None:
    if got is None:
        raise Mismatch(topic, want.cycle, "recorded a report, recomputed none")
    if abs(got.distance - want.distance) > DIST_TOL:
        raise Mismatch(topic, want.cycle, f"distance recorded {want.distance!r}, recomputed {got.distance!r}")
    if (got.link, got.other, got.unknown, got.inputs, got.poses, got.skipped) != (want.link, want.other, want.unknown, want.inputs, want.poses, want.skipped):
        raise Mismatch(topic, want.cycle, f"recorded {want.link} -> {want.other} (unknown {want.unknown}), "
                                          f"recomputed {got.link} -> {got.other} (unknown {got.unknown})")
    if set(got.links) != set(want.links):
        raise Mismatch(topic, want.cycle, f"links recorded {sorted(want.links)}, recomputed {sorted(got.links)}")
    for ln, v in want.links.items():
        if abs(got.links[ln].distance - v.distance) > DIST_TOL:
            raise Mismatch(topic, want.cycle, f"link {ln} distance recorded {v.distance!r}, recomputed {got.links[ln].distance!r}")
    for a, b in ((want.point, got.point), (want.other_point, got.other_point)):
        if any(abs(x - y) > DIST_TOL for x, y in zip(a, b)):
            raise Mismatch(topic, want.cycle, f"witness point recorded {a}, recomputed {b}")
    for a, b in ((want.point_velocity, got.point_velocity), (want.other_velocity, got.other_velocity)):
        if any(abs(x - y) > FLOAT_TOL * max(1.0, abs(x)) for x, y in zip(a, b)):
            raise Mismatch(topic, want.cycle, f"witness velocity recorded {a}, recomputed {b}")


def _bound_report(topic: str, want: DistanceReport, got: DistanceReport) -> None:
    """A recorded inexact report against the exact one recomputed: the same inputs, every bound at most the exact value."""
    if got is None:
        raise Mismatch(topic, want.cycle, "recorded a report, recomputed none")
    if (got.unknown, got.inputs, got.poses, got.skipped) != (want.unknown, want.inputs, want.poses, want.skipped):
        raise Mismatch(topic, want.cycle, f"inputs recorded {want.inputs} (unknown {want.unknown}), recomputed {got.inputs} (unknown {got.unknown})")
    if got.distance < want.distance - DIST_TOL:
        raise Mismatch(topic, want.cycle, f"bound recorded {want.distance!r} above the exact distance {got.distance!r}")
    if want.distance + want.gap < got.distance - DIST_TOL:
        raise Mismatch(topic, want.cycle, f"exact distance {got.distance!r} beyond the recorded bound {want.distance!r} + gap {want.gap!r}")
    if set(got.links) != set(want.links):
        raise Mismatch(topic, want.cycle, f"links recorded {sorted(want.links)}, recomputed {sorted(got.links)}")
    for ln, v in want.links.items():
        if got.links[ln].distance < v.distance - DIST_TOL:
            raise Mismatch(topic, want.cycle, f"link {ln} bound recorded {v.distance!r} above the exact {got.links[ln].distance!r}")


def _self_pair_report(topic: str, want: DistanceReport, got: DistanceReport) -> None:
    """The own pair: an exact one recomputed the same, a bound (its search cut by the budget) at most the exact value."""
    w, g = want.self_pair, got.self_pair
    if w is None or not w.exact:
        # none within the self horizon, or a bound: the exact pair is at or above it (or beyond the horizon)
        if w is not None and g is not None and g.distance < w.distance - DIST_TOL:
            raise Mismatch(topic, want.cycle, f"self pair bound recorded {w.distance!r} above the exact {g.distance!r}")
        return
    # (in contact several pairs may be at 0: any of them is the closest)
    if g is None or abs(g.distance - w.distance) > DIST_TOL or (w.distance > DIST_TOL and (g.link, g.other) != (w.link, w.other)):
        raise Mismatch(topic, want.cycle, f"self pair recorded {w.link} -> {w.other} at {w.distance!r}, recomputed "
                                          + ("none" if g is None else f"{g.link} -> {g.other} at {g.distance!r}"))


# ----------------------------------------------------------------------------- aggregator


def _check_aggregator(cell, msgs, res: CheckResult) -> None:
    from services.aggregator.core import Aggregator

    agg = Aggregator(cell, deadline_ns=1)
    reports = defaultdict(list)
    for t, k, _, m in msgs:
        if k.kind == "distance":
            reports[(m.robot, m.cycle)].append((t, m))
    before: dict[str, Closest] = {}  # per robot the last complete Closest recorded, checked or not
    for t, k, topic, m in msgs:
        if k.kind != "closest":
            continue
        if not m.complete:
            # Which shards had come in when the deadline struck depends on arrival order at the
            # aggregator, which no other subscriber sees; what must hold is that it said "incomplete"
            # with distance 0, so that the decider held.
            if m.distance != 0.0 or not m.missing:
                raise Mismatch(topic, m.cycle, f"incomplete Closest with distance {m.distance} and missing {m.missing}")
            res.skipped["incomplete closest (arrival-order dependent, checked: distance 0)"] += 1
            continue
        # Acceleration and jerk are differences to the robot's previous complete Closest: start each cycle
        # from the recorded one, so a cycle the trace cannot reproduce (its reports were not recorded) does
        # not change what the next one is compared with.
        prev = before.get(m.robot)
        before[m.robot] = m
        if prev is None:
            m = msgspec.structs.replace(m, link_accel=0.0, link_jerk=0.0)  # the first: nothing to difference with
            res.skipped["first closest of a robot (acceleration and jerk need the one before)"] += 1
        agg.restore(m.robot, prev)
        reps = [rep for _, rep in reports.get((m.robot, m.cycle), [])]
        if not reps:
            res.skipped["closest"] += 1
            continue
        out = []
        for rep in reps:
            got, _ = agg.on_report(rep, t)
            out += got
        mine = [c for c in out if c.robot == m.robot and c.cycle == m.cycle]
        if not mine:
            raise Mismatch(topic, m.cycle, "recorded a Closest, the aggregator step published none from the same reports")
        _same_closest(topic, m, mine[-1])
        res.closest += 1


def _same_closest(topic: str, want: Closest, got: Closest) -> None:
    for f in want.__struct_fields__:
        if f == "stamp_ns" and not want.complete:
            continue
        a, b = getattr(want, f), getattr(got, f)
        if isinstance(a, float):
            ok = abs(a - b) <= FLOAT_TOL * max(1.0, abs(a))
        elif isinstance(a, tuple) and a and isinstance(a[0], float):
            ok = all(abs(x - y) <= FLOAT_TOL * max(1.0, abs(x)) for x, y in zip(a, b))
        else:
            ok = a == b
        if not ok:
            raise Mismatch(topic, want.cycle, f"{f} recorded {a!r}, recomputed {b!r}")


# ----------------------------------------------------------------------------- decider


def _check_decider(cell, msgs, res: CheckResult) -> None:
    from services.decider.core import TICK_REASONS, Decider

    overrides = [(t, topic, m) for t, k, topic, m in msgs if k.kind == "override"]
    decided = [(t, topic, m) for t, topic, m in overrides if m.policy != POLICY_OFF]
    if not decided:
        return
    first = decided[0][2]
    dec = Decider(cell, first.policy, first.law, start_ns=None)
    dec.restore(m for _, _, m in decided)
    # Each Override names the cycle of its Closest and carries the decider time it was made at:
    # replay in decider time, not in the order some subscriber happened to receive things.
    closest: dict[tuple[str, int], Closest] = {(m.robot, m.cycle): m for _, k, _, m in msgs if k.kind == "closest"}
    resumes = sorted((m for _, k, _, m in msgs if k.kind == "resume"), key=lambda r: r.stamp_ns)
    pending_tick: dict[int, list[Override]] = {}
    decided_on: set[str] = set()  # robots whose first recorded decision on a Closest has been made again
    for _, topic, m in sorted(decided, key=lambda x: x[2].stamp_ns):
        if m.policy == POLICY_OFF:
            continue
        now = m.stamp_ns
        if m.reason in TICK_REASONS:
            out = pending_tick.pop(now, None)
            if out is None:
                out = dec.tick(now)
                pending_tick[now] = out
            got = [o for o in out if o.robot == m.robot]
            out[:] = [o for o in out if o.robot != m.robot]
            if not out:
                pending_tick.pop(now, None)
        elif m.reason == "command":
            req = next((r for r in reversed(resumes) if r.robot == m.robot and r.stamp_ns <= now), None)
            if req is None:
                res.skipped["overrides"] += 1
                continue
            got = dec.on_resume(req, now) or dec.resume(m.robot, now)
        else:
            c = closest.get((m.robot, m.cycle))
            if c is None:
                res.skipped["overrides"] += 1
                continue
            fresh = m.robot not in decided_on and not dec.state(m.robot).hold
            decided_on.add(m.robot)
            snap = dec.snapshot(m.robot) if fresh else None
            got = dec.on_closest(c, now)
            if fresh and got and _differs(got[0], m):
                # The robot's first decision on a Closest, not reproduced from a decider that never held it: the
                # recording may have begun just after the start-up deadline HOLD (the one decision made before any
                # input). Reproduced from that state, it counts as such; otherwise the difference stands.
                dec.rewind(snap)
                dec.held_before_start(m.robot)
                again = dec.on_closest(c, now)
                if again and not _differs(again[0], m):
                    got = again
                    res.held_before_trace.append(m.robot)
                # else: the fresh decision's difference is reported below (the check ends there, whatever the state)
        if not got:
            raise Mismatch(topic, m.cycle, f"recorded an Override ({m.reason}), the decider step made none")
        got[0] = msgspec.structs.replace(got[0], decider=m.decider)  # which process made it is no part of the decision
        if _differs(got[0], m):
            diff = [f for f in m.__struct_fields__ if getattr(m, f) != getattr(got[0], f)]
            raise Mismatch(topic, m.cycle, "override differs in " + ", ".join(
                f"{f} (recorded {getattr(m, f)!r}, recomputed {getattr(got[0], f)!r})" for f in diff))
        res.overrides += 1


def _differs(got: Override, want: Override) -> bool:
    """Whether a recomputed Override is not bit-identical to the recorded one (the deciding process aside)."""
    return encode(msgspec.structs.replace(got, decider=want.decider)) != encode(want)
