"""The worker's pure step: fold joint states and obstacle poses in, compute the newest cycle's distances out."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from protocol.keys import shard_name
from protocol.messages import DistanceReport, JointState, LinkDistance, ObstaclePose, SelfPair
from services.common.cell import Cell, quat_matrix, query_budget_ns, shard_links
from services.common.cycles import AheadGuard
from services.common.engine import Budget, Scene


def parse_shard(text: str) -> tuple[int, int]:
    """`--shard K/N` with 0 <= K < N."""
    k, sep, n = text.partition("/")
    if not sep or not k.isdigit() or not n.isdigit() or not 0 <= int(k) < int(n):
        raise ValueError(f"--shard must be K/N with 0 <= K < N, got {text!r}")
    return int(k), int(n)


ZERO = (0.0, 0.0, 0.0)


def _no_clock() -> int:
    return 0


@dataclass
class _Pose:
    stamp_ns: int
    T: np.ndarray
    velocity: tuple[float, float, float] = ZERO  # as published (zero when the source gives none)

    @classmethod
    def of(cls, msg: ObstaclePose) -> "_Pose":
        """Raises ValueError for an orientation that is not a rotation."""
        return cls(msg.stamp_ns, quat_matrix(msg.position, msg.orientation), tuple(msg.velocity) if msg.velocity is not None else ZERO)


@dataclass
class WorkerState:
    joints: dict[str, JointState] = field(default_factory=dict)  # newest per robot
    poses: dict[str, _Pose] = field(default_factory=dict)  # newest per dynamic obstacle
    last_cycle: int = -1  # newest cycle computed
    rejected: int = 0
    refused: dict[str, int] = field(default_factory=dict)  # kind -> count (cell, robot, range, old, future)
    last_refusal: str = ""  # kind of the newest refusal
    own_arrival_ns: int = 0  # when our robot's newest joints came


class Worker:
    """One robot's shard: the newest cycle only, never a backlog."""

    # Another robot's joints may lag ours by this many cycles before it counts as unknown.
    MAX_LAG_CYCLES = 2
    # How long to wait for the other robots' joints of our cycle (the gateway sends them back to back).
    SAME_CYCLE_WAIT_NS = 1_000_000
    # A pose stamped further ahead of the clock than this is refused: kept as the newest, it would stand for
    # the obstacle for good (every real pose after it "older"), and never grow stale.
    POSE_AHEAD_NS = 1_000_000_000
    # Joints beyond their limits by more than this (rad, m), or faster than this many times their URDF
    # velocity limit, are no robot's: refused, not computed with (the witness velocities would overflow).
    LIMIT_MARGIN = 0.1
    SPEED_FACTOR = 100.0
    # No obstacle in a cell is further than this (m) or faster than this (m/s).
    MAX_POSE_M = 1e4
    MAX_POSE_SPEED = 1e4

    def __init__(self, cell: Cell, robot: str, shard: tuple[int, int] = (0, 1), scene: Scene | None = None):
        self.cell = cell
        self.robot = robot
        self.spec = cell.robot(robot)
        k, n = shard
        self.shard = shard_name(k, n)
        self.links = shard_links(cell, robot, k, n)
        self.scene = scene or Scene(cell)
        self.state = WorkerState()
        self.max_age_ns = int(cell.max_pose_age_s * 1e9)
        self.dynamic = [o.id for o in cell.obstacles if o.dynamic]
        self._joint_counts = {r.id: len(r.joints) for r in cell.robots}
        self._limits = {r.id: [(j.lower - self.LIMIT_MARGIN, j.upper + self.LIMIT_MARGIN, self.SPEED_FACTOR * max(j.velocity, 1.0), j.name)
                               for j in r.joints] for r in cell.robots}
        self._ahead = AheadGuard(cell.rate_hz)
        self.budget_ns = query_budget_ns(cell)

    def warm_up(self) -> None:
        """One exact query at the programs' first waypoints (the scene starts there), with no budget: the first query
        of a fresh scene builds what later ones reuse and would overrun a cycle's budget, ending on a loose bound
        (a HOLD at start-up for nothing); robots start at their first waypoints, so it is often the answer too."""
        self.scene.query(self.robot, self.links)

    def on_joints(self, msg: JointState, now_ns: int = 0) -> str | None:
        """Take a joint state; returns why it was refused, or None."""
        if msg.cell != self.cell.name or msg.robot not in self._joint_counts:
            kind = "cell" if msg.cell != self.cell.name else "robot"
            return self._refuse(f"joints for unknown cell/robot {msg.cell}/{msg.robot}", kind)
        n = self._joint_counts[msg.robot]
        if len(msg.positions) != n:
            return self._refuse(f"joints of {msg.robot}: {len(msg.positions)} values, expected {n}", "range")
        if len(msg.velocities) != n:
            return self._refuse(f"joints of {msg.robot}: {len(msg.velocities)} velocities, expected {n}", "range")
        for q, qd, (lo, hi, fast, name) in zip(msg.positions, msg.velocities, self._limits[msg.robot]):
            if not (lo <= q <= hi and -fast <= qd <= fast):
                return self._refuse(f"joints of {msg.robot}: {name} at {q:g} moving {qd:g}/s, beyond its limits", "range")
        old = self.state.joints.get(msg.robot)
        if old is not None and msg.cycle < old.cycle:
            return self._refuse(f"joints of {msg.robot}: cycle {msg.cycle} older than {old.cycle}", "old")
        why = self._ahead.check({msg.robot: msg.cycle}, now_ns)
        if why:
            return self._refuse(f"joints of {msg.robot}: {why}", "future")
        self.state.joints[msg.robot] = msg
        if msg.robot == self.robot and (old is None or msg.cycle > old.cycle):
            self.state.own_arrival_ns = now_ns
        return None

    def on_obstacle(self, msg: ObstaclePose, now_ns: int | None = None) -> str | None:
        """Take a dynamic obstacle's pose; ``now_ns``: wall clock (ns since the epoch), for poses stamped ahead of it."""
        if msg.cell != self.cell.name or msg.obstacle not in self.dynamic:
            kind = "cell" if msg.cell != self.cell.name else "obstacle"
            return self._refuse(f"pose for unknown or static obstacle {msg.cell}/{msg.obstacle}", kind)
        old = self.state.poses.get(msg.obstacle)
        if old is not None and msg.stamp_ns < old.stamp_ns:
            return self._refuse(f"pose of {msg.obstacle}: stamp older than the last one", "old")
        if max(map(abs, msg.position)) > self.MAX_POSE_M or max(map(abs, msg.velocity or (0.0,))) > self.MAX_POSE_SPEED:
            return self._refuse(f"pose of {msg.obstacle}: at {msg.position}, moving {msg.velocity}: not in a cell", "range")
        if now_ns is not None and msg.stamp_ns > now_ns + self.POSE_AHEAD_NS:
            return self._refuse(f"pose of {msg.obstacle}: stamped {(msg.stamp_ns - now_ns) / 1e9:.3g} s ahead of this host's clock", "future")
        try:
            self.state.poses[msg.obstacle] = _Pose.of(msg)
        except ValueError as exc:
            return self._refuse(f"pose of {msg.obstacle}: {exc}", "range")
        return None

    def restore(self, report: DistanceReport, joints: Mapping[str, JointState], poses: Mapping[str, ObstaclePose]) -> None:
        """Put the worker where it stood just before it computed ``report``, a recorded report of its shard, so that
        ``compute()`` makes it again: for replay, which feeds the same step the inputs the report names.

        :param report: the recorded DistanceReport; its ``cycle`` and ``skipped`` give the cycle computed before it.
        :param joints: per robot, the recorded JointState of the cycle ``report.inputs`` names.
        :param poses: per dynamic obstacle, the recorded ObstaclePose of the stamp ``report.poses`` names.
        :raises ValueError: for a pose whose orientation is not a rotation.
        """
        self.state.joints = dict(joints)
        self.state.poses = {o: _Pose.of(p) for o, p in poses.items()}
        self.state.last_cycle = report.cycle - report.skipped - 1

    def _refuse(self, why: str, kind: str) -> str:
        self.state.rejected += 1
        self.state.refused[kind] = self.state.refused.get(kind, 0) + 1
        self.state.last_refusal = kind
        return why

    def ready(self, now_ns: int | None = None) -> bool:
        """A new cycle of ours to compute, with every robot's joints of that cycle (or waited long enough for them)."""
        own = self.state.joints.get(self.robot)
        if own is None or own.cycle <= self.state.last_cycle:
            return False
        if all(js.cycle >= own.cycle for js in self.state.joints.values()) and len(self.state.joints) == len(self._joint_counts):
            return True
        return now_ns is None or now_ns - self.state.own_arrival_ns >= self.SAME_CYCLE_WAIT_NS

    def wait_left_ns(self, now_ns: int) -> int:
        """How long ``ready`` may still wait for the other robots' joints."""
        return max(self.SAME_CYCLE_WAIT_NS - (now_ns - self.state.own_arrival_ns), 0)

    def compute(self, timer=None) -> DistanceReport | None:
        """The report for the newest cycle of our robot's joints, or None if it was already done.

        ``timer`` (ns) measures compute time and is the clock of the query's time budget (the cell's, from
        the start of this call): a query that runs out of it reports a proven lower bound (exact false).
        Without one there is no budget and the result is the exact one (tests, replay --check).
        """
        own = self.state.joints.get(self.robot)
        if own is None or own.cycle <= self.state.last_cycle:
            return None
        budget = None
        if timer is None:
            timer = _no_clock
        t0 = timer()
        if timer is not _no_clock:
            budget = Budget.for_cycle(timer, self.budget_ns, t0)
        cycle, stamp = own.cycle, own.stamp_ns
        unknown = []
        inputs: dict[str, int] = {}
        poses: dict[str, int] = {}
        used: dict[str, JointState] = {}
        for r in self.cell.robots:
            js = self.state.joints.get(r.id)
            if js is not None and js.cycle > cycle:
                js = None  # newer than ours: not this cycle's pose (our own newer joints arrive next)
            if js is None or js.cycle < cycle - self.MAX_LAG_CYCLES:
                unknown.append(r.id)  # never our own robot: its joints are this cycle's
                self.scene.set_enabled_robot(r.id, False)
                continue
            self.scene.set_enabled_robot(r.id, True)
            self.scene.set_robot(r.id, js.positions)
            inputs[r.id] = js.cycle
            used[r.id] = js
        for oid in self.dynamic:
            pose = self.state.poses.get(oid)
            name = f"obstacle:{oid}"
            # Judged against the joints' own stamp, so a replay decides the same.
            if pose is None or stamp - pose.stamp_ns > self.max_age_ns:
                unknown.append(f"obstacle:{oid}")
                self.scene.set_enabled(name, False)
            else:
                self.scene.set_enabled(name, True)
                self.scene.set_obstacle(oid, pose.T)
                poses[oid] = pose.stamp_ns
        try:
            res = self.scene.query(self.robot, self.links, budget)
        except ValueError:
            # nothing known to measure against: report contact so that nothing downstream speeds up
            res = None
        skipped = 0 if self.state.last_cycle < 0 else max(cycle - self.state.last_cycle - 1, 0)
        self.state.last_cycle = cycle
        if res is None:
            return DistanceReport(
                cell=self.cell.name, robot=self.robot, shard=self.shard, cycle=cycle, stamp_ns=stamp, distance=0.0,
                link=self.links[0], other="unknown", point=ZERO, other_point=ZERO, point_velocity=ZERO, other_velocity=ZERO,
                links={ln: LinkDistance(0.0, "unknown") for ln in self.links},
                compute_ns=max(int(timer() - t0), 0), skipped=skipped, unknown=tuple(unknown) or ("everything",),
                inputs=inputs, poses=poses,
            )
        speed, self_speed = self.scene.models[self.robot].speed_bounds(self.scene.robot_poses(self.robot), used[self.robot].velocities)
        return DistanceReport(
            cell=self.cell.name,
            robot=self.robot,
            shard=self.shard,
            cycle=cycle,
            stamp_ns=stamp,
            distance=res.distance,
            link=res.link,
            other=res.other,
            point=res.point,
            other_point=res.other_point,
            point_velocity=self._velocity(used[self.robot], res.link, res.point),
            other_velocity=self._other_velocity(used, res.other, res.other_point),
            links={ln: LinkDistance(r.distance, r.other) for ln, r in res.links.items()},
            compute_ns=max(int(timer() - t0), 0),
            skipped=skipped,
            unknown=tuple(unknown),
            inputs=inputs,
            poses=poses,
            self_pair=self._self_pair(used[self.robot], res.self_pair),
            positions=tuple(own.positions),
            exact=res.world_exact,
            gap=res.gap,
            max_speed=speed,
            max_self_speed=self_speed,
        )

    def _self_pair(self, js: JointState, found) -> SelfPair | None:
        if found is None:
            return None
        link, r = found
        _, _, other = r.other.partition(":")
        return SelfPair(distance=r.distance, link=link, other=r.other, point=r.point, other_point=r.other_point,
                        point_velocity=self._velocity(js, link, r.point), other_velocity=self._velocity(js, other, r.other_point),
                        exact=r.exact)

    def _velocity(self, js: JointState, link: str, point) -> tuple[float, float, float]:
        """A point fixed to ``link`` of robot ``js.robot``, moving with the velocities of the joints just measured with."""
        frames = self.scene.robot_frames(js.robot)  # FK at js.positions, done by the query, with the joint axes
        v = self.scene.models[js.robot].point_velocity(js.positions, js.velocities, link, point, frames)
        return (float(v[0]), float(v[1]), float(v[2]))

    def _other_velocity(self, used: dict[str, JointState], other: str, point) -> tuple[float, float, float]:
        kind, _, name = other.partition(":")
        if kind == "obstacle":
            pose = self.state.poses.get(name)  # the pose just measured against (a static obstacle has none)
            return pose.velocity if pose is not None else ZERO
        return self._velocity(used[kind], name, point)
