"""The aggregator's pure step: shards in, one Closest per robot and cycle out (complete, or incomplete at the deadline)."""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from protocol.messages import Closest, DistanceReport, JointState, ObstaclePose
from services.common.cell import Cell
from services.common.robot import RobotModel
from services.worker.core import shard_name

HISTORY = 16  # cycles of joint states kept per robot, to match reports that arrive a little later
ZERO = (0.0, 0.0, 0.0)


@dataclass
class _Cycle:
    first_ns: int  # when this cycle was first heard of (joints or a report)
    reports: dict[str, DistanceReport] = field(default_factory=dict)


@dataclass
class _Robot:
    shards: tuple[str, ...]
    pending: "OrderedDict[int, _Cycle]" = field(default_factory=OrderedDict)
    joints: "OrderedDict[int, JointState]" = field(default_factory=OrderedDict)
    last_cycle: int = -1  # newest cycle published
    last_stamp_ns: int | None = None
    last_speed: float | None = None
    last_accel: float = 0.0
    last_normal: tuple[float, float, float] | None = None


class Aggregator:
    """Waits for every shard of a robot's cycle up to ``deadline_ns`` after it was first heard of."""

    def __init__(self, cell: Cell, deadline_ns: int, models: dict[str, RobotModel] | None = None):
        self.cell = cell
        self.deadline_ns = int(deadline_ns)
        self.models = models or {r.id: RobotModel(r) for r in cell.robots}
        self.robots = {}
        for r in cell.robots:
            n = cell.shards(r.id).count
            self.robots[r.id] = _Robot(tuple(shard_name(k, n) for k in range(n)))
        self.obstacles: dict[str, ObstaclePose] = {}  # newest per obstacle
        self._pose_history: dict[str, "OrderedDict[int, ObstaclePose]"] = {}  # by stamp, to match the pose a worker used
        self._frames: "OrderedDict[tuple[str, int], tuple]" = OrderedDict()  # FK per (robot, cycle), shared by both robots' Closest
        self.static = {o.id for o in cell.obstacles if not o.dynamic}
        self.rejected = 0

    # inputs -----------------------------------------------------------------------------
    def on_joints(self, msg: JointState, now_ns: int) -> tuple[list[Closest], str | None]:
        """Take a joint state; returns the Closest it completes (its shards may have come first) and why it was refused."""
        r = self.robots.get(msg.robot)
        if msg.cell != self.cell.name or r is None:
            return [], self._refuse(f"joints for unknown cell/robot {msg.cell}/{msg.robot}")
        r.joints[msg.cycle] = msg
        while len(r.joints) > HISTORY:
            r.joints.popitem(last=False)
        if msg.cycle > r.last_cycle and msg.cycle not in r.pending:
            r.pending[msg.cycle] = _Cycle(now_ns)
        # these joints may be the last input another robot's cycle was waiting for
        out = [self._publish(rid, msg.cycle, complete=True) for rid in self.robots if self._ready(rid, msg.cycle)]
        return out, None

    def on_obstacle(self, msg: ObstaclePose) -> str | None:
        if msg.cell != self.cell.name:
            return self._refuse(f"pose for unknown cell {msg.cell}")
        self.obstacles[msg.obstacle] = msg
        h = self._pose_history.setdefault(msg.obstacle, OrderedDict())
        h[msg.stamp_ns] = msg
        while len(h) > 4 * HISTORY:
            h.popitem(last=False)
        return None

    def on_report(self, msg: DistanceReport, now_ns: int) -> tuple[list[Closest], str | None]:
        """Take a shard's report; returns the Closest it completes (if any) and why it was refused (if it was)."""
        r = self.robots.get(msg.robot)
        if msg.cell != self.cell.name or r is None:
            return [], self._refuse(f"report for unknown cell/robot {msg.cell}/{msg.robot}")
        if msg.shard not in r.shards:
            return [], self._refuse(f"report from unknown shard {msg.robot}/{msg.shard} (expected {', '.join(r.shards)})")
        if msg.cycle <= r.last_cycle:
            return [], None  # superseded: a newer cycle was already published
        c = r.pending.get(msg.cycle)
        if c is None:
            c = r.pending[msg.cycle] = _Cycle(now_ns)
        c.reports[msg.shard] = msg
        if self._ready(msg.robot, msg.cycle):
            return [self._publish(msg.robot, msg.cycle, complete=True)], None
        return [], None

    def _ready(self, rid: str, cycle: int) -> bool:
        """Every shard is in, and the joints of this cycle of the robot and of the robot it is closest to.

        A fast worker's report can overtake the joints; waiting for them keeps the witness velocities
        those of this cycle, so a replay computes the same Closest.
        """
        r = self.robots[rid]
        c = r.pending.get(cycle)
        if c is None or len(c.reports) != len(r.shards) or cycle not in r.joints:
            return False
        other = min(c.reports.values(), key=lambda rep: rep.distance).other.partition(":")[0]
        return other not in self.robots or cycle in self.robots[other].joints

    def tick(self, now_ns: int) -> list[Closest]:
        """Incomplete Closest for robots whose oldest waiting cycle is past the deadline."""
        out = []
        for rid, r in self.robots.items():
            late = [cy for cy, c in r.pending.items() if now_ns - c.first_ns >= self.deadline_ns]
            if late:
                # the newest late cycle speaks for the older ones
                out.append(self._publish(rid, max(late), complete=False))
        return out

    def _refuse(self, why: str) -> str:
        self.rejected += 1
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
        js = r.joints.get(cycle)
        if js is None:
            # No joints of this cycle: the reports cannot be given velocities; unsafe.
            missing = missing + ("joints",)
        best = min(c.reports.values(), key=lambda rep: rep.distance) if c.reports else None
        other_robot = best.other.partition(":")[0] if best is not None else ""
        if other_robot in self.robots and cycle not in self.robots[other_robot].joints:
            missing = missing + (f"joints:{other_robot}",)
        stamp = js.stamp_ns if js is not None else (best.stamp_ns if best else 0)
        if best is None or missing or unknown:
            # Incomplete: distance 0 so the decider holds; name what is missing.
            return Closest(
                cell=self.cell.name, robot=rid, cycle=cycle, stamp_ns=stamp, distance=0.0,
                link=best.link if best else "", other=best.other if best else "", point=best.point if best else ZERO,
                other_point=best.other_point if best else ZERO, point_velocity=ZERO, other_velocity=ZERO,
                approach_speed=0.0, link_speed=0.0, link_accel=0.0, link_jerk=0.0, complete=False,
                missing=missing + tuple(f"unknown:{u}" for u in unknown),
            )
        model = self.models[rid]
        p = np.array(best.point)
        q = np.array(best.other_point)
        vp = model.point_velocity(js.positions, js.velocities, best.link, p, self._fk(rid, js))
        vq = self._other_velocity(best.other, q, cycle, best.poses)
        gap = q - p
        norm = float(np.linalg.norm(gap))
        if norm > 1e-9:
            n = gap / norm
            r.last_normal = tuple(float(x) for x in n)
        elif r.last_normal is not None:
            n = np.array(r.last_normal)  # in contact the separation direction is last cycle's
        else:
            n = None
        rel = vp - vq
        # Positive when the two points close in; unknown direction at contact: the full relative speed.
        approach = float(rel @ n) if n is not None else float(np.linalg.norm(rel))
        speed = float(np.linalg.norm(vp))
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
            link_jerk=jerk if math.isfinite(jerk) else 0.0, complete=True, missing=(),
        )

    def _other_velocity(self, other: str, point: np.ndarray, cycle: int, used: dict[str, int]) -> np.ndarray:
        kind, _, name = other.partition(":")
        if kind == "obstacle":
            if name in self.static:
                return np.zeros(3)
            # the velocity of the very pose the worker measured against (a replay finds the same one)
            pose = self._pose_history.get(name, {}).get(used.get(name, -1)) or self.obstacles.get(name)
            return np.array(pose.velocity) if pose is not None and pose.velocity is not None else np.zeros(3)
        other_robot = self.robots.get(kind)
        if other_robot is None:
            return np.zeros(3)
        js = other_robot.joints.get(cycle)
        if js is None:
            return np.zeros(3)  # not reached: _ready and _publish require the other robot's joints of this cycle
        return self.models[kind].point_velocity(js.positions, js.velocities, name, point, self._fk(kind, js))

    def _fk(self, rid: str, js: JointState):
        key = (rid, js.cycle)
        f = self._frames.get(key)
        if f is None:
            f = self._frames[key] = self.models[rid].frames(js.positions)
            while len(self._frames) > 4 * len(self.robots):
                self._frames.popitem(last=False)
        return f


def _t(v) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))
