"""The run's pure bookkeeping: fold the messages of a run into live status and the final summary."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from protocol.messages import CellJoints, JointState, Override, SimTruth
from services.common.cell import Cell, quat_matrix
from services.common.program import trajectory
from services.decider.core import TICK_REASONS, explain


@dataclass
class SafetyCost:
    """What avoidance cost one robot, folded from its joint states in stamp order: controller time held (stopped
    or stopping) and slowed (running below 100 %) while its program ran, and the program's time."""

    run_ns: int | None = None  # controller time it first ran
    done_ns: int | None = None  # controller time it finished
    held_ns: int = 0
    slowed_ns: int = 0
    _last: tuple | None = None  # (stamp, state, override) of the newest joint state

    def add(self, stamp_ns: int, state: str, override: float) -> None:
        last = self._last
        if last is not None and stamp_ns <= last[0]:
            return
        if last is not None and self.run_ns is not None and self.done_ns is None:
            dt = stamp_ns - last[0]
            if last[1] in ("HOLD", "STOPPING"):
                self.held_ns += dt
            elif last[2] < 0.999:
                self.slowed_ns += dt
        if state == "RUN" and self.run_ns is None:
            self.run_ns = stamp_ns
        if state == "DONE" and self.done_ns is None:
            self.done_ns = stamp_ns
        self._last = (stamp_ns, state, override)

    @property
    def program_s(self) -> float | None:
        return None if self.done_ns is None or self.run_ns is None else (self.done_ns - self.run_ns) / 1e9


@dataclass
class RobotStatus:
    state: str = "?"
    override_applied: float | None = None
    distance: float | None = None  # the distance the newest Override decided on
    decided: float | None = None
    hold: bool = False
    holds: int = 0
    min_override: float = 1.0
    reason: str = ""
    cause: str = ""
    cost: SafetyCost = field(default_factory=SafetyCost)
    holds_why: dict = field(default_factory=dict)  # explanation -> Overrides that held for it
    # holds for late or missing data (incomplete, stale, deadline) that began while the last distance decided on
    # was beyond d_max: nothing was near, the robot stopped for the data alone
    nuisance_holds: int = 0
    clear: bool = False  # the last distance decided on (a decision on data) was beyond its d_max

@dataclass
class RunLog:
    """Everything the summary needs, folded message by message."""

    cell: Cell
    robots: dict[str, RobotStatus] = field(default_factory=dict)
    truth: list = field(default_factory=list)  # (stamp_ns, joints per robot, obstacle poses)
    truth_ticks: list = field(default_factory=list)  # the simulator's tick number of each
    causes: dict = field(default_factory=dict)
    latencies_ns: list = field(default_factory=list)  # per Override: its arrival - the gateway's receipt of its cycle's joints
    received: dict = field(default_factory=dict)  # cycle -> received_ns of its joints
    cycles: set = field(default_factory=set)
    first_cycle: int | None = None
    last_cycle: int | None = None
    cpu_percent: dict = field(default_factory=dict)  # process -> its CPU over the run, % of one core (the launcher's reading)

    def __post_init__(self):
        self.robots = {r.id: RobotStatus() for r in self.cell.robots}

    def on_cell_joints(self, m: CellJoints) -> None:
        """A cycle's joints of every robot: each folded as its own JointState."""
        for js in m.robots:
            self.on_joints(js)

    def on_joints(self, m: JointState) -> None:
        r = self.robots.get(m.robot)
        if r is None:
            return
        self.first_cycle = m.cycle if self.first_cycle is None else min(self.first_cycle, m.cycle)
        self.last_cycle = m.cycle if self.last_cycle is None else max(self.last_cycle, m.cycle)
        self.cycles.add(m.cycle)
        self.received.setdefault(m.cycle, m.received_ns)
        if len(self.received) > 4096:
            for c in sorted(self.received)[:1024]:
                del self.received[c]
        r.cost.add(m.stamp_ns, m.state, m.override)
        r.state, r.override_applied = m.state, m.override

    def on_override(self, m: Override, arrival_ns: int | None = None) -> None:
        r = self.robots.get(m.robot)
        if r is None:
            return
        got = self.received.get(m.cycle)
        if arrival_ns is not None and got is not None and m.reason not in TICK_REASONS + ("command",):
            self.latencies_ns.append(arrival_ns - got)
        if m.hold and not r.hold:
            r.holds += 1
            # a "late" hold is the motion bound reaching d_min: something may be near
            if m.reason in ("incomplete", "stale", "deadline") and r.clear:
                r.nuisance_holds += 1
        if m.reason != "command" and not (m.hold and m.reason in ("incomplete", "stale", "deadline", "late")):
            r.clear = m.distance > m.d_max  # decisions on data and on the motion bound
        if m.hold and r.cost.run_ns is not None and r.cost.done_ns is None:
            why = explain(m.reason, m.cause, m.hold)
            r.holds_why[why] = r.holds_why.get(why, 0) + 1
        r.hold, r.decided, r.reason, r.cause, r.distance = m.hold, m.value, m.reason, m.cause, m.distance
        r.min_override = min(r.min_override, m.value)

    def on_truth(self, m: SimTruth) -> None:
        for t in m.ticks:
            poses = {oid: quat_matrix(pose[:3], pose[3:7]) for oid, pose in t.obstacles.items()}
            self.truth.append((t.stamp_ns, {rid: tuple(q) for rid, q in t.robots.items()}, poses))
            self.truth_ticks.append(t.tick)

    def truth_gaps(self) -> int:
        """Simulator ticks missing between the first and the last received (each would be a tick nobody judged)."""
        t = self.truth_ticks
        return sum(max(b - a - 1, 0) for a, b in zip(t, t[1:]))

    def finished(self) -> bool:
        return all(r.cost.done_ns is not None for r in self.robots.values())

    def status_line(self) -> str:
        parts = []
        for rid, r in self.robots.items():
            d = "   -   " if r.distance is None else f"{r.distance:6.3f}m"
            ov = "  -  " if r.decided is None else f"{100 * r.decided:5.1f}%"
            why = f" ({explain(r.reason, r.cause, r.hold)})" if r.hold or r.reason in ("yield", "warning") else ""
            parts.append(f"{rid}: d {d} ovr {ov} {'HOLD' if r.hold else r.state:8s}{why}")
        return f"cycle {self.last_cycle if self.last_cycle is not None else '-':>6} | " + " | ".join(parts)

    def summary(self, policy: str, avoidance: bool, true_min: dict[str, float], self_min: dict[str, float] | None = None,
                computed: int = 0) -> dict:
        lat = np.array(self.latencies_ns, dtype=float) / 1e6
        robots = {}
        for rid, r in self.robots.items():
            robots[rid] = {
                "min_true_distance": _finite(true_min.get(rid)),
                "min_self_distance": _finite((self_min or {}).get(rid)),
                "min_override": r.min_override if avoidance else 1.0,
                "holds": r.holds,
                "nuisance_holds": r.nuisance_holds,
                "finished": r.cost.done_ns is not None,
                "program_time_s": r.cost.program_s,
                "nominal_time_s": trajectory(self.cell.robot(rid)).duration,
                "held_s": r.cost.held_ns / 1e9,
                "slowed_s": r.cost.slowed_ns / 1e9,
                "holds_why": dict(sorted(r.holds_why.items(), key=lambda kv: -kv[1])),
                "waiting": None if r.cost.done_ns is not None or not r.hold else explain(r.reason, r.cause, r.hold),
            }
        return {
            "cell": self.cell.name,
            "policy": policy,
            "avoidance": avoidance,
            "cycles": len(self.cycles),
            "latency_ms": {"p50": float(np.percentile(lat, 50)) if len(lat) else None, "p99": float(np.percentile(lat, 99)) if len(lat) else None},
            "truth": {"ticks": len(self.truth_ticks), "gaps": self.truth_gaps(), "computed": computed,
                      "first": self.truth_ticks[0] if self.truth_ticks else None,  # the simulator ticks judged: first..last
                      "last": self.truth_ticks[-1] if self.truth_ticks else None},
            "cpu_percent": {k: round(v, 1) for k, v in self.cpu_percent.items()},
            "robots": robots,
        }


def _finite(x):
    return None if x is None or not math.isfinite(x) else float(x)
