"""The decider's pure step: each robot's Closest (per cycle) -> Override, by policy (1)/(2) of the paper; time is an argument."""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass
from typing import Iterable

from protocol.messages import LAW_OFF, LAWS, POLICIES, POLICY_OFF, Closest, JointState, Override, Resume
from services.common.cell import Cell, PolicySpec, self_horizon

APPROACH = ("own", "relative")

RESTART_VALUE = 0.1  # a released HOLD, and a decider that has just started, begin here and recover
RECOVERY_FLOOR = 0.01  # multiplicative recovery starts from at least this, else ~0 would take forever
DEADBAND = 0.001  # m/s: closing speeds up to this count as not approaching (noise, rounding)
LINEAR_RATE = 1.0  # linear law: the override rises by at most this much per second
MIN_DEADLINE_CYCLES = 2  # a deadline shorter than this many gateway cycles would hold every cycle
_TINY_SEPARATION = 1e-9  # m: witness points this close give no direction
_MIN_MEASURED = 1e-3  # adaptive_paper: |accel| (m/s^2) or |jerk| (m/s^3) below this is "not measured"
_RESUME_MEMORY = 64  # resume requests remembered, so a resent request releases once
LATE_CYCLES = 1.5  # a robot with no Closest for this many cycles is late: decided on the motion bound until the deadline
TICK_REASONS = ("deadline", "late")  # Overrides that tick() makes (a replay calls tick at their stamps)

_NS = 1_000_000_000


@dataclass(frozen=True)
class RobotState:
    """A snapshot of one robot's decision state (for tests, monitors and replay checks)."""

    robot: str
    value: float
    hold: bool
    hold_kind: str | None  # None | "distance" (the d <= d_min latch) | "fault" (bad or missing data) | "yield"
    reason: str
    cycle: int
    distance: float
    d_max: float
    approaching: bool


@dataclass
class _Robot:
    id: str
    brake_decel: float
    brake_jerk: float
    value: float
    hold_kind: str | None = None
    reason: str = "deadline"
    cycle: int = 0  # newest cycle seen
    stamp_ns: int | None = None  # joint-state stamp of the newest Closest seen
    arrival_ns: int | None = None  # decider time it arrived
    last_out_ns: int | None = None
    overdue: bool = False
    data_ok: bool = False  # the newest Closest was complete, finite and fresh
    distance: float = 0.0
    d_max: float = 0.0
    approaching: bool = False
    before_fault: float = 1.0  # the override when a HOLD for bad data began: good data never restores more
    warning_ratio: float | None = None  # eq. (1)'s factor of the previous sample, when it reduced
    cause: str = ""  # the other object of the pair acted on
    d_min: float = 0.0  # the d_min of the pair acted on (self-collision has its own)
    good: Closest | None = None  # the newest complete, finite, fresh Closest: where the motion bound starts
    good_ns: int | None = None  # decider time it arrived


def separation_speeds(msg: Closest) -> tuple[float | None, float]:
    """(own, relative) closing speeds in m/s, positive when closing.

    own: this robot's witness-point velocity along the unit separation (other_point - point), or None
    when the points coincide; relative: Closest.approach_speed (both objects' motion).
    """
    sx = msg.other_point[0] - msg.point[0]
    sy = msg.other_point[1] - msg.point[1]
    sz = msg.other_point[2] - msg.point[2]
    n = math.sqrt(sx * sx + sy * sy + sz * sz)
    own = None
    if n > _TINY_SEPARATION:
        vx, vy, vz = msg.point_velocity
        own = (vx * sx + vy * sy + vz * sz) / n
    return own, msg.approach_speed


def is_approaching(msg: Closest, mode: str = "own", deadband: float = DEADBAND) -> bool:
    """Whether the robot's own motion closes the gap (mode "own", the paper's check) or the gap closes at all ("relative").

    "own" is the default: the override scales only this robot's motion, so slowing it helps only when
    its own link moves toward the other object. A robot whose link recedes while the other robot (or a
    moving obstacle) comes at it is not slowed, which would only lengthen the encounter and can leave
    two robots holding each other forever; the other robot's own Closest slows that one.
    With coincident witness points (no direction) it falls back to the relative speed, or any own motion.
    """
    own, relative = separation_speeds(msg)
    if mode == "relative":
        return relative > deadband
    if own is None:
        vx, vy, vz = msg.point_velocity
        return relative > deadband or math.sqrt(vx * vx + vy * vy + vz * vz) > deadband
    return own > deadband


def braking_d_max(v: float, a: float, j: float, reaction_time: float, cushion: float, d_bar: float, d_cap: float) -> float:
    """Policy 2 with the jerk-limited braking distance: clamp(v^2/(2a) + v*a/(2j) + v*T_r + C, d_bar, d_cap)."""
    d = v * v / (2.0 * a) + v * a / (2.0 * j) + v * reaction_time + cushion
    return min(max(d, d_bar), d_cap)


def paper_d_max(v: float, a: float, j: float, d_bar: float, d_cap: float) -> float:
    """Policy 2 as printed in the paper (reproduction only: v/(2a) is in seconds): clamp(v/(2a) + v*a/(2j), d_bar, d_cap)."""
    d = v / (2.0 * a) + v * a / (2.0 * j)
    return min(max(d, d_bar), d_cap)


def zone_ratio(d: float, d_min: float, d_max: float) -> float:
    """(d - d_min) / (d_max - d_min), clamped to [0, 1]: the factor of equation (1)."""
    return min(max((d - d_min) / (d_max - d_min), 0.0), 1.0)


def explain(reason: str, cause: str, hold: bool) -> str:
    """Why a robot moves as it does, in words, from an Override's reason and cause: "yielding to ur10",
    "blocked by obstacle:block", "slowed by ur10:wrist_3_link", ..."""
    if reason == "yield":
        return f"yielding to {cause}"
    if reason == "hold" and cause:
        return f"blocked by {cause}"
    if reason == "warning" and cause:
        return f"slowed by {cause}"
    if reason in ("late", "incomplete") and not hold:
        return f"{reason} data: slowed on the motion bound"
    if reason in ("incomplete", "stale", "deadline", "late"):
        return f"held: {reason} data"
    return reason


_COORDINATORS: dict = {}


def coordinator_for(cell: Cell):
    """The cell's Coordinator (its path conflicts take seconds to compute: once per cell and process). Its
    progress state is reset, so every decider of the cell starts from the programs' beginnings."""
    from services.decider.coordination import Coordinator

    key = (cell.name, cell.path, cell.source)
    c = _COORDINATORS.get(key)
    if c is None:
        c = _COORDINATORS[key] = Coordinator(cell)
    return c.fresh()


def obstacle_speeds(cell: Cell) -> dict[str, float]:
    """Per dynamic obstacle, the fastest it moves, m/s, from its scripted motion (smoothstep moves peak at 1.5x the
    mean speed); math.inf when that is not known (no script, or a script that turns it, which the simulator does
    at once)."""
    out = {}
    for o in cell.obstacles:
        if not o.dynamic:
            continue
        pts = o.motion.points if o.motion is not None else ()
        v = 0.0 if pts else math.inf
        for a, b in zip(pts, pts[1:]):
            if (a.pose[:3, :3] != b.pose[:3, :3]).any():
                v = math.inf
            elif b.t > a.t:
                v = max(v, 1.5 * float(math.dist(a.pose[:3, 3], b.pose[:3, 3])) / (b.t - a.t))
        if o.motion is not None and o.motion.loop and len(pts) > 1 and (pts[0].pose != pts[-1].pose).any():
            v = math.inf  # a loop that jumps back
        out[o.id] = v
    return out


def _finite_closest(msg: Closest) -> bool:
    nums = (msg.distance, msg.approach_speed, msg.link_speed, msg.link_accel, msg.link_jerk,
            *msg.point, *msg.other_point, *msg.point_velocity, *msg.other_velocity)
    return all(math.isfinite(x) for x in nums)


class Decider:
    """Per-robot speed override decisions for one cell.

    Per Closest: d <= d_min -> HOLD (latched); d_min < d < d_max and approaching -> the override is
    multiplied by r = (d - d_min)/(d_max - d_min) (law "paper": once per message; "rate_independent":
    r^(dt/t_ref), dt from the joint stamps; "linear": override = r, rising at most linear_rate/s);
    otherwise (receding, or clear of the zone) it recovers by recovery (^(dt/t_ref)) up to 1.
    A latched HOLD is released, to restart_value, when d > d_min + hysteresis and not approaching
    (if policy.auto_resume; else only by resume()). Incomplete, stale or missing input -> HOLD
    ("incomplete" / "stale" / "deadline"), released by the next good input with d > d_min. So is a HOLD
    begun on a proven lower bound (``exact`` false: the query's budget ran out; for the own pair, its
    ``self_pair.exact``); an exact d <= d_min latches.

    Determinism: no clock, no randomness; robots are kept in cell order and every float comes from the
    same operations on the same inputs, so the same sequence of calls gives bit-identical Overrides.
    ``tick`` changes state only when it returns an Override, so a replay that builds the Decider with the
    same options and ``start_ns`` (any time at or before the recording's first deadline output minus one
    deadline), then calls ``on_closest`` at each recorded Override's stamp_ns (it is the now it ran at),
    ``tick`` at each recorded "deadline" Override's stamp and ``on_resume`` at each Resume's, reproduces it.

    Policy "off" (POLICY_OFF) decides nothing: every JointState is answered with 100 % (``on_joints``), so the
    gateway's deadline keeps the link honest while the distances are only measured (runs that show what happens
    without cellguard); Closest and Resume are then not listened to and ``tick`` has no deadline.

    :param cell: the loaded cell (robots, braking, rate and policy parameters).
    :param policy: one of POLICIES or POLICY_OFF; None: the cell's policy.kind.
    :param law: one of LAWS; None: the cell's policy.law (policy off: LAW_OFF whatever is given).
    :param approach: "own" (default) or "relative", see is_approaching.
    :param deadband: m/s of closing speed that still counts as not approaching.
    :param deadline_s: no Closest for a robot for longer than this -> HOLD "deadline"; None: the
        cell's policy.deadline_s, raised to at least MIN_DEADLINE_CYCLES gateway cycles.
    :param max_age_s: a Closest whose joint stamp is older than this at arrival -> HOLD "stale";
        None: the cell's max_pose_age_s; 0 disables (a controller clock not synchronised to the decider's).
    :param start_ns: when the decider began listening; a robot never heard from is held one deadline
        after it. None: the first now_ns given to any method.
    :param start_value: override before the first Closest (default RESTART_VALUE).
    """

    def __init__(self, cell: Cell, policy: str | None = None, law: str | None = None, *, approach: str = "own",
                 deadband: float = DEADBAND, deadline_s: float | None = None, max_age_s: float | None = None,
                 start_ns: int | None = None, restart_value: float = RESTART_VALUE,
                 start_value: float | None = None, linear_rate: float = LINEAR_RATE, coordinate: bool = True):
        self.cell = cell
        self.spec: PolicySpec = cell.policy
        self.policy = policy or cell.policy.kind
        self.law = LAW_OFF if self.policy == POLICY_OFF else law or cell.policy.law
        if self.policy not in (*POLICIES, POLICY_OFF):
            raise ValueError(f"unknown policy {self.policy!r} (expected one of {', '.join((*POLICIES, POLICY_OFF))})")
        if self.law not in LAWS and self.policy != POLICY_OFF:
            raise ValueError(f"unknown law {self.law!r} (expected one of {', '.join(LAWS)})")
        if approach not in APPROACH:
            raise ValueError(f"unknown approach mode {approach!r} (expected one of {', '.join(APPROACH)})")
        for name, v, lo, hi in (("deadband", deadband, 0.0, math.inf), ("restart_value", restart_value, 1e-6, 1.0),
                                ("linear_rate", linear_rate, 1e-9, math.inf)):
            if not (lo <= v <= hi) or not math.isfinite(v):
                raise ValueError(f"{name} {v} outside [{lo}, {hi}]")
        self.approach = approach
        self.deadband = float(deadband)
        self.restart_value = float(restart_value)
        self.linear_rate = float(linear_rate)
        self.period_s = 1.0 / cell.rate_hz
        dl = cell.policy.deadline_s if deadline_s is None else deadline_s
        if not (dl > 0 and math.isfinite(dl)):
            raise ValueError(f"deadline {dl} s must be > 0")
        if deadline_s is None:
            dl = max(dl, MIN_DEADLINE_CYCLES * self.period_s)
        self.deadline_s = dl
        self.deadline_ns = int(round(dl * _NS))
        age = cell.max_pose_age_s if max_age_s is None else max_age_s
        if not (age >= 0 and math.isfinite(age)):
            raise ValueError(f"max age {age} s must be >= 0")
        self.max_age_s = age
        self.max_age_ns = int(round(age * _NS))
        v0 = self.restart_value if start_value is None else min(max(float(start_value), 0.0), 1.0)
        self._robots = {r.id: _Robot(r.id, r.brake_decel, r.brake_jerk, v0, d_max=self.spec.d_max) for r in cell.robots}
        self.period_ns = int(round(self.period_s * _NS))
        self.late_ns = int(round(LATE_CYCLES * self.period_s * _NS))
        # with a motion bound, late data is decided on it this long (at least the deadline) before a HOLD
        self.late_deadline_s = max(cell.policy.late_deadline_s, self.deadline_s)
        self.late_deadline_ns = int(round(self.late_deadline_s * _NS))
        self.obstacle_speed = max(obstacle_speeds(cell).values(), default=0.0)
        self.start_ns = start_ns
        self._resumes: deque[tuple[str, str, int]] = deque(maxlen=_RESUME_MEMORY)
        # robots that share space yield before they meet (see coordination.py); one robot has no one to wait for
        coordinate = coordinate and len(cell.robots) > 1 and self.policy != POLICY_OFF
        self.coordinator = coordinator_for(cell) if coordinate else None

    # --- public steps ------------------------------------------------------------

    @property
    def robots(self) -> tuple[str, ...]:
        return tuple(self._robots)

    def state(self, robot: str) -> RobotState:
        r = self._robot(robot)
        return RobotState(r.id, r.value, r.hold_kind is not None, r.hold_kind, r.reason, r.cycle, r.distance, r.d_max, r.approaching)

    def on_closest(self, msg: Closest, now_ns: int) -> list[Override]:
        """One Closest arrived at decider time now_ns: the robot's Override (none with policy off). Raises ValueError for another cell or an unknown robot."""
        if msg.cell != self.cell.name:
            raise ValueError(f"Closest for cell {msg.cell!r}, this decider serves {self.cell.name!r}")
        r = self._robot(msg.robot)
        if self.policy == POLICY_OFF:
            return []
        self._begin(now_ns)
        newer = r.arrival_ns is None or msg.cycle > r.cycle or (r.stamp_ns is not None and msg.stamp_ns > r.stamp_ns)
        if not newer:
            # Out of order or repeated: HOLD, on the newest cycle so the gateway does not drop it as stale.
            r.data_ok = False
            return [self._fault(r, "stale", now_ns)]
        r.cycle, r.arrival_ns, r.overdue = msg.cycle, now_ns, False
        if not msg.complete or not _finite_closest(msg):
            # Its stamp may be a placeholder (0 when the joints are missing): dt keeps the last good one.
            r.data_ok = False
            if not msg.complete and _finite_closest(msg) and self._bounded(r, now_ns):
                return [self._late(r, "incomplete", now_ns)]
            if math.isfinite(msg.distance):
                r.distance = max(float(msg.distance), 0.0)
            return [self._fault(r, "incomplete", now_ns)]
        if r.stamp_ns is None or msg.stamp_ns < r.stamp_ns:
            dt = self.period_s  # first sample, or the controller clock went back: assume one nominal cycle
        else:
            dt = (msg.stamp_ns - r.stamp_ns) / _NS
        r.stamp_ns = msg.stamp_ns
        if self.max_age_ns and now_ns - msg.stamp_ns > self.max_age_ns:
            r.data_ok = False
            r.distance = max(float(msg.distance), 0.0)
            return [self._fault(r, "stale", now_ns)]
        r.data_ok = True
        r.good, r.good_ns = msg, now_ns
        # Two pairs decide: the closest to anything else, and the closest of the robot's own links
        # (self-collision, with its own smaller zone). Each gives a hold test and a zone factor; the
        # pair nearer its own d_min (relative to its zone) is the one acted on and reported.
        d = msg.distance
        d_min = self.spec.d_min
        d_max = self.d_max_for(msg, now_ns)
        approaching = is_approaching(msg, self.approach, self.deadband)
        cause = msg.other
        sp = msg.self_pair
        s_min, s_max = self.spec.self_d_min, self.spec.self_d_max
        s_hold = s_clear = False
        s_ratio = 1.0
        if sp is not None:
            # The override scales both links' motion: the pair's own closing speed is what it slows. The
            # self zone is small, so it always grows by the pair's stopping distance at that speed.
            s_approach = sp.approach_speed > self.deadband
            s_max = self.self_zone(msg.robot, max(sp.approach_speed, 0.0))
            s_hold = sp.distance <= s_min
            s_clear = sp.distance > s_min + min(self.spec.hysteresis, s_max - s_min) and not s_approach
            if s_approach and sp.distance < s_max:
                s_ratio = zone_ratio(sp.distance, s_min, s_max)
            e_ratio = zone_ratio(d, d_min, d_max) if approaching and d < d_max else 1.0
            if (s_hold and d > d_min) or (not d <= d_min and s_ratio < e_ratio):
                d, d_min, d_max, approaching, cause = sp.distance, s_min, s_max, s_approach, sp.other
        else:
            s_clear = True
        r.distance, r.d_max, r.approaching, r.cause = max(float(d), 0.0), float(d_max), approaching, cause
        r.d_min = d_min
        zone = "receding" if d < d_max else "clear"
        below = d <= d_min or s_hold
        # below d_min on an exact distance (the world pair's, or the own pair's): not only on a bound
        proven = (msg.exact and msg.distance <= self.spec.d_min) or (s_hold and sp.exact)
        wait_for = None
        if self.coordinator is not None:
            if msg.positions:
                self.coordinator.observe(msg.robot, msg.positions)
            stuck = [o.id for o in self._robots.values() if o.id != r.id and o.hold_kind == "distance"]
            wait_for = self.coordinator.yield_to(msg.robot, stuck)
        if r.hold_kind == "yield":
            if wait_for is not None and not below:
                r.value, r.cause = 0.0, wait_for
                return [self._emit(r, "yield", now_ns)]
            # the other has passed (or a distance hold takes over): restart low, the law below may lower it more
            r.hold_kind, r.warning_ratio = None, None
            r.value = self.restart_value

        if r.hold_kind is not None:
            r.warning_ratio = None
            if below:
                if proven:  # a bound below d_min keeps the kind of HOLD standing; an exact distance latches it
                    r.hold_kind = "distance"
            else:
                clear_of_min = d > d_min + self.spec.hysteresis and s_clear
                if r.hold_kind == "distance":
                    release = self.spec.auto_resume and clear_of_min and not approaching
                else:
                    # A HOLD for bad or missing data ends with good data above d_min: it restarts low and
                    # eq. (1) slows it further if it approaches. Asking for the hysteresis here would leave
                    # a robot that was held for a late message in the zone stuck for good.
                    release = True
                if release:
                    # Bad data must never end faster than it began: a robot slowed to 0.1 % before a
                    # late message comes back at 0.1 %, not at the restart value.
                    was_fault = r.hold_kind == "fault"
                    r.hold_kind = None
                    r.value = min(self.restart_value, r.before_fault) if was_fault else self.restart_value
                    return [self._emit(r, zone, now_ns)]
                if sp is not None and not s_clear and cause != sp.other:
                    # still held by its own links (inside their hysteresis): say so, not the far pair
                    r.distance, r.d_min, r.d_max, r.cause = max(float(sp.distance), 0.0), s_min, float(s_max), sp.other
            r.value = 0.0
            return [self._emit(r, "hold", now_ns)]

        if below:
            # On an exact distance the HOLD is latched (released clear of d_min by the hysteresis, not approaching).
            # On a proven lower bound (a query cut by its budget) the true distance may be far above d_min: the HOLD
            # ends as one for bad data does, on the next input above d_min, restarting low. Latched on a bound, two
            # robots held a few cm apart, inside each other's hysteresis, would wait for each other for good.
            if not proven:
                return [self._fault(r, "hold", now_ns)]
            r.hold_kind = "distance"
            r.value = 0.0
            r.warning_ratio = None
            return [self._emit(r, "hold", now_ns)]
        if wait_for is not None:
            # its next stretch meets the remaining path of a robot that goes first: wait outside, clear of it
            r.hold_kind, r.value, r.warning_ratio, r.cause = "yield", 0.0, None, wait_for
            return [self._emit(r, "yield", now_ns)]
        ratio = min(zone_ratio(d, d_min, d_max) if approaching and d < d_max else 1.0, s_ratio)
        if ratio < 1.0:
            r.value = self._reduce(r.value, ratio, dt, r.warning_ratio)
            r.warning_ratio = ratio
            return [self._emit(r, "warning", now_ns)]
        # Receding inside the zone, or clear of it: recover. Eq. (1) keeps vo at d >= d_max, but an
        # override lowered earlier must come back once clear (the paper's Fig. 8 saturates to 100 %
        # there), and with policy 2 d_max shrinks when the link slows, leaving d >= d_max.
        r.value = self._recover(r.value, dt, r.warning_ratio)
        r.warning_ratio = None
        return [self._emit(r, zone, now_ns)]

    def on_joints(self, msg: JointState, now_ns: int) -> list[Override]:
        """Policy off: a robot's JointState arrived at now_ns, answered with 100 % on its cycle. Any other policy
        decides on Closest only: []. ValueError for another cell or an unknown robot."""
        if msg.cell != self.cell.name:
            raise ValueError(f"JointState for cell {msg.cell!r}, this decider serves {self.cell.name!r}")
        self._robot(msg.robot)
        if self.policy != POLICY_OFF:
            return []
        s = self.spec
        return [Override(cell=self.cell.name, robot=msg.robot, cycle=msg.cycle, stamp_ns=now_ns, value=1.0, hold=False,
                         policy=self.policy, law=self.law, distance=s.d_max, d_min=s.d_min, d_max=s.d_max, approaching=False,
                         reason="clear")]

    def tick(self, now_ns: int) -> list[Override]:
        """Deadline checks at decider time now_ns: a HOLD "deadline" for every robot silent for longer than the deadline,
        repeated once per deadline. A robot with a motion bound (its own and every other speed known) that is
        silent for LATE_CYCLES cycles is decided on it instead ("late", once a cycle, see late_bound), until its
        newest good data is older than the late deadline (policy.late_deadline_s)."""
        if self.policy == POLICY_OFF:
            return []
        self._begin(now_ns)
        out = []
        for r in self._robots.values():
            since = r.arrival_ns if r.arrival_ns is not None else self.start_ns
            if now_ns - since > self.late_ns and self._bounded(r, now_ns):
                if r.last_out_ns is None or now_ns - r.last_out_ns >= self.period_ns:
                    out.append(self._late(r, "late", now_ns))
                continue
            if now_ns - since <= self.deadline_ns:
                continue
            if r.overdue and r.last_out_ns is not None and now_ns - r.last_out_ns < self.deadline_ns:
                continue
            r.overdue = True
            r.data_ok = False
            out.append(self._fault(r, "deadline", now_ns))
        return out

    def resume(self, robot: str, now_ns: int) -> list[Override]:
        """An operator's resume: releases a HOLD (to RESTART_VALUE, reason "command") when the robot's
        latest data is good and d > d_min; a refused resume returns the standing HOLD; [] when not held."""
        r = self._robot(robot)
        self._begin(now_ns)
        if r.hold_kind is None:
            return []
        fresh = r.arrival_ns is not None and now_ns - r.arrival_ns <= self.deadline_ns
        if r.data_ok and fresh and r.distance > (r.d_min or self.spec.d_min):
            r.hold_kind = None
            r.value = self.restart_value
            return [self._emit(r, "command", now_ns)]
        return [self._emit(r, r.reason, now_ns)]

    def on_resume(self, msg: Resume, now_ns: int) -> list[Override]:
        """A Resume request: resume() once per (source, stamp_ns), so resends release at most once. ValueError for another cell or robot."""
        if msg.cell != self.cell.name:
            raise ValueError(f"Resume for cell {msg.cell!r}, this decider serves {self.cell.name!r}")
        self._robot(msg.robot)
        ident = (msg.robot, msg.source, msg.stamp_ns)
        if ident in self._resumes:
            return []
        self._resumes.append(ident)
        return self.resume(msg.robot, now_ns)

    def restore(self, overrides: Iterable[Override]) -> None:
        """Set when this decider began listening from the Overrides a recorded one published, for replay.

        The decider's start is the one thing of its state a trace does not carry; the rest follows from
        calling the steps again (see the class docstring). It is put one deadline and a nanosecond before the
        earliest recorded Override: no robot was then held for a deadline before it. The rest of the state
        is left as it is, so call this on a fresh Decider.

        :param overrides: the recorded Overrides of this decider (a policy other than "off").
        :raises ValueError: when there are none.
        """
        stamps = [o.stamp_ns for o in overrides]
        if not stamps:
            raise ValueError("no recorded Override to restore the decider's start from")
        self.start_ns = min(stamps) - self.deadline_ns - 1

    def held_before_start(self, robot: str) -> None:
        """For replay of a trace whose recording began after this decider's start-up: put the robot in the state the
        start-up deadline HOLD leaves (held for missing data; good data releases it to at most the value it had).

        That HOLD is the one decision a decider makes before any input, so it is the one a recorder that joined a
        moment late can miss. Call it only on a robot not yet decided on (the check in services/replay does, when its
        first recorded decision is reproduced from this state and not from the fresh one).
        """
        r = self._robot(robot)
        if r.arrival_ns is not None or r.hold_kind is not None:
            raise ValueError(f"{robot} has been decided on or is held: not a start-up state")
        r.overdue, r.data_ok = True, False
        r.hold_kind, r.before_fault, r.value, r.reason = "fault", r.value, 0.0, "deadline"

    def snapshot(self, robot: str):
        """An opaque copy of one robot's decision state (and the coordinator's progress), for ``rewind``."""
        progress = dict(self.coordinator.progress) if self.coordinator is not None else None
        return robot, dataclasses.replace(self._robot(robot)), progress

    def rewind(self, snap) -> None:
        """Put back what ``snapshot`` copied (a replay trying another start-up state)."""
        robot, r, progress = snap
        self._robots[robot] = dataclasses.replace(r)
        if progress is not None:
            self.coordinator.progress = dict(progress)

    def late_bound(self, robot: str, now_ns: int) -> tuple[float, float | None]:
        """Proven lower bounds at decider time now_ns on the robot's distance to everything else and to its own links,
        from its newest good Closest and how far anything can have moved since: (distance, self distance or None).

        Since that Closest's stamp t0 (``tau`` = now - t0 on the clock shared with the controller; with no shared
        clock, now - its arrival plus one cycle) the robot's bodies moved at most (v + a*tau)*tau, with v its
        ``max_speed`` then and a the policy's ``late_accel`` (the fastest a robot's points speed up); each other
        robot at most (v' + a'*span)*tau with v' from its own newest good Closest and span the time from that one's
        stamp to the farther end of [t0, now]; a dynamic obstacle at its scripted peak speed. Unknown speeds give
        -inf. Own links close at most at (w + a*tau)*tau with w its ``max_self_speed``, else at twice its own motion.
        """
        r = self._robot(robot)
        g = r.good
        if g is None or g.max_speed is None:
            return -math.inf, None
        tau = self._since(r, now_ns)
        a = self.spec.late_accel
        own = (g.max_speed + a * tau) * tau
        other = self.obstacle_speed * tau
        for o in self._robots.values():
            if o is r:
                continue
            if o.good is None or o.good.max_speed is None:
                return -math.inf, None
            span = max(self._since(o, now_ns), abs(tau - self._since(o, now_ns)))
            other = max(other, (o.good.max_speed + a * span) * tau)
        d = g.distance - own - other
        # own pairs close at their max_self_speed (the joints between them), or at most twice the robot's motion
        closing = own * 2.0 if g.max_self_speed is None else (g.max_self_speed + a * tau) * tau
        if g.self_pair is not None:
            s = g.self_pair.distance - closing
        else:  # every own pair was beyond the self horizon (or self-collision is off for the robot)
            s = self_horizon(self.spec) - closing if self.cell.robot(robot).self_check else None
        return d, s

    def self_zone(self, robot: str, closing: float) -> float:
        """Upper bound of the self-collision zone for a pair of the robot's own links closing at ``closing`` m/s.

        self_d_max, or more: self_d_min plus what the pair closes while the loop reacts and the controller
        takes the override down (reaction_time + self_slow_time) and while the robot brakes (jerk-limited
        stopping distance). Without the time term the zone would shrink the override faster than a
        controller can follow. Never beyond the engine's self horizon, where own pairs are not measured.
        """
        s, r = self.spec, self._robot(robot)
        stop = braking_d_max(closing, r.brake_decel, r.brake_jerk, s.reaction_time + s.self_slow_time, 0.0, 0.0, math.inf)
        return min(max(s.self_d_max, s.self_d_min + stop), self_horizon(s))

    def d_max_for(self, msg: Closest, now_ns: int | None = None) -> float:
        """The warning zone's upper bound for this Closest under the decider's policy.

        ``now_ns``: when it is decided on; the data's age then (now - its joint stamp, on a clock shared with
        the controller's) adds to the reaction time of policy 2, so a slower network widens the zone.
        """
        s = self.spec
        if self.policy == "constant":
            return s.d_max
        r = self._robot(msg.robot)
        # The link's speed, whatever its direction: stopping distance depends on speed, and a
        # tangential motion can turn toward the obstacle within the stop.
        vx, vy, vz = msg.point_velocity
        v = max(msg.link_speed, math.sqrt(vx * vx + vy * vy + vz * vz))
        if self.policy == "adaptive":
            age = max(now_ns - msg.stamp_ns, 0) / _NS if now_ns is not None else 0.0
            return braking_d_max(v, r.brake_decel, r.brake_jerk, s.reaction_time + age, s.cushion, s.d_bar, s.d_max)
        a = abs(msg.link_accel) if abs(msg.link_accel) >= _MIN_MEASURED else r.brake_decel
        j = abs(msg.link_jerk) if abs(msg.link_jerk) >= _MIN_MEASURED else r.brake_jerk
        return paper_d_max(v, a, j, s.d_bar, s.d_max)

    # --- laws ----------------------------------------------------------------------

    def _reduce(self, v: float, ratio: float, dt: float, last_ratio: float | None) -> float:
        if self.law == "rate_independent":
            if last_ratio is not None:
                # Approaching at both ends of the interval: its ratio is the geometric mean of the two
                # (the trapezoid rule of the continuous law), so a slow decider matches a fast one.
                ratio = math.sqrt(last_ratio * ratio)
            return v * ratio ** (max(dt, 0.0) / self.spec.t_ref)
        if self.law == "paper":
            return v * ratio
        return min(ratio, v + self.linear_rate * self._recovery_dt(dt))

    def _recover(self, v: float, dt: float, last_ratio: float | None) -> float:
        if self.law == "rate_independent":
            if last_ratio is not None:
                # The interval since the last approaching sample is not known to be receding: it keeps that
                # sample's reduction, and recovery counts from here. Without this a slow decider would credit
                # a whole (long) cycle of recovery to time spent approaching, and drift from a fast one.
                return v * last_ratio ** (max(dt, 0.0) / self.spec.t_ref)
            g = self.spec.recovery ** (self._recovery_dt(dt) / self.spec.t_ref)
            return min(1.0, max(v, RECOVERY_FLOOR) * g) if g > 1.0 else v
        if self.law == "paper":
            return min(1.0, max(v, RECOVERY_FLOOR) * self.spec.recovery) if self.spec.recovery > 1.0 else v
        return min(1.0, v + self.linear_rate * self._recovery_dt(dt))

    def _recovery_dt(self, dt: float) -> float:
        # A gap in the stamps is time we know nothing about: it never earns more than one deadline of recovery.
        return min(max(dt, 0.0), self.deadline_s)

    # --- helpers -------------------------------------------------------------------

    def _robot(self, robot: str) -> _Robot:
        r = self._robots.get(robot)
        if r is None:
            raise ValueError(f"cell {self.cell.name!r} has no robot {robot!r}")
        return r

    def _begin(self, now_ns: int) -> None:
        if self.start_ns is None:
            self.start_ns = now_ns

    def _since(self, r: _Robot, now_ns: int) -> float:
        """Seconds from the stamp of the robot's newest good Closest to now_ns (with no shared clock: from its arrival, plus one cycle)."""
        if self.max_age_ns:
            return max(now_ns - r.good.stamp_ns, 0) / _NS
        return (max(now_ns - r.good_ns, 0) + self.period_ns) / _NS

    def _bounded(self, r: _Robot, now_ns: int) -> bool:
        """Whether a robot's missing or incomplete data may be decided on the motion bound: it is moving freely (not
        held), its newest good data is younger than the late deadline, and every speed the bound needs is known
        (else it is held at the deadline, as without a bound)."""
        if r.hold_kind is not None or r.good is None or now_ns - r.good_ns > self.late_deadline_ns:
            return False
        known = (o.good is not None and o.good.max_speed is not None for o in self._robots.values())
        return math.isfinite(self.obstacle_speed) and all(known)

    def _late(self, r: _Robot, reason: str, now_ns: int) -> Override:
        """Decide on late_bound: HOLD when it reaches d_min (or self_d_min), else eq. (1) as if approaching. The
        override never rises on it."""
        g = r.good
        d, s = self.late_bound(r.id, now_ns)
        d_min, d_max = self.spec.d_min, self.d_max_for(g, now_ns)
        r.distance, r.d_min, r.d_max, r.approaching, r.cause = max(d, 0.0), d_min, float(d_max), True, g.other
        hold = d <= d_min
        ratio = zone_ratio(d, d_min, d_max) if d < d_max else 1.0
        if s is not None:
            s_min = self.spec.self_d_min
            s_max = self.self_zone(r.id, max(g.self_pair.approach_speed, 0.0) if g.self_pair is not None else 0.0)
            if s <= s_min and not hold:
                hold = True
                r.distance, r.d_min, r.d_max = max(s, 0.0), s_min, float(s_max)
                r.cause = g.self_pair.other if g.self_pair is not None else f"{r.id}:self"
            elif s < s_max:
                ratio = min(ratio, zone_ratio(s, s_min, s_max))
        if hold:
            return self._fault(r, reason, now_ns)
        if ratio < 1.0:
            dt = (now_ns - r.last_out_ns) / _NS if r.last_out_ns is not None else self.period_s
            r.value = min(r.value, self._reduce(r.value, ratio, max(dt, 0.0), None))
        r.warning_ratio = None
        return self._emit(r, reason, now_ns)

    def _fault(self, r: _Robot, reason: str, now_ns: int) -> Override:
        r.warning_ratio = None
        if r.hold_kind is None:
            r.hold_kind = "fault"
            r.before_fault = r.value
        r.value = 0.0
        return self._emit(r, reason, now_ns)

    def _emit(self, r: _Robot, reason: str, now_ns: int) -> Override:
        r.reason = reason
        r.last_out_ns = now_ns
        held = r.hold_kind is not None
        value = 0.0 if held else min(max(r.value, 0.0), 1.0)
        return Override(
            cell=self.cell.name, robot=r.id, cycle=r.cycle, stamp_ns=now_ns, value=value, hold=held,
            policy=self.policy, law=self.law, distance=r.distance, d_min=r.d_min or self.spec.d_min, d_max=r.d_max,
            approaching=r.approaching, reason=reason, cause=r.cause,
        )
