"""Monitor without a clock: samples folded into a view model of the cell, and a pure text rendering of it."""

from __future__ import annotations

from collections import Counter, OrderedDict, deque
from dataclasses import dataclass, field, replace

from protocol import keys
from protocol.errors import ProtocolError
from protocol.messages import TYPE_OF_KIND, decode
from services.decider.core import explain

STALE_NS = 500_000_000  # data older than this is shown as stale
RATE_WINDOW_NS = 1_000_000_000
LOOP_HISTORY = 1024  # joint arrivals kept per robot to pair with the override of the same cycle
COUNT_ONLY = frozenset({"sim_truth", "obstacle_pose"})  # counted, not decoded: nothing in the view shows them


@dataclass(frozen=True)
class RobotView:
    """What the monitor knows about one robot; None where nothing arrived yet."""

    robot: str
    cycle: int | None = None
    state: str | None = None  # controller state from JointState
    applied: float | None = None  # override the controller applies (0..1)
    joints_ns: int | None = None  # arrival of the last JointState
    rate_hz: float = 0.0  # JointState rate over the last second
    distance: float | None = None
    link: str | None = None
    other: str | None = None
    complete: bool | None = None
    approach_speed: float | None = None
    closest_cycle: int | None = None
    closest_ns: int | None = None
    shards: int = 0  # distinct shards that reported within the last second
    value: float | None = None  # decided override
    hold: bool | None = None
    reason: str | None = None
    cause: str | None = None
    d_min: float | None = None
    d_max: float | None = None
    override_cycle: int | None = None
    override_ns: int | None = None
    loop_ns: int | None = None  # JointState of cycle c arrived here -> Override of cycle c arrived here
    command_latency_ns: int | None = None  # gateway: joints of the override's cycle received -> command sent
    command_value: float | None = None
    command_hold: bool | None = None
    command_reason: str | None = None
    command_acked: bool | None = None


@dataclass(frozen=True)
class View:
    cell: str
    now_ns: int
    robots: tuple[RobotView, ...]
    alive: dict[str, int]  # service -> live instances
    rates: dict[str, float]  # key kind -> messages/s over the last second
    received: int
    bad: int
    last_problem: str | None


class _Rate:
    """Arrival times within the window, for a rate that needs no timer."""

    __slots__ = ("times",)

    def __init__(self):
        self.times: deque[int] = deque()

    def add(self, now_ns: int) -> None:
        self.times.append(now_ns)
        self._trim(now_ns)

    def _trim(self, now_ns: int) -> None:
        t = self.times
        while t and t[0] <= now_ns - RATE_WINDOW_NS:
            t.popleft()

    def per_s(self, now_ns: int) -> float:
        n = sum(1 for x in self.times if x > now_ns - RATE_WINDOW_NS)
        return n * 1e9 / RATE_WINDOW_NS


@dataclass
class _Robot:
    view: RobotView
    rate: _Rate = field(default_factory=_Rate)
    joint_arrivals: OrderedDict = field(default_factory=OrderedDict)  # cycle -> arrival ns
    shard_seen: dict = field(default_factory=dict)  # shard -> arrival ns


class MonitorState:
    """Folds samples and liveliness changes into the view; every method takes the time it happens at.

    :param cell: the cell name; samples of other cells are ignored.
    :param robots: robots to list first (from the cell file), in order; others appear as they are seen.
    """

    def __init__(self, cell: str, robots: tuple[str, ...] = ()):
        self.cell = cell
        self._robots: dict[str, _Robot] = {r: _Robot(RobotView(r)) for r in robots}
        self._alive: dict[str, str] = {}  # key -> service
        self._rates: dict[str, _Rate] = {}
        self._kinds: dict[str, keys.Key | None] = {}
        self.received = 0
        self.bad = 0
        self.last_problem: str | None = None

    def robot(self, rid: str) -> _Robot:
        r = self._robots.get(rid)
        if r is None:
            r = self._robots[rid] = _Robot(RobotView(rid))
        return r

    def _key(self, key: str) -> keys.Key | None:
        if key not in self._kinds:
            try:
                k = keys.parse(key)
            except ProtocolError:
                k = None
            self._kinds[key] = k if k is not None and k.cell == self.cell else None
        return self._kinds[key]

    def on_sample(self, key: str, payload: bytes, now_ns: int) -> str | None:
        """Take one sample; returns the problem with it, if any (it is counted and otherwise ignored)."""
        k = self._key(key)
        if k is None:
            return None
        self.received += 1
        rate = self._rates.get(k.kind)
        if rate is None:
            rate = self._rates[k.kind] = _Rate()
        rate.add(now_ns)
        cls = TYPE_OF_KIND.get(k.kind)
        if cls is None or k.kind in COUNT_ONLY:
            return None
        try:
            msg = decode(payload, cls)
        except ProtocolError as exc:
            self.bad += 1
            self.last_problem = f"{key}: {exc}"
            return self.last_problem
        if k.kind == "joints":
            for js in msg.robots:  # every robot's joints of the cycle in one message
                r = self.robot(js.robot)
                r.rate.add(now_ns)
                r.joint_arrivals[js.cycle] = now_ns
                while len(r.joint_arrivals) > LOOP_HISTORY:
                    r.joint_arrivals.popitem(last=False)
                r.view = replace(r.view, cycle=js.cycle, state=js.state, applied=js.override, joints_ns=now_ns)
            return None
        r = self.robot(k.robot)
        v = r.view
        if k.kind == "closest":
            r.view = replace(v, distance=msg.distance, link=msg.link, other=msg.other, complete=msg.complete,
                             approach_speed=msg.approach_speed, closest_cycle=msg.cycle, closest_ns=now_ns)
        elif k.kind == "distance":
            r.shard_seen[k.shard] = now_ns
        elif k.kind == "override":
            seen = r.joint_arrivals.get(msg.cycle)
            loop = now_ns - seen if seen is not None else v.loop_ns
            r.view = replace(v, value=msg.value, hold=msg.hold, reason=msg.reason, cause=msg.cause, d_min=msg.d_min, d_max=msg.d_max,
                             override_cycle=msg.cycle, override_ns=now_ns, loop_ns=loop)
        elif k.kind == "command":
            r.view = replace(v, command_value=msg.value, command_hold=msg.hold, command_reason=msg.reason,
                             command_acked=msg.acked, command_latency_ns=msg.latency_ns if msg.latency_ns else v.command_latency_ns)
        return None

    def on_alive(self, key: str, alive: bool, now_ns: int) -> None:
        k = self._key(key)
        if k is None or k.kind != "alive":
            return
        if alive:
            self._alive[key] = k.service
        else:
            self._alive.pop(key, None)

    def view(self, now_ns: int) -> View:
        robots = []
        for r in self._robots.values():
            shards = sum(1 for t in r.shard_seen.values() if t > now_ns - RATE_WINDOW_NS)
            robots.append(replace(r.view, rate_hz=r.rate.per_s(now_ns), shards=shards))
        return View(
            cell=self.cell,
            now_ns=now_ns,
            robots=tuple(robots),
            alive=dict(sorted(Counter(self._alive.values()).items())),
            rates={k: v.per_s(now_ns) for k, v in sorted(self._rates.items())},
            received=self.received,
            bad=self.bad,
            last_problem=self.last_problem,
        )


# ----------------------------------------------------------------------------- rendering

_COLUMNS = ("ROBOT", "CYCLE", "STATE", "APPLIED", "DIST", "CLOSEST", "D_MAX", "OVERRIDE", "LOOP", "CMD", "RATE")


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{x * 100:.0f}%"


def _ms(ns: int | None) -> str:
    return "-" if ns is None else f"{ns / 1e6:.1f}ms"


def _age(ns: int | None, now_ns: int) -> str | None:
    """None when fresh, else how old."""
    if ns is None or now_ns - ns <= STALE_NS:
        return None
    return f"{(now_ns - ns) / 1e9:.1f}s old"


def _row(v: RobotView, now_ns: int) -> tuple[str, ...]:
    state = v.state or "-"
    if v.joints_ns is None:
        state = "no data"
    elif (old := _age(v.joints_ns, now_ns)) is not None:
        state = f"{state} ({old})"
    if v.distance is None:
        dist, closest = "-", "-"
    else:
        dist = f"{v.distance:.3f}m"
        closest = f"{v.link} -> {v.other}"
        if v.complete is False:
            closest += " (incomplete)"
        if v.approach_speed is not None and v.approach_speed > 0:
            closest += f" approaching {v.approach_speed:.2f}m/s"
        if (old := _age(v.closest_ns, now_ns)) is not None:
            dist += f" ({old})"
    if v.shards:
        closest += f" [{v.shards} shard{'s' if v.shards > 1 else ''}]"
    if v.value is None:
        decided = "-"
    else:
        decided = ("HOLD" if v.hold else _pct(v.value)) + f" {explain(v.reason or '', v.cause or '', v.hold)}"
        if (old := _age(v.override_ns, now_ns)) is not None:
            decided += f" ({old})"
    dmax = "-" if v.d_max is None else f"{v.d_max:.2f}"
    return (v.robot, "-" if v.cycle is None else str(v.cycle), state, _pct(v.applied), dist, closest, dmax, decided,
            _ms(v.loop_ns), _ms(v.command_latency_ns), f"{v.rate_hz:.0f}/s")


def render(view: View, clock_text: str = "") -> list[str]:
    """The view as plain text lines: a header, one row per robot, the live services and the traffic."""
    rows = [_COLUMNS] + [_row(v, view.now_ns) for v in view.robots]
    widths = [max(len(r[i]) for r in rows) for i in range(len(_COLUMNS))]
    head = f"cellguard monitor  cell {view.cell}" + (f"  {clock_text}" if clock_text else "")
    lines = [head]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    alive = ", ".join(f"{s} x{n}" if n > 1 else s for s, n in view.alive.items()) or "none"
    lines.append(f"alive: {alive}")
    traffic = ", ".join(f"{k} {r:.0f}/s" for k, r in view.rates.items()) or "nothing received"
    lines.append(f"traffic: {traffic}; {view.received} messages, {view.bad} bad")
    if view.last_problem:
        lines.append(f"last problem: {view.last_problem[:200]}")
    return lines
