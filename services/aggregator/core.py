"""The aggregator's pure step: shards in, one Closest per robot and cycle out (complete, or incomplete at the deadline).

It hears only the workers' reports: each carries the velocities of its witness points (the
worker has the joints it measured with), and the joint cycles it used (``inputs``), from which
the aggregator learns that a cycle of every robot exists even when none of that robot's shards
report it.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field

import msgspec

from protocol.keys import shard_name
from protocol.messages import Closest, DistanceReport, SelfPair
from services.common.cell import Cell
from services.common.cycles import AheadGuard

ZERO = (0.0, 0.0, 0.0)


@dataclass
class _Cycle:
    first_ns: int  # when this cycle was first heard of (a report of it, or another robot's report that used it)
    reports: dict[str, DistanceReport] = field(default_factory=dict)


@dataclass
class _Robot:
    shards: tuple[str, ...]
    pending: "OrderedDict[int, _Cycle]" = field(default_factory=OrderedDict)
    last_cycle: int = -1  # newest cycle published
    heard_ns: int | None = None  # when a cycle of this robot was last heard of (None: never)
    last_stamp_ns: int | None = None
    last_speed: float | None = None
    last_accel: float = 0.0
    last_normal: tuple[float, float, float] | None = None


class Aggregator:
    """Waits for every shard of a robot's cycle up to ``deadline_ns`` after it was first heard of.

    A robot that was heard of once and then nothing for a whole deadline (every worker of a
    one-robot cell gone) gets an incomplete Closest for the next cycle, once per deadline (and
    never sooner than two cycles of the cell rate, so that a short deadline cannot get ahead
    of the real cycles and make their reports look superseded).
    """

    def __init__(self, cell: Cell, deadline_ns: int):
        self.cell = cell
        self.deadline_ns = int(deadline_ns)
        self.silence_ns = max(self.deadline_ns, int(2e9 / cell.rate_hz))
        self.robots = {}
        for r in cell.robots:
            n = cell.shards(r.id).count
            self.robots[r.id] = _Robot(tuple(shard_name(k, n) for k in range(n)))
        self.rejected = 0
        self.refused: dict[str, int] = {}  # kind -> count (cell, robot, shard, old, future)
        self.last_refusal = ""  # kind of the newest refusal
        self._ahead = AheadGuard(cell.rate_hz)

    # inputs -----------------------------------------------------------------------------
    def on_report(self, msg: DistanceReport, now_ns: int) -> tuple[list[Closest], str | None]:
        """Take a shard's report; returns the Closest it completes (if any) and why it was refused (if it was)."""
        r = self.robots.get(msg.robot)
        if msg.cell != self.cell.name or r is None:
            return [], self._refuse(f"report for unknown cell/robot {msg.cell}/{msg.robot}", "cell" if msg.cell != self.cell.name else "robot")
        if msg.shard not in r.shards:
            return [], self._refuse(f"report from unknown shard {msg.robot}/{msg.shard} (expected {', '.join(r.shards)})", "shard")
        if msg.cycle <= r.last_cycle:
            # late (its cycle went out incomplete at the deadline) or a repeat: nothing more to publish
            return [], self._refuse(f"report of {msg.robot}/{msg.shard} for cycle {msg.cycle}, cycle {r.last_cycle} already published", "old")
        # One report far ahead must not supersede every real cycle after it (nor make another robot's).
        why = self._ahead.check({rid: c for rid, c in msg.inputs.items() if rid in self.robots} | {msg.robot: msg.cycle}, now_ns)
        if why:
            return [], self._refuse(f"report of {msg.robot}/{msg.shard}: {why}", "future")
        # the other robots' cycles this worker measured against exist: wait for their shards too
        for rid, cycle in msg.inputs.items():
            if rid != msg.robot and rid in self.robots:
                self._heard(rid, cycle, now_ns)
        c = self._heard(msg.robot, msg.cycle, now_ns)
        if c is None:
            return [], None  # superseded: a newer cycle was already published
        c.reports[msg.shard] = msg
        if len(c.reports) == len(r.shards):
            return [self._publish(msg.robot, msg.cycle, complete=True)], None
        return [], None

    def _heard(self, rid: str, cycle: int, now_ns: int) -> _Cycle | None:
        r = self.robots[rid]
        if cycle <= r.last_cycle:
            return None
        r.heard_ns = now_ns
        c = r.pending.get(cycle)
        if c is None:
            c = r.pending[cycle] = _Cycle(now_ns)
        return c

    def tick(self, now_ns: int) -> list[Closest]:
        """Incomplete Closest for robots whose oldest waiting cycle is past the deadline, or that went silent."""
        out = []
        for rid, r in self.robots.items():
            late = [cy for cy, c in r.pending.items() if now_ns - c.first_ns >= self.deadline_ns]
            if late:
                # the newest late cycle speaks for the older ones
                out.append(self._publish(rid, max(late), complete=False))
            elif not r.pending and r.heard_ns is not None and now_ns - r.heard_ns >= self.silence_ns:
                # Nothing at all for a deadline: say so for the cycle after the last (one per deadline,
                # fewer than the cycles that passed, so a worker that comes back is never "superseded").
                r.heard_ns = now_ns
                out.append(self._publish(rid, r.last_cycle + 1, complete=False))
        return out

    def restore(self, robot: str, after: Closest | None = None) -> None:
        """Start ``robot`` afresh on its next reports, remembering the motion of ``after``, its recorded previous Closest.

        For replay, which feeds the same step one cycle's recorded reports at a time: no cycle of the robot
        waits and none counts as published, so reports of any cycle complete it anew. The stamp, speed and
        acceleration that the next Closest's acceleration and jerk are differences to become ``after``'s, and
        so does the separation direction used in contact, unless its witness points coincide. With ``after``
        None the motion memory stays as it is.

        :param robot: a robot of the cell.
        :param after: the robot's complete Closest published before the one to make again, or None.
        :raises KeyError: for a robot the cell does not have.
        """
        r = self.robots[robot]
        if after is not None:
            r.last_stamp_ns, r.last_speed, r.last_accel = after.stamp_ns, after.link_speed, after.link_accel
            n = _unit(after.point, after.other_point)  # as _publish computes it
            if n is not None:
                r.last_normal = n
        r.pending.clear()
        r.last_cycle = -1

    def _refuse(self, why: str, kind: str) -> str:
        self.rejected += 1
        self.refused[kind] = self.refused.get(kind, 0) + 1
        self.last_refusal = kind
        return why

    # output -----------------------------------------------------------------------------
    def _publish(self, rid: str, cycle: int, complete: bool) -> Closest:
        r = self.robots[rid]
        c = r.pending.get(cycle) or _Cycle(0)
        for cy in [cy for cy in r.pending if cy <= cycle]:
            del r.pending[cy]
        r.last_cycle = cycle
        missing = tuple(s for s in r.shards if s not in c.reports)
        unknown = sorted({u for rep in c.reports.values() for u in rep.unknown})
        # an exact report wins a tie: its value is then the minimum, whatever the bounds beside it
        best = min(c.reports.values(), key=lambda rep: (rep.distance, not rep.exact)) if c.reports else None
        stamp = best.stamp_ns if best is not None else 0
        if best is None or missing or unknown:
            # Incomplete: distance 0 so the decider holds; name what is missing.
            return Closest(
                cell=self.cell.name, robot=rid, cycle=cycle, stamp_ns=stamp, distance=0.0,
                link=best.link if best else "", other=best.other if best else "", point=best.point if best else ZERO,
                other_point=best.other_point if best else ZERO, point_velocity=ZERO, other_velocity=ZERO,
                approach_speed=0.0, link_speed=0.0, link_accel=0.0, link_jerk=0.0, complete=False,
                missing=missing + tuple(f"unknown:{u}" for u in unknown),
            )
        # Three-vectors in plain float arithmetic (numpy's per-call overhead was most of this step). Absurd velocities
        # overflow to inf or nan here, never raise: caught below, published as incomplete.
        vp, vq = best.point_velocity, best.other_velocity
        unit = _unit(best.point, best.other_point)
        if not best.exact:
            # A bound's points are two points fixed to the bodies, not a closest pair: no separation direction,
            # so the full relative speed counts as closing (as in contact), which never understates it.
            n = None
        elif unit is not None:
            n = r.last_normal = unit
        elif r.last_normal is not None:
            n = r.last_normal  # in contact the separation direction is last cycle's
        else:
            n = None
        approach = closing_speed(vp, vq, n)
        speed = _norm(vp)
        sp = _self_pair(c.reports.values())
        exact = all(rep.exact for rep in c.reports.values())
        # every shard's true minimum is at most its distance + gap: the robot's lies below the least of them
        bound_gap = 0.0 if exact else max(min(rep.distance + rep.gap for rep in c.reports.values()) - best.distance, 0.0)
        if not (math.isfinite(approach) and math.isfinite(speed) and (sp is None or math.isfinite(sp.approach_speed))):
            # Velocities so large that their difference or norm overflows are no robot's: held, and said so.
            return Closest(
                cell=self.cell.name, robot=rid, cycle=cycle, stamp_ns=stamp, distance=0.0, link=best.link, other=best.other,
                point=best.point, other_point=best.other_point, point_velocity=ZERO, other_velocity=ZERO, approach_speed=0.0,
                link_speed=0.0, link_accel=0.0, link_jerk=0.0, complete=False, missing=(f"invalid:{best.shard}",),
            )
        accel = jerk = 0.0
        if r.last_stamp_ns is not None and stamp > r.last_stamp_ns and r.last_speed is not None:
            dt = (stamp - r.last_stamp_ns) * 1e-9
            accel = (speed - r.last_speed) / dt
            jerk = (accel - r.last_accel) / dt
        r.last_stamp_ns, r.last_speed, r.last_accel = stamp, speed, accel
        return Closest(
            cell=self.cell.name, robot=rid, cycle=cycle, stamp_ns=stamp, distance=best.distance, link=best.link,
            other=best.other, point=best.point, other_point=best.other_point, point_velocity=_t(vp),
            other_velocity=_t(vq), approach_speed=approach, link_speed=speed, link_accel=accel if math.isfinite(accel) else 0.0,
            link_jerk=jerk if math.isfinite(jerk) else 0.0, complete=True, missing=(), self_pair=sp,
            positions=best.positions, exact=exact, gap=bound_gap, max_speed=_largest(c.reports.values(), "max_speed"),
            max_self_speed=_largest(c.reports.values(), "max_self_speed"),
        )


def _largest(reports, field: str) -> float | None:
    """A speed bound over a cycle's shards (each bounds all of the robot's bodies): the largest; None if one does not say."""
    speeds = [getattr(rep, field) for rep in reports]
    return None if any(v is None for v in speeds) else max(speeds)


def closing_speed(vp, vq, n) -> float:
    """How fast two points close in along the unit separation ``n`` (positive when closing); with no direction
    (contact) the full relative speed. Three-vectors as sequences of floats."""
    rel = _sub(vp, vq)
    return rel[0] * n[0] + rel[1] * n[1] + rel[2] * n[2] if n is not None else _norm(rel)


def _sub(a, b) -> tuple[float, float, float]:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _unit(a, b) -> tuple[float, float, float] | None:
    """The unit vector from ``a`` to ``b``; None where they (nearly) coincide (contact: no direction)."""
    gap = _sub(b, a)
    norm = _norm(gap)
    return (gap[0] / norm, gap[1] / norm, gap[2] / norm) if norm > 1e-9 else None


def _norm(v) -> float:
    """Euclidean length, as numpy's norm computes it (no rescaling: a sum of squares past the float range is inf)."""
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


def _self_pair(reports) -> SelfPair | None:
    """The closest own-link pair over a cycle's shards, with its closing speed."""
    pairs = [rep.self_pair for rep in reports if rep.self_pair is not None]
    if not pairs:
        return None
    s = min(pairs, key=lambda sp: sp.distance)
    # in contact (coincident points): no direction, the full relative speed counts as closing
    n = _unit(s.point, s.other_point)
    return msgspec.structs.replace(s, approach_speed=closing_speed(s.point_velocity, s.other_velocity, n))


def _t(v) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))
