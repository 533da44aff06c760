"""The decider process over a real router: Closest in, Override out, bad payloads, deadlines, resume via `cellguard resume`."""

from __future__ import annotations

import itertools
import signal
import threading
import time
from pathlib import Path

import msgspec
import pytest
import yaml

import factories
from conftest import SERVICE_CELL as TWO_ARM, WAIT
from protocol import keys
from protocol.messages import Override, decode, encode

CELL = "two_arm"


def closest(d, speed=0.0, cycle=0, robot="ur5", complete=True, **kw):
    """factories.closest to the block, stamped now."""
    return factories.closest(d, speed, cycle=cycle, robot=robot, complete=complete, stamp_ns=time.time_ns(), other="obstacle:block",
                             **kw)


def cell_joints(cycle, *robots):
    """The cycle's CellJoints of ``robots``, stamped now."""
    from protocol.messages import CellJoints, JointState

    now = time.time_ns()
    return CellJoints(cell=CELL, cycle=cycle, robots=tuple(
        JointState(cell=CELL, robot=r, cycle=cycle, stamp_ns=now, received_ns=now, positions=(0.0,) * 6, velocities=(0.0,) * 6,
                   override=1.0, state="RUN") for r in robots))


class Overrides:
    """Every Override of the cell the test session receives, decoded, in arrival order."""

    def __init__(self, session):
        self.items: list[Override] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.all_overrides(CELL), self._on)

    def _on(self, sample):
        ov = decode(sample.payload.to_bytes(), Override)
        with self._lock:
            self.items.append(ov)

    def of(self, robot="ur5", since_ns=0) -> list[Override]:
        with self._lock:
            return [o for o in self.items if o.robot == robot and o.stamp_ns >= since_ns]

    def wait(self, pred, robot="ur5", since_ns=0, timeout=WAIT, what="a matching override") -> Override:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for o in self.of(robot, since_ns):
                if pred(o):
                    return o
            time.sleep(0.01)
        tail = self.of(robot)[-5:]
        raise AssertionError(f"no {what} for {robot} within {timeout}s; last: {tail}")


class Pump:
    """Publishes one robot's Closest at a steady rate from a thread; distance/speed/completeness can be changed on the fly."""

    def __init__(self, session, robot="ur5", period=0.02, key=None, **fields):
        self.pub = session.declare_publisher(key or keys.closest(CELL, robot))
        self.robot, self.period, self.fields = robot, period, fields
        self.d, self.speed, self.complete = 1.0, 0.0, True
        self.cycle = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def set(self, d=None, speed=None, complete=None) -> int:
        """Change what is published; returns the first cycle that carries it."""
        if d is not None:
            self.d = d
        if speed is not None:
            self.speed = speed
        if complete is not None:
            self.complete = complete
        return self.cycle + 2  # the cycle being published now may still carry the old values

    def _run(self):
        while not self._stop.is_set():
            self.cycle += 1
            self.pub.put(encode(closest(self.d, self.speed, self.cycle, self.robot, self.complete, **self.fields)))
            self._stop.wait(self.period)

    def stop(self):
        if not self._stop.is_set():
            self._stop.set()
            self._t.join(5)
            self.pub.undeclare()


@pytest.fixture
def overrides(zsession):
    return Overrides(zsession)


@pytest.fixture
def pumps(zsession):
    made = []

    def make(**kw) -> Pump:
        p = Pump(zsession, **kw)
        made.append(p)
        return p

    yield make
    for p in made:
        p.stop()


def start_decider(spawn, router, *extra, cell=TWO_ARM):
    return spawn(["decider", cell, "--connect", router, *extra], name="decider", ready=True)


def test_a_late_robot_is_decided_on_the_motion_bound_then_held_at_the_late_deadline(spawn, router, overrides, pumps):
    """Closest with speed bounds (max_speed, max_self_speed) for both robots, then ur5's stop: it is decided "late" on
    the motion bound (far from everything: not slowed, not held, never faster), then held once its good data is
    older than the late deadline."""
    start_decider(spawn, router, "--max-age", "5")
    p5 = pumps(robot="ur5", period=0.004, max_speed=0.3, max_self_speed=0.1)
    pumps(robot="ur10", period=0.004, max_speed=0.3, max_self_speed=0.1)
    c = p5.set(d=1.0)
    overrides.wait(lambda o: o.cycle >= c and o.reason == "clear", what="clear")
    time.sleep(0.3)
    p5.stop()
    t_stop = time.time_ns()
    held = overrides.wait(lambda o: o.hold and o.reason == "deadline", since_ns=t_stop, what="the deadline HOLD")
    late = [o for o in overrides.of(since_ns=t_stop) if o.reason == "late" and o.stamp_ns < held.stamp_ns]
    assert late and not any(o.hold for o in late), [(o.reason, o.hold) for o in overrides.of(since_ns=t_stop)][:20]
    seq = overrides.of()
    first = seq.index(late[0])
    run = [seq[first - 1]] + list(itertools.takewhile(lambda o: o.reason == "late", seq[first:]))
    values = [o.value for o in run]  # the last decision on data, then the run of late ones
    assert all(b <= a for a, b in zip(values, values[1:])), values  # never faster
    assert all(0.0 < o.distance < 1.0 and o.distance > o.d_max for o in late)  # the bound shrinks, still clear
    assert held.cycle == late[-1].cycle  # the last cycle heard of


def manual_cell(tmp_path) -> str:
    """A copy of the two-arm cell whose HOLD is released only by command."""
    src = Path(TWO_ARM)
    data = yaml.safe_load(src.read_text())
    for r in data["robots"]:
        if r.get("tool"):
            r["tool"]["mesh"] = str((src.parent / r["tool"]["mesh"]).resolve())
    data["policy"]["auto_resume"] = False
    path = tmp_path / "two_arm_manual.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def run_tool(spawn, args, name) -> tuple[int, str]:
    pr = spawn(args, name=name)
    rc = pr.p.wait(timeout=60)
    return rc, pr.output()


# --- the decision loop ----------------------------------------------------------------


def test_overrides_follow_closest_messages_and_hold_at_d_min(spawn, router, overrides, pumps):
    dec = start_decider(spawn, router, "--deadline", "1.0", "--max-age", "5")
    pump = pumps()
    c = pump.set(d=1.0)
    o = overrides.wait(lambda o: o.cycle >= c and o.reason == "clear", what="clear")
    assert not o.hold and 0.0 < o.value <= 1.0
    assert (o.cell, o.policy, o.law, o.d_min, o.d_max, o.distance) == (CELL, "constant", "rate_independent", 0.02, 0.45, 1.0)
    c = pump.set(d=0.25, speed=0.3)
    w = overrides.wait(lambda o: o.cycle >= c + 3, what="three warnings")
    ws = [x for x in overrides.of() if x.cycle >= c and x.cycle <= w.cycle]
    assert all(x.reason == "warning" and x.approaching and not x.hold for x in ws)
    assert all(b.value < a.value for a, b in zip(ws, ws[1:]))  # lowered every cycle
    c = pump.set(d=0.01, speed=0.0)
    h = overrides.wait(lambda o: o.cycle >= c, what="hold")
    assert (h.hold, h.value, h.reason, h.distance) == (True, 0.0, "hold", 0.01)
    pump.set(d=0.3, speed=-0.1)  # auto-resume: d > d_min + hysteresis, receding
    o = overrides.wait(lambda o: o.cycle > h.cycle and not o.hold, what="release")
    assert not o.hold and o.value == pytest.approx(0.1) and o.reason == "receding"
    assert dec.alive()
    assert dec.stop() == 0


def test_policy_and_law_flags_are_what_runs(spawn, router, overrides, pumps):
    start_decider(spawn, router, "--policy", "adaptive", "--law", "paper", "--deadline", "1.0", "--max-age", "5")
    pump = pumps()
    c = pump.set(d=0.4, speed=2.0)
    o = overrides.wait(lambda o: o.cycle >= c, what="adaptive override")
    assert (o.policy, o.law, o.d_max, o.reason) == ("adaptive", "paper", 0.45, "warning")
    c = pump.set(d=0.4, speed=0.0)
    o = overrides.wait(lambda o: o.cycle >= c, what="slow adaptive override")
    assert o.d_max == 0.3 and o.reason == "clear"


def test_policy_off_answers_every_cycles_joints_with_full_speed(spawn, router, overrides, zsession):
    """`cellguard run --no-avoidance`'s decider: every JointState answered with 100 % on its cycle, nothing held."""
    dec = spawn(["decider", TWO_ARM, "--connect", router, "--policy", "off", "--deadline", "0.05"], name="decider")
    ready = dec.wait_output("decider ready", timeout=WAIT)
    assert "decider ready: cell two_arm, policy off (no avoidance), robots ur5, ur10" in ready
    pub = zsession.declare_publisher(keys.joints(CELL))
    closest_pub = zsession.declare_publisher(keys.closest(CELL, "ur10"))
    cycle = 0
    end = time.monotonic() + WAIT
    while not overrides.of("ur10") and time.monotonic() < end:
        cycle += 1
        pub.put(encode(cell_joints(cycle, "ur10")))  # ur10's alone: ur5's are never answered
        closest_pub.put(encode(closest(0.0, robot="ur10", cycle=cycle)))  # contact: not listened to with policy off
        time.sleep(0.02)
    time.sleep(0.3)  # a deadline's worth several times over: no HOLD may follow
    got = overrides.of("ur10")
    assert got and overrides.of("ur5") == []
    assert all((o.value, o.hold, o.policy, o.law, o.reason, o.approaching) == (1.0, False, "off", "none", "clear", False) for o in got)
    assert {o.cycle for o in got} <= set(range(1, cycle + 1)) and all(o.decider for o in got)
    pub.undeclare()
    closest_pub.undeclare()
    assert dec.stop() == 0


def test_policy_off_refuses_a_malformed_cell_joints_and_answers_the_next(spawn, router, overrides, zsession):
    """A malformed CellJoints is refused whole (counted, said once per kind), a robot the cell lacks alone; the decider
    goes on answering every robot of the next cycle."""
    import json
    import re

    dec = spawn(["decider", TWO_ARM, "--connect", router, "--policy", "off"], name="decider")
    dec.wait_output("decider ready", timeout=WAIT)
    jk = keys.joints(CELL)
    pub = zsession.declare_publisher(jk)
    cycle = 0
    end = time.monotonic() + WAIT
    while not overrides.of("ur5") and time.monotonic() < end:  # the routes up: the first may go out before them
        cycle += 1
        pub.put(encode(cell_joints(cycle, "ur5", "ur10")))
        time.sleep(0.05)
    assert overrides.of("ur5")
    good = json.loads(encode(cell_joints(cycle + 1, "ur5", "ur10")))
    bad = [b"{not json", json.dumps(good | {"robots": [good["robots"][1], good["robots"][1]]}).encode(),  # ur10 named twice
           json.dumps(good | {"robots": [good["robots"][0] | {"cycle": cycle + 5}, good["robots"][1]]}).encode(),
           json.dumps(good | {"robots": [good["robots"][0], good["robots"][1] | {"schema_version": 3}]}).encode(),
           json.dumps(good | {"cell": "elsewhere", "robots": [e | {"cell": "elsewhere"} for e in good["robots"]]}).encode()]
    for payload in bad:
        pub.put(payload)
    spoilt = (cycle + 1, cycle + 5)
    cycle += 2
    ghost = msgspec.structs.replace(cell_joints(cycle, "ur5").robots[0], robot="ghost")
    msg = cell_joints(cycle, "ur5", "ur10")
    pub.put(encode(msgspec.structs.replace(msg, robots=(*msg.robots, ghost))))
    for robot in ("ur5", "ur10"):
        overrides.wait(lambda o: o.cycle == cycle, robot=robot, what=f"{robot}'s answer after the bad ones")
    assert not [o for o in overrides.of("ur5") + overrides.of("ur10") if o.cycle in spoilt], "a malformed CellJoints was answered"
    assert dec.alive()
    pub.undeclare()
    assert dec.stop() == 0
    out = dec.output()
    m = re.search(r"decider: rejected (\d+) inputs \(([^)]*)\)", out)
    assert m and dict((k, int(n)) for k, n in (p.rsplit(" ", 1) for p in m.group(2).split(", "))) == {"malformed": 4, "robot": 1, "cell": 1}, out
    assert len([ln for ln in out.splitlines() if f"rejected a sample on {jk} (malformed): CellJoints: " in ln]) == 1, out


def test_garbage_is_reported_and_ends_in_a_deadline_hold(spawn, router, overrides, pumps, zsession):
    dec = start_decider(spawn, router, "--deadline", "0.2")
    pump = pumps()
    c = pump.set(d=1.0)
    good = overrides.wait(lambda o: o.cycle >= c and not o.hold, what="a running override")
    pump.stop()
    overrides.wait(lambda o: o.cycle >= pump.cycle, what="the last good cycle's override")
    bad = zsession.declare_publisher(keys.closest(CELL, "ur5"))
    t_bad = time.time_ns()
    wrong = encode(closest(0.9, robot="ur10", cycle=10**6))  # another robot's message on ur5's key
    foreign = encode(closest(0.9, cell="elsewhere", cycle=10**6))
    end = time.monotonic() + 1.5
    while time.monotonic() < end:
        for payload in (b"not json", b'{"schema_version": 1}', wrong, foreign):
            bad.put(payload)
        time.sleep(0.02)
    o = overrides.wait(lambda o: o.reason == "deadline", since_ns=t_bad, what="deadline hold")
    assert o.hold and o.value == 0.0 and o.cycle >= good.cycle  # the last good cycle
    after = overrides.of(since_ns=t_bad)
    assert after and all(x.hold and x.reason == "deadline" for x in after)  # bad data never speeds it up
    assert dec.alive()
    out = dec.wait_output("(malformed)")
    assert f"decider rejected a sample on {keys.closest(CELL, 'ur5')} (malformed)" in out
    assert "(robot)" in out and "(cell)" in out
    assert out.count("(malformed):") <= 2  # rate-limited
    bad.undeclare()
    assert dec.stop() == 0
    assert "decider: rejected" in dec.log_path.read_text()


def test_no_input_at_all_holds_every_robot(spawn, router, overrides):
    start_decider(spawn, router, "--deadline", "0.1")
    for robot in ("ur5", "ur10"):
        o = overrides.wait(lambda o: True, robot=robot, what="deadline")
        assert (o.hold, o.reason, o.value) == (True, "deadline", 0.0)


def test_incomplete_or_old_closest_holds(spawn, router, overrides, pumps, zsession):
    start_decider(spawn, router, "--deadline", "1.0", "--max-age", "5")
    pump = pumps()
    c = pump.set(d=1.0, complete=False)
    o = overrides.wait(lambda o: o.cycle >= c, what="incomplete hold")
    assert (o.hold, o.reason) == (True, "incomplete")
    pump.stop()
    # the next cycle (one far ahead is refused before it is decided on), with joints 10 s old
    cycle = pump.cycle + 1
    old = msgspec.structs.replace(closest(1.0, cycle=cycle), stamp_ns=time.time_ns() - 10 * 10**9)
    zsession.put(keys.closest(CELL, "ur5"), encode(old))
    o = overrides.wait(lambda o: o.cycle == cycle, what="stale hold")
    assert (o.hold, o.reason) == (True, "stale")


# --- resume -------------------------------------------------------------------------------


def test_manual_resume_cell_needs_cellguard_resume(spawn, router, overrides, pumps, tmp_path):
    cell = manual_cell(tmp_path)
    dec = start_decider(spawn, router, "--deadline", "1.0", "--max-age", "5", cell=cell)
    pump = pumps()
    c = pump.set(d=0.8)
    overrides.wait(lambda o: o.cycle >= c and not o.hold, what="running")
    rc, out = run_tool(spawn, ["resume", cell, "ur5", "--connect", router], "resume-free")
    assert rc == 0 and "ur5 is not held" in out, out

    c = pump.set(d=0.01)
    overrides.wait(lambda o: o.cycle >= c and o.hold, what="hold")
    rc, out = run_tool(spawn, ["resume", cell, "ur5", "--connect", router, "--timeout", "2"], "resume-refused")
    assert rc == 1 and "ur5 still held" in out and "reason hold" in out, out

    c = pump.set(d=0.5, speed=-0.1)
    time.sleep(0.5)
    later = [x for x in overrides.of() if x.cycle >= c]
    assert later and all(x.hold and x.reason == "hold" for x in later)  # no auto-resume in this cell
    t = time.time_ns()
    rc, out = run_tool(spawn, ["resume", cell, "ur5", "--connect", router, "--timeout", "10"], "resume")
    assert rc == 0 and "ur5 released" in out, out
    first = overrides.wait(lambda o: not o.hold, since_ns=t, what="release")
    assert first.reason == "command" and first.value == pytest.approx(0.1)
    after = overrides.wait(lambda o: not o.hold and o.cycle > first.cycle, since_ns=t, what="recovery")
    assert after.value >= first.value and after.value < 0.5  # recovers from low, no jump
    assert "resume of ur5 from cellguard-resume@" in dec.output()


def test_resume_tool_errors(spawn, router, tmp_path):
    rc, out = run_tool(spawn, ["resume", TWO_ARM, "ur3", "--connect", router], "resume-robot")
    assert rc == 2 and "no robot 'ur3'" in out
    rc, out = run_tool(spawn, ["resume", TWO_ARM, "ur5", "--connect", router], "resume-nobody")
    assert rc == 1 and "no decider is running" in out


def test_bad_cell_is_one_line_and_exit_2(spawn, tmp_path):
    rc, out = run_tool(spawn, ["decider", str(tmp_path / "missing.yaml")], "decider-bad")
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error:") and "missing.yaml" in lines[0]


def test_sigint_exits_0(spawn, router):
    dec = start_decider(spawn, router)
    assert dec.stop(signal.SIGINT) == 0
