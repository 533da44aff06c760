"""Pure gateway logic: JPOS replies to one CellJoints a cycle, override checks and deadlines, commands and their ACKs."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, replace

from protocol import ascii as A
from protocol import keys
from protocol.errors import ProtocolError
from protocol.messages import CellJoints, ControllerCommand, JointState, Override, decode
from services.common.cell import Cell

# Rejection kinds, for counting and for one stderr line each.
REJECT_KINDS = ("key", "malformed", "range", "cell", "robot", "decider", "future", "stale")
# Another decider is followed only once the one followed has been silent this long (a decider restarted comes
# back as a new instance after a few seconds); overrides from a second one while the first speaks hold every
# robot until the second has been silent as long.
FOLLOW_NS = 1_000_000_000


@dataclass
class Command:
    """One command to a robot's controller (one or two request lines), reported once all are answered."""

    robot: str
    requests: tuple[A.Request, ...]
    value: float
    hold: bool
    reason: str
    override_cycle: int
    cycle: int
    sent_ns: int
    latency_ns: int
    waiting: int = 0
    acked: bool = True
    errors: list[str] = field(default_factory=list)


@dataclass
class _Pending:
    seq: int
    verb: str  # the request's VERB, e.g. "JPOS?" or "OVR"
    sent_ns: int
    command: Command | None = None


@dataclass
class _Robot:
    id: str
    joints: int
    latest: Override | None = None  # newest accepted override
    last_cycle: int = -1  # highest accepted override cycle: anything older is stale
    sent_hold: bool | None = None  # what the controller was last told; None = unknown
    sent_percent: float | None = None
    retry_cycle: int = -1  # after a refused command, retry from this cycle on (not every loop pass)
    prev: tuple[int, tuple[float, ...]] | None = None  # (controller stamp, positions) of the last sample


@dataclass
class Rejection:
    kind: str
    robot: str | None
    message: str


@dataclass
class LineResult:
    """What one reply line produced: the cycle's joints to publish, finished commands, a note, or a fault."""

    joints: CellJoints | None = None  # every robot's JointState of the cycle a JPOS reply made
    commands: list[ControllerCommand] = field(default_factory=list)
    note: str | None = None  # worth a (rate-limited) log line; the connection stays
    fault: str | None = None  # the controller broke the protocol: drop the connection


class Gateway:
    """The gateway's state between controller replies and Zenoh overrides; every method takes now_ns."""

    def __init__(self, cell: Cell, *, period_ns: int, deadline_cycles: int = 5, reply_timeout_ns: int = 250_000_000):
        if period_ns <= 0:
            raise ValueError("period must be > 0")
        if deadline_cycles < 1:
            raise ValueError("deadline must be at least one cycle")
        self.cell = cell.name
        self.period_ns = period_ns
        self.deadline_cycles = deadline_cycles
        self.deadline_ns = deadline_cycles * period_ns
        self.reply_timeout_ns = reply_timeout_ns
        self.robots = {r.id: _Robot(r.id, len(r.joints)) for r in cell.robots}
        self.cycle = -1  # last published cycle
        self.seq = 0
        self.pending: deque[_Pending] = deque()
        self.connected = False
        self.connections = 0
        self.min_cycle = 0  # overrides for earlier cycles were decided before the latest reconnection
        self.epoch: tuple[int, int] | None = None  # (cycle, now) of the first cycle of this connection
        self.received: dict[int, int] = {}  # cycle -> received_ns, for the command latency
        self.rejected: dict[str, int] = {k: 0 for k in REJECT_KINDS}
        self.rejected_total = 0
        self.polls = 0
        self.skipped_polls = 0
        self.poll_rtts: deque[int] = deque(maxlen=20_000)  # JPOS? sent -> JPOS received, ns
        self.decider: str | None = None  # the decider instance followed (Override.decider)
        self.decider_heard_ns = 0
        self.rival: str | None = None  # the other decider last heard while following one
        self.rival_until_ns = 0  # every robot is held until then: two deciders

    # --- connection ------------------------------------------------------------

    def on_connected(self, now_ns: int) -> list[A.Request]:
        """A new controller connection; after a reconnection every robot is held until fresh overrides."""
        self.connected = True
        self.connections += 1
        self.pending.clear()
        self.epoch = None
        out: list[A.Request] = []
        for r in self.robots.values():
            r.prev = None  # the controller may have restarted with another clock
            r.sent_hold = r.sent_percent = None
            r.retry_cycle = -1
        if self.connections > 1:
            self.min_cycle = self.cycle + 1
            for r in self.robots.values():
                r.latest = None
                out += self._command(r, (A.HoldCommand(0, r.id),), 0.0, True, "reconnect", -1, now_ns)
        return out

    def on_disconnected(self, now_ns: int) -> list[ControllerCommand]:
        """The connection is gone: commands still waiting are reported as not acknowledged."""
        self.connected = False
        self.epoch = None
        done: list[ControllerCommand] = []
        seen = set()
        for p in self.pending:
            c = p.command
            if c is not None and id(c) not in seen:
                seen.add(id(c))
                c.acked = False
                c.errors.append("connection lost")
                done.append(self._report(c, now_ns))
                self._forget_sent(self.robots[c.robot])
        self.pending.clear()
        return done

    def overdue(self, now_ns: int) -> bool:
        """True when the oldest request has waited longer than the reply timeout."""
        return bool(self.pending) and now_ns - self.pending[0].sent_ns > self.reply_timeout_ns

    # --- polling ---------------------------------------------------------------

    @property
    def polling(self) -> bool:
        """A JPOS? is waiting for its answer."""
        return any(p.verb == A.JointRequest.VERB for p in self.pending)

    def poll(self, now_ns: int) -> A.JointRequest | None:
        """The JPOS? request for this cycle, or None while the previous poll is still unanswered."""
        if not self.connected:
            return None
        if self.polling:
            self.skipped_polls += 1
            return None
        req = A.JointRequest(self._next_seq())
        self.pending.append(_Pending(req.seq, req.VERB, now_ns))
        self.polls += 1
        return req

    def on_line(self, line: bytes | A.AsciiError, now_ns: int) -> LineResult:
        """One line from the controller, matched against the oldest unanswered request."""
        if isinstance(line, A.AsciiError):
            return LineResult(fault=f"unusable reply line: {line}")
        try:
            reply = A.parse_reply(line)
        except A.AsciiError as e:
            return LineResult(fault=f"unreadable reply ({e})")
        if not self.pending:
            return LineResult(fault=f"reply with seq {reply.seq} to no request")
        head = self.pending[0]
        if reply.seq is not None and reply.seq != head.seq:
            return LineResult(fault=f"reply with seq {reply.seq} while waiting for {head.seq}")
        self.pending.popleft()
        if head.verb == A.JointRequest.VERB:
            self.poll_rtts.append(now_ns - head.sent_ns)
            if isinstance(reply, A.JointReply):
                return self._joints(reply, now_ns)
            if isinstance(reply, A.ErrorReply):
                return LineResult(note=f"controller refused JPOS?: {reply.code} {reply.message}")
            return LineResult(fault=f"{reply.verb} answer to JPOS?")
        c = head.command
        res = LineResult()
        if isinstance(reply, A.Ack) and reply.verb == head.verb:
            pass
        elif isinstance(reply, A.ErrorReply):
            c.acked = False
            c.errors.append(f"{head.verb}: {reply.code} {reply.message}")
            res.note = f"controller refused {head.verb} for {c.robot}: {reply.code} {reply.message}"
        else:
            return LineResult(fault=f"{type(reply).__name__} answer to {head.verb}")
        c.waiting -= 1
        if c.waiting == 0:
            if not c.acked:
                r = self.robots[c.robot]
                self._forget_sent(r)
                r.retry_cycle = self.cycle + 1
            res.commands.append(self._report(c, now_ns))
        return res

    def _joints(self, reply: A.JointReply, now_ns: int) -> LineResult:
        blocks = {b.robot: b for b in reply.robots}
        for r in self.robots.values():
            b = blocks.get(r.id)
            if b is None:
                return LineResult(note=f"controller reply has no robot {r.id}: cycle skipped")
            if len(b.positions) != r.joints:
                return LineResult(note=f"controller reply has {len(b.positions)} joints for {r.id}, the cell {r.joints}: cycle skipped")
        self.cycle += 1
        cycle = self.cycle
        if self.epoch is None:
            self.epoch = (cycle, now_ns)
        self.received[cycle] = now_ns
        self.received.pop(cycle - 4 * self.deadline_cycles - 64, None)
        out = []
        for r in self.robots.values():
            b = blocks[r.id]
            vel = b.velocities
            if vel is None:
                vel = self._differentiate(r, reply.time_ns, b.positions)
            r.prev = (reply.time_ns, b.positions)
            out.append(
                JointState(
                    cell=self.cell,
                    robot=r.id,
                    cycle=cycle,
                    stamp_ns=reply.time_ns,
                    received_ns=now_ns,
                    positions=b.positions,
                    velocities=vel,
                    override=min(max(b.override_percent / 100.0, 0.0), 1.0),
                    state=b.state,
                )
            )
        return LineResult(joints=CellJoints(cell=self.cell, cycle=cycle, robots=tuple(out)))

    def _differentiate(self, r: _Robot, stamp_ns: int, q: tuple[float, ...]) -> tuple[float, ...]:
        if r.prev is not None:
            t0, q0 = r.prev
            dt = (stamp_ns - t0) / 1e9
            # Across a long gap a difference is an average, not a velocity; zero says "unknown".
            if 0 < dt <= 10 * self.period_ns / 1e9:
                return tuple((a - b) / dt for a, b in zip(q, q0))
        return (0.0,) * len(q)

    # --- overrides -------------------------------------------------------------

    def offer(self, key: str, payload: bytes, now_ns: int) -> Rejection | None:
        """An override sample from Zenoh: accepted as the robot's newest, or rejected and counted."""
        try:
            k = keys.parse(key)
        except ProtocolError as e:
            return self._reject("key", None, str(e))
        if k.kind != "override":
            return self._reject("key", None, f"{key!r} is not an override key")
        robot = k.robot
        try:
            ov = decode(payload, Override)
        except ProtocolError as e:
            kind = "range" if "$.value" in str(e) else "malformed"
            return self._reject(kind, robot, str(e))
        if k.cell != self.cell or ov.cell != self.cell:
            return self._reject("cell", robot, f"override for cell {ov.cell!r} on {key!r}; this gateway serves {self.cell!r}")
        r = self.robots.get(robot)
        if r is None or ov.robot != robot:
            return self._reject("robot", robot, f"override for robot {ov.robot!r} on {key!r}")
        if self.decider is None or (ov.decider != self.decider and now_ns - self.decider_heard_ns > FOLLOW_NS):
            self.decider = ov.decider  # the first, or the one before went silent (a decider restarted)
        if ov.decider != self.decider:
            self.rival, self.rival_until_ns = ov.decider, now_ns + FOLLOW_NS
            return self._reject("decider", robot, f"two deciders: an override from {ov.decider!r} while following {self.decider!r}; "
                                                  f"every robot held until only one speaks")
        self.decider_heard_ns = now_ns
        if not 0.0 <= ov.value <= 1.0:
            return self._reject("range", robot, f"value {ov.value} outside [0, 1]")
        if ov.cycle > self.cycle:
            # No joints of that cycle exist yet, so nothing can have decided it; accepting it
            # would also keep the robot "fresh" with no decider behind it.
            return self._reject("future", robot, f"override for cycle {ov.cycle}, newest joints are cycle {self.cycle}")
        if ov.cycle < r.last_cycle or ov.cycle < self.min_cycle:
            newest = max(r.last_cycle, self.min_cycle - 1)
            return self._reject("stale", robot, f"override for cycle {ov.cycle} after cycle {newest}")
        r.latest = ov
        r.last_cycle = ov.cycle
        return None

    def _reject(self, kind: str, robot: str | None, message: str) -> Rejection:
        self.rejected[kind] += 1
        self.rejected_total += 1
        return Rejection(kind, robot, message)

    # --- commands --------------------------------------------------------------

    def decide(self, now_ns: int) -> list[A.Request]:
        """Requests to send now so that each controller follows its newest fresh override, or holds."""
        if not self.connected:
            return []
        out: list[A.Request] = []
        for r in self.robots.values():
            if self.cycle < r.retry_cycle:
                continue
            ov = r.latest if r.latest is not None and r.latest.cycle >= self.min_cycle else None
            if now_ns < self.rival_until_ns:
                hold, percent, reason, ov_cycle = True, 0.0, "two deciders", -1
            elif ov is not None and self._fresh(ov, now_ns):
                hold, percent, reason, ov_cycle = ov.hold, 0.0 if ov.hold else ov.value * 100.0, "override", ov.cycle
            else:
                if ov is None:
                    # Start-up: an absent override counts as one for the connection's first cycle.
                    if self.epoch is None:
                        continue
                    c0, t0 = self.epoch
                    if c0 >= self.cycle - self.deadline_cycles and now_ns - t0 <= self.deadline_ns:
                        continue
                hold, percent, reason, ov_cycle = True, 0.0, "deadline", -1
            if hold:
                if r.sent_hold is not True:
                    out += self._command(r, (A.HoldCommand(0, r.id),), 0.0, True, reason, ov_cycle, now_ns)
            elif r.sent_hold is not False:
                # The target goes first, so the robot never resumes at an older, higher override.
                reqs = (A.OverrideCommand(0, r.id, percent), A.ResumeCommand(0, r.id))
                out += self._command(r, reqs, percent / 100.0, False, reason, ov_cycle, now_ns)
            elif r.sent_percent != percent:
                out += self._command(r, (A.OverrideCommand(0, r.id, percent),), percent / 100.0, False, reason, ov_cycle, now_ns)
        return out

    def _fresh(self, ov: Override, now_ns: int) -> bool:
        # Recent enough in cycles, and its joints are recent enough in time: when polling slows
        # down, cycles alone would let an old decision stand (it also implies a recent arrival).
        basis = self.received.get(ov.cycle)
        return ov.cycle >= self.cycle - self.deadline_cycles and basis is not None and now_ns - basis <= self.deadline_ns

    def _command(self, r: _Robot, reqs, value: float, hold: bool, reason: str, ov_cycle: int, now_ns: int) -> list[A.Request]:
        received = self.received.get(ov_cycle) if ov_cycle >= 0 else None
        c = Command(
            robot=r.id,
            requests=(),
            value=value,
            hold=hold,
            reason=reason,
            override_cycle=ov_cycle,
            cycle=max(self.cycle, 0),
            sent_ns=now_ns,
            latency_ns=max(now_ns - received, 0) if received is not None else 0,
        )
        out = []
        for q in reqs:
            q = replace(q, seq=self._next_seq())
            out.append(q)
            self.pending.append(_Pending(q.seq, q.VERB, now_ns, c))
        c.requests = tuple(out)
        c.waiting = len(out)
        if hold:
            r.sent_hold = True
        else:
            r.sent_hold = False
            r.sent_percent = value * 100.0
        return out

    def _report(self, c: Command, now_ns: int) -> ControllerCommand:
        return ControllerCommand(
            cell=self.cell,
            robot=c.robot,
            cycle=c.cycle,
            stamp_ns=c.sent_ns,
            override_cycle=c.override_cycle,
            value=min(max(c.value, 0.0), 1.0),
            hold=c.hold,
            reason=c.reason,
            acked=c.acked,
            rtt_ns=max(now_ns - c.sent_ns, 0),
            latency_ns=c.latency_ns,
            rejected=self.rejected_total,
        )

    def summary(self) -> str:
        """One line of totals for the log when the gateway stops."""
        rtts = sorted(self.poll_rtts)
        if rtts:
            p50, p99 = rtts[len(rtts) // 2] / 1e6, rtts[min(len(rtts) - 1, int(len(rtts) * 0.99))] / 1e6
            rtt = f"poll rtt p50 {p50:.3f} ms p99 {p99:.3f} ms over the last {len(rtts)}"
        else:
            rtt = "no poll answered"
        return (
            f"{self.cycle + 1} cycles, {self.polls} polls, {self.skipped_polls} skipped, {rtt}; "
            f"{self.connections} connections; {self.rejected_total} overrides rejected"
        )

    @staticmethod
    def _forget_sent(r: _Robot) -> None:
        r.sent_hold = r.sent_percent = None

    def _next_seq(self) -> int:
        self.seq += 1
        return self.seq

