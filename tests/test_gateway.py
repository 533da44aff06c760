"""Gateway: the pure core (cycles, override checks, deadlines, reconnects, ACKs) and the process against a scripted controller."""

from __future__ import annotations

import json
import socket
import time

import pytest

from conftest import TWO_ARM, free_port
from factories import override
from protocol import ascii as A
from protocol import keys
from protocol.messages import encode
from services.common.loglimit import LogLimiter
from services.gateway.core import Gateway

MS = 1_000_000
PERIOD = 4 * MS  # 250 Hz
Q5 = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6)


@pytest.fixture(scope="module")
def cell(two_arm):
    return two_arm


def key(robot="ur5", cell="two_arm"):
    return keys.override(cell, robot)


class Harness:
    """Drives a Gateway as a controller would answer it, with a fake clock."""

    def __init__(self, cell, **kw):
        self.gw = Gateway(cell, period_ns=PERIOD, **kw)
        self.now = 10**12
        self.sent: list[A.Request] = []
        self.published = []  # every JointState published, cycle by cycle
        self.cells = []  # the CellJoints they came in, one a cycle
        self.commands = []
        self.ctrl_time = 5 * 10**11
        self.positions = {"ur5": Q5, "ur10": tuple(-x for x in Q5)}
        self.velocities = True

    def connect(self):
        self.sent += self.gw.on_connected(self.now)

    def reply_line(self, req) -> bytes:
        if isinstance(req, A.JointRequest):
            blocks = tuple(
                A.RobotJoints(r, "RUN", 100.0, q, tuple(0.5 for _ in q) if self.velocities else None)
                for r, q in self.positions.items()
            )
            return A.encode_reply(A.JointReply(req.seq, self.ctrl_time, blocks))
        verb = {A.OverrideCommand: "OVR", A.HoldCommand: "HOLD", A.ResumeCommand: "RESUME"}[type(req)]
        return A.encode_reply(A.Ack(req.seq, verb))

    def answer_all(self):
        """The controller answers everything sent so far, in order."""
        out = []
        for req in self.sent:
            res = self.gw.on_line(self.reply_line(req), self.now)
            assert res.fault is None, res.fault
            if res.joints is not None:
                self.cells.append(res.joints)
                self.published += res.joints.robots
            self.commands += res.commands
            out.append(res)
        self.sent = []
        return out

    def cycle(self, offers=()):
        """One gateway cycle: poll, reply, overrides, decide; returns the requests decided."""
        self.now += PERIOD
        self.ctrl_time += PERIOD
        req = self.gw.poll(self.now)
        assert req is not None
        self.sent.append(req)
        self.answer_all()
        for k, ov in offers:
            self.gw.offer(k, encode(ov) if not isinstance(ov, bytes) else ov, self.now)
        decided = self.gw.decide(self.now)
        self.sent += decided
        self.answer_all()
        return decided


def verbs(reqs):
    return [(type(r).__name__, r.robot) for r in reqs]


# --- cycles and joint states ----------------------------------------------------


def test_one_joint_state_per_robot_per_cycle_with_consecutive_cycles(cell):
    h = Harness(cell)
    h.connect()
    for _ in range(5):
        h.cycle()
    # one CellJoints a cycle, every robot's JointState in it in the cell's order, with its cycle
    assert [(m.cell, m.cycle, [js.robot for js in m.robots]) for m in h.cells] == [("two_arm", c, ["ur5", "ur10"]) for c in range(5)]
    cycles = [js.cycle for js in h.published]
    assert cycles == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4]
    assert [js.robot for js in h.published[:2]] == ["ur5", "ur10"]
    js = h.published[-2]
    assert js.positions == Q5 and js.velocities == (0.5,) * 6
    assert js.stamp_ns == h.ctrl_time and js.received_ns == h.now
    assert js.override == 1.0 and js.state == "RUN" and js.cell == "two_arm"


def test_velocities_are_differentiated_when_the_controller_gives_none(cell):
    h = Harness(cell)
    h.velocities = False
    h.connect()
    h.cycle()
    assert h.published[0].velocities == (0.0,) * 6  # nothing to differentiate from yet
    h.positions["ur5"] = tuple(x + 0.004 for x in Q5)  # 4 mrad in 4 ms
    h.cycle()
    assert h.published[2].velocities == pytest.approx((1.0,) * 6)


def test_one_poll_at_a_time_and_protocol_faults(cell):
    h = Harness(cell)
    h.connect()
    req = h.gw.poll(h.now)
    assert h.gw.poll(h.now + PERIOD) is None and h.gw.skipped_polls == 1
    assert h.gw.on_line(b"JPOS 999 1 0\n", h.now).fault  # wrong seq
    h2 = Harness(cell)
    h2.connect()
    h2.gw.poll(h2.now)
    assert "unreadable" in h2.gw.on_line(b"JPOS banana\n", h2.now).fault
    assert Harness(cell).gw.on_line(b"ACK 1 PING\n", 0).fault  # answer to nothing
    # an ERR to JPOS? is a skipped cycle, not a broken connection
    res = h.gw.on_line(A.encode_reply(A.ErrorReply(req.seq, A.BUSY, "busy")), h.now)
    assert res.fault is None and "refused JPOS?" in res.note and h.gw.cycle == -1
    # a reply that lacks a robot of the cell publishes nothing
    req = h.gw.poll(h.now)
    short = A.JointReply(req.seq, 1, (A.RobotJoints("ur5", "RUN", 100.0, Q5),))
    res = h.gw.on_line(A.encode_reply(short), h.now)
    assert res.fault is None and res.joints is None and "no robot ur10" in res.note


def test_reply_timeout(cell):
    h = Harness(cell)
    h.connect()
    h.gw.poll(h.now)
    assert not h.gw.overdue(h.now + h.gw.reply_timeout_ns)
    assert h.gw.overdue(h.now + h.gw.reply_timeout_ns + 1)


# --- overrides ------------------------------------------------------------------


def test_fresh_overrides_are_followed(cell):
    h = Harness(cell)
    h.connect()
    h.cycle()
    c = h.gw.cycle
    sent = h.cycle([(key("ur5"), override("ur5", c, 0.3)), (key("ur10"), override("ur10", c, 1.0))])
    # first command: target first, then resume (the controller's hold state is unknown)
    assert verbs(sent) == [("OverrideCommand", "ur5"), ("ResumeCommand", "ur5"), ("OverrideCommand", "ur10"), ("ResumeCommand", "ur10")]
    assert sent[0].percent == pytest.approx(30.0)
    cmd = h.commands[0]
    assert cmd.robot == "ur5" and cmd.acked and not cmd.hold and cmd.value == pytest.approx(0.3)
    assert cmd.reason == "override" and cmd.override_cycle == c
    assert cmd.latency_ns == PERIOD  # joints of cycle c arrived one cycle before the command
    # same value: nothing sent; a new value: one OVR
    c = h.gw.cycle
    assert h.cycle([(key("ur5"), override("ur5", c, 0.3)), (key("ur10"), override("ur10", c, 1.0))]) == []
    c = h.gw.cycle
    sent = h.cycle([(key("ur5"), override("ur5", c, 0.2)), (key("ur10"), override("ur10", c, 1.0))])
    assert verbs(sent) == [("OverrideCommand", "ur5")] and sent[0].percent == pytest.approx(20.0)
    # hold: once, not every cycle
    c = h.gw.cycle
    sent = h.cycle([(key("ur5"), override("ur5", c, 0.0, hold=True)), (key("ur10"), override("ur10", c, 1.0))])
    assert verbs(sent) == [("HoldCommand", "ur5")]
    c = h.gw.cycle
    assert h.cycle([(key("ur5"), override("ur5", c, 0.0, hold=True)), (key("ur10"), override("ur10", c, 1.0))]) == []
    assert h.commands[-1].hold and h.commands[-1].value == 0.0 and h.commands[-1].reason == "override"
    # leaving hold: OVR then RESUME
    c = h.gw.cycle
    sent = h.cycle([(key("ur5"), override("ur5", c, 0.5)), (key("ur10"), override("ur10", c, 1.0))])
    assert verbs(sent) == [("OverrideCommand", "ur5"), ("ResumeCommand", "ur5")]


def test_bad_overrides_are_rejected_and_counted_never_applied(cell):
    h = Harness(cell)
    h.connect()
    for _ in range(3):
        h.cycle()
    c = h.gw.cycle
    assert h.gw.offer(key("ur5"), encode(override("ur5", c, 0.4)), h.now) is None
    good = h.gw.robots["ur5"].latest
    bad = {
        "malformed": [b"{not json", b"", json.dumps({"cell": "two_arm"}).encode(), encode(override("ur5", c)).replace(b'"hold":false', b'"hold":"no"')],
        "range": [encode(override("ur5", c, 1.5)), encode(override("ur5", c, -0.1)), encode(override("ur5", c)).replace(b'"value":1.0', b'"value":1e999')],
        "cell": [encode(override("ur5", c, cell="other"))],
        "robot": [encode(override("ur10", c))],  # payload for ur10 on the ur5 key
        "future": [encode(override("ur5", c + 1))],
        "stale": [encode(override("ur5", c - 1))],
    }
    total = 0
    for kind, payloads in bad.items():
        for p in payloads:
            rej = h.gw.offer(key("ur5"), p, h.now)
            assert rej is not None and rej.kind == kind, (kind, p, rej)
            total += 1
    assert h.gw.offer(key("ghost"), encode(override("ghost", c)), h.now).kind == "robot"
    assert h.gw.offer(key("ur5", cell="other"), encode(override("ur5", c, cell="other")), h.now).kind == "cell"
    assert h.gw.offer("cellguard/two_arm/joints", encode(override("ur5", c)), h.now).kind == "key"  # a key, not an override key
    assert h.gw.offer("not/a/key", b"{}", h.now).kind == "key"
    total += 4
    assert h.gw.robots["ur5"].latest is good
    assert h.gw.rejected_total == total
    assert h.gw.rejected["malformed"] == 4 and h.gw.rejected["range"] == 3
    # the next command carries the count
    h.gw.offer(key("ur10"), encode(override("ur10", c, 1.0)), h.now)
    h.sent += h.gw.decide(h.now)
    h.answer_all()
    assert [round(x.value, 6) for x in h.commands] == [0.4, 1.0]
    assert all(x.rejected == total for x in h.commands)


def test_same_cycle_twice_is_accepted_newest_wins(cell):
    h = Harness(cell)
    h.connect()
    h.cycle()
    assert h.gw.offer(key("ur5"), encode(override("ur5", 0, 0.5)), h.now) is None
    assert h.gw.offer(key("ur5"), encode(override("ur5", 0, 0.2)), h.now) is None
    assert h.gw.robots["ur5"].latest.value == 0.2


# --- deadline -------------------------------------------------------------------


def test_no_override_within_the_deadline_holds_start_up_included(cell):
    h = Harness(cell, deadline_cycles=5)
    h.connect()
    decided = [h.cycle() for _ in range(8)]
    # cycles 0..5 are within the deadline of the first cycle; at cycle 6 both robots are held
    assert all(d == [] for d in decided[:6])
    assert verbs(decided[6]) == [("HoldCommand", "ur5"), ("HoldCommand", "ur10")]
    assert decided[7] == []  # once, not every cycle
    assert [(x.robot, x.reason, x.hold, x.override_cycle, x.acked) for x in h.commands] == [
        ("ur5", "deadline", True, -1, True),
        ("ur10", "deadline", True, -1, True),
    ]
    # fresh overrides again: the decider is the authority
    c = h.gw.cycle
    sent = h.cycle([(key("ur5"), override("ur5", c, 0.7)), (key("ur10"), override("ur10", c, 0.6))])
    assert verbs(sent) == [("OverrideCommand", "ur5"), ("ResumeCommand", "ur5"), ("OverrideCommand", "ur10"), ("ResumeCommand", "ur10")]


def test_overrides_that_stop_or_lag_lead_to_hold(cell):
    h = Harness(cell, deadline_cycles=3)
    h.connect()
    h.cycle()
    h.cycle([(key("ur5"), override("ur5", 0, 0.8)), (key("ur10"), override("ur10", 0, 0.8))])
    # the decider lags: overrides arrive, but for a cycle too old
    h.cycle([(key("ur5"), override("ur5", 1, 0.8))])
    h.cycle([(key("ur5"), override("ur5", 2, 0.8))])
    sent = h.cycle([(key("ur5"), override("ur5", 2, 0.8))])  # cycle 4 now; ur10's last is cycle 0
    assert verbs(sent) == [("HoldCommand", "ur10")]
    assert h.commands[-1].reason == "deadline"
    # time alone: no new cycle (controller slow), the override ages out
    h.gw.offer(key("ur5"), encode(override("ur5", h.gw.cycle, 0.8)), h.now)
    assert h.gw.decide(h.now + 3 * PERIOD) == []
    assert verbs(h.gw.decide(h.now + 3 * PERIOD + 1)) == [("HoldCommand", "ur5")]


# --- reconnect and acknowledgements ---------------------------------------------------


def test_reconnect_holds_and_discards_overrides_from_before(cell):
    h = Harness(cell)
    h.connect()
    h.cycle()
    c = h.gw.cycle
    h.cycle([(key("ur5"), override("ur5", c, 0.9)), (key("ur10"), override("ur10", c, 0.9))])
    last = h.gw.cycle
    # a command in flight when the connection drops is reported not acknowledged
    h.gw.offer(key("ur5"), encode(override("ur5", last, 0.4)), h.now)
    inflight = h.gw.decide(h.now)
    assert verbs(inflight) == [("OverrideCommand", "ur5")]
    lost = h.gw.on_disconnected(h.now)
    assert [(x.robot, x.acked, x.value) for x in lost] == [("ur5", False, pytest.approx(0.4))]
    assert h.gw.poll(h.now) is None and h.gw.decide(h.now) == []
    # overrides decided before the reconnection never reach the controller
    h.gw.offer(key("ur10"), encode(override("ur10", last, 1.0)), h.now)
    h.sent = []
    h.now += 50 * MS
    h.connect()
    assert verbs(h.sent) == [("HoldCommand", "ur5"), ("HoldCommand", "ur10")]
    h.answer_all()
    assert [(x.reason, x.hold, x.override_cycle) for x in h.commands[-2:]] == [("reconnect", True, -1)] * 2
    assert h.gw.offer(key("ur10"), encode(override("ur10", last, 1.0)), h.now).kind == "stale"
    sent = h.cycle()
    assert sent == [] and h.published[-1].cycle == last + 1  # cycles go on from where they were
    c = h.gw.cycle
    sent = h.cycle([(key("ur5"), override("ur5", c, 0.5)), (key("ur10"), override("ur10", c, 0.5))])
    assert verbs(sent) == [("OverrideCommand", "ur5"), ("ResumeCommand", "ur5"), ("OverrideCommand", "ur10"), ("ResumeCommand", "ur10")]


def test_refused_command_is_reported_and_retried_next_cycle(cell):
    h = Harness(cell)
    h.connect()
    h.cycle()
    h.gw.offer(key("ur5"), encode(override("ur5", 0, 0.5)), h.now)
    sent = h.gw.decide(h.now)
    assert verbs(sent) == [("OverrideCommand", "ur5"), ("ResumeCommand", "ur5")]
    h.gw.on_line(A.encode_reply(A.ErrorReply(sent[0].seq, A.RANGE, "no")), h.now)
    res = h.gw.on_line(A.encode_reply(A.Ack(sent[1].seq, "RESUME")), h.now + MS)
    (cmd,) = res.commands
    assert not cmd.acked and cmd.rtt_ns == MS
    assert h.gw.decide(h.now + MS) == []  # not in a tight loop
    h.gw.offer(key("ur5"), encode(override("ur5", 0, 0.5)), h.now)
    assert verbs(h.cycle([(key("ur5"), override("ur5", 1, 0.5))]))[:2] == [("OverrideCommand", "ur5"), ("ResumeCommand", "ur5")]


def test_ack_with_wrong_verb_is_a_fault(cell):
    h = Harness(cell)
    h.connect()
    h.cycle()
    h.gw.offer(key("ur5"), encode(override("ur5", 0, 0.0, hold=True)), h.now)
    (hold,) = h.gw.decide(h.now)
    assert h.gw.on_line(A.encode_reply(A.Ack(hold.seq, "OVR")), h.now).fault


def test_log_limiter():
    lim = LogLimiter(interval_ns=1000)
    assert lim.line("a", "x", 0) == "x"
    assert lim.line("a", "x", 10) is None and lim.line("a", "x", 20) is None
    assert lim.line("b", "y", 30) == "y"
    assert lim.line("a", "x", 1000) == "x (and 2 more since the last report)"


# --- the process against a scripted controller -----------------------------------------


class ScriptedController:
    """A TCP controller the test drives by hand: it answers what the test says to."""

    def __init__(self):
        self.ls = socket.socket()
        self.ls.bind(("127.0.0.1", 0))
        self.ls.listen(4)
        self.ls.settimeout(15)
        self.port = self.ls.getsockname()[1]

    def accept(self):
        s, _ = self.ls.accept()
        s.settimeout(5)
        return s, A.LineBuffer(), []

    @staticmethod
    def request(conn):
        s, buf, lines = conn
        while not lines:
            data = s.recv(65536)
            if not data:
                raise EOFError
            lines += buf.feed(data)
        return A.parse_request(lines.pop(0))


def test_gateway_process_reconnects_after_a_reply_timeout_and_holds_first(spawn):
    ctl = ScriptedController()
    gw = spawn(["gateway", TWO_ARM, "--controller", f"127.0.0.1:{ctl.port}", "--reply-timeout", "0.2", "--rate", "100"])
    conn = ctl.accept()
    gw.wait_output("gateway connected to")
    polls = 0
    while polls < 3:
        req = ctl.request(conn)
        if isinstance(req, A.JointRequest):
            blocks = (A.RobotJoints("ur5", "RUN", 100.0, Q5), A.RobotJoints("ur10", "RUN", 100.0, Q5))
            conn[0].sendall(A.encode_reply(A.JointReply(req.seq, time.time_ns(), blocks)))
            polls += 1
        else:  # e.g. a deadline HOLD, when this test runs slowly
            conn[0].sendall(A.encode_reply(A.Ack(req.seq, "HOLD")))
    # stop answering: the gateway gives up on this connection and comes back
    t0 = time.monotonic()
    conn2 = ctl.accept()
    waited = time.monotonic() - t0
    assert 0.1 < waited < 3.0
    first = [ctl.request(conn2), ctl.request(conn2)]
    assert [(type(r), r.robot) for r in first] == [(A.HoldCommand, "ur5"), (A.HoldCommand, "ur10")]
    out = gw.wait_output("no reply within 0.2 s")
    assert out.count("gateway connected to") >= 2
    conn[0].close()
    conn2[0].close()
    ctl.ls.close()
    assert gw.stop() == 0


def test_gateway_bad_cell_exits_2_with_one_line(spawn, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("cell: [\n")
    gw = spawn(["gateway", str(bad), "--controller", f"127.0.0.1:{free_port()}"])
    assert gw.p.wait(20) == 2
    lines = gw.output().strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "bad.yaml" in lines[0]
