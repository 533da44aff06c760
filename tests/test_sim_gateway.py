"""Integration: the real sim, router and gateway processes on loopback Zenoh, the test acting as the decider."""

from __future__ import annotations

import math
import time
from collections import defaultdict

import numpy as np
import pytest
import zenoh

import factories
from conftest import SERVICE_CELL as TWO_ARM, WAIT, cell_of, free_port
from protocol import keys
from protocol.messages import CellJoints, ControllerCommand, JointState, SimTruth, decode, encode
from services.common.program import trajectory

CELL = "two_arm"
ROBOTS = ("ur5", "ur10")
RATE = cell_of(TWO_ARM).rate_hz  # the gateway polls at the cell rate


@pytest.fixture(scope="module")
def cell(service_cell):
    return service_cell


def make_override(robot, cycle, value, hold=False, **kw):
    return factories.override(robot, cycle, value, hold, stamp_ns=time.time_ns(), distance=1.0, **kw)


class Bus:
    """The test's side of the cell on Zenoh: records joints, commands and truth; answers each cycle as a decider."""

    def __init__(self, zs):
        self.zs = zs
        fifo = lambda: zenoh.handlers.FifoChannel(200_000)
        self.subs = [
            (zs.declare_subscriber(keys.joints(CELL), fifo()), CellJoints, self._on_cell_joints),
            (zs.declare_subscriber(keys.all_commands(CELL), fifo()), ControllerCommand, self.commands_append),
            (zs.declare_subscriber(keys.sim_truth(CELL), fifo()), SimTruth, self.truth_append),
        ]
        self.messages: list[CellJoints] = []  # one a cycle, as the gateway put them
        self.joints: list[JointState] = []  # their robots' JointStates, in order
        self.cycles: dict[int, dict[str, JointState]] = defaultdict(dict)
        self.commands: list[ControllerCommand] = []
        self.truth: list = []  # the TruthTicks of every SimTruth, in order
        self.policy = None  # (value, hold), or cycle -> (value, hold), decided each cycle; None: stay silent
        self.extra = None  # callable(cycle): more to publish after the decision (bad overrides)
        self.decided: dict[int, tuple[float, bool]] = {}
        self.pubs = {r: zs.declare_publisher(keys.override(CELL, r)) for r in ROBOTS}

    def commands_append(self, c):
        self.commands.append(c)

    def truth_append(self, t: SimTruth):
        self.truth.extend(t.ticks)

    def _on_cell_joints(self, m: CellJoints):
        self.messages.append(m)
        for js in m.robots:
            self._on_joints(js)

    def _on_joints(self, js: JointState):
        self.joints.append(js)
        cyc = self.cycles[js.cycle]
        cyc[js.robot] = js
        policy = self.policy(js.cycle) if callable(self.policy) else self.policy
        if len(cyc) == len(ROBOTS) and js.cycle not in self.decided and policy is not None:
            value, hold = self.decided[js.cycle] = policy
            for r in ROBOTS:
                self.pubs[r].put(encode(make_override(r, js.cycle, value, hold)))
            if self.extra:
                self.extra(js.cycle)

    def drain(self) -> int:
        n = 0
        for sub, cls, sink in self.subs:
            while (s := sub.try_recv()) is not None:
                sink(decode(s.payload.to_bytes(), cls))
                n += 1
        return n

    def wait(self, until, what: str, timeout: float = WAIT):
        end = time.monotonic() + timeout
        while True:
            got = self.drain()
            if until():
                return
            if time.monotonic() > end:
                raise AssertionError(f"timed out after {timeout}s waiting for {what}")
            if not got:
                time.sleep(0.001)

    def run_for(self, seconds: float):
        end = time.monotonic() + seconds
        self.wait(lambda: time.monotonic() >= end, f"{seconds}s to pass", timeout=seconds + 1)

    def collect(self, joints: int = 0, ticks: int = 0):
        """Waits until every robot has ``joints`` more joint states and the simulator ``ticks`` more truth ticks: a window
        of samples, however long a loaded machine takes to deliver them."""
        n, m = len(self.joints), len(self.truth)
        self.wait(lambda: len(self.truth) - m >= ticks and all(sum(j.robot == r for j in self.joints[n:]) >= joints for r in ROBOTS),
                  f"{joints} joint states of each robot and {ticks} simulator ticks")

    def latest(self, robot) -> JointState | None:
        for js in reversed(self.joints):
            if js.robot == robot:
                return js
        return None

    def state_is(self, state, robots=ROBOTS):
        return lambda: all((j := self.latest(r)) is not None and j.state == state for r in robots)

    def commands_since(self, t_ns, robot=None):
        return [c for c in self.commands if c.stamp_ns >= t_ns and (robot is None or c.robot == robot)]


def start(spawn, router, *sim_args, gateway_args=()):
    port = free_port()
    sim = spawn(["sim", TWO_ARM, "--port", port, "--truth", "--connect", router, *sim_args], name="sim")
    gw = spawn(["gateway", TWO_ARM, "--controller", f"127.0.0.1:{port}", "--connect", router, *gateway_args], name="gateway")
    sim.wait_ready()
    gw.wait_ready()
    return port, sim, gw


# --- tau and the tool point, from the ground truth ---------------------------------------


class Segment0:
    """Recovers program time tau from joints on a robot's first move (a smoothstep between two waypoints)."""

    def __init__(self, spec):
        tr = trajectory(spec)
        self.q0, self.q1 = tr.points[0], tr.points[1]
        self.j = int(np.argmax(np.abs(self.q1 - self.q0)))
        self.seg = float(tr.times[1] - tr.times[0])

    def tau(self, q) -> float:
        h = (q[self.j] - self.q0[self.j]) / (self.q1[self.j] - self.q0[self.j])
        assert -1e-9 <= h <= 1 + 1e-9, "the robot left its first move; the test ran too long"
        h = min(max(h, 0.0), 1.0)
        return (0.5 - math.sin(math.asin(1.0 - 2.0 * h) / 3.0)) * self.seg  # inverse smoothstep


def tau_rate(bus: Bus, seg: Segment0, robot: str, value: float, since_ns: int) -> float:
    """d tau / dt over the longest run of joint samples at applied override ``value``, on controller time."""
    runs, run = [], []
    for j in bus.joints:
        if j.robot != robot or j.received_ns < since_ns:
            continue
        if j.state == "RUN" and abs(j.override - value) < 1e-9:
            run.append(j)
        else:
            runs.append(run)
            run = []
    runs.append(run)
    best = max(runs, key=len)
    assert len(best) >= 40, f"{robot}: no steady stretch at {value} (longest {len(best)} samples)"
    a, b = best[0], best[-1]
    return (seg.tau(b.positions) - seg.tau(a.positions)) / ((b.stamp_ns - a.stamp_ns) / 1e9)


# --- tests ------------------------------------------------------------------------


def test_joint_states_at_the_cell_rate_and_no_overrides_means_hold(spawn, router, zsession):
    bus = Bus(zsession)
    _, sim, gw = start(spawn, router)
    bus.wait(lambda: len(bus.joints) >= 20, "the first joint states")
    t0 = time.time_ns()
    bus.run_for(2.0)
    t1 = time.time_ns()
    window = [j for j in bus.joints if t0 <= j.received_ns <= t1]
    cycles = sorted({j.cycle for j in window})
    rate = len(cycles) / ((t1 - t0) / 1e9)
    assert rate >= 0.8 * RATE, f"{rate:.1f} Hz"
    assert cycles == list(range(cycles[0], cycles[-1] + 1)), "cycles must be consecutive"
    # one message a cycle, every robot's joints in it in the cell's order
    msgs = [m for m in bus.messages if m.cycle in cycles]
    assert [m.cycle for m in msgs] == cycles and all([js.robot for js in m.robots] == list(ROBOTS) for m in msgs)
    for c in cycles[1:-1]:
        pair = bus.cycles[c]
        assert set(pair) == set(ROBOTS)
        assert len({(j.stamp_ns, j.received_ns) for j in pair.values()}) == 1, "one poll per cycle"
        assert all(j.received_ns >= j.stamp_ns for j in pair.values())

    # nobody decides: each robot is held by the deadline, once, and the simulator shows it held
    for r in ROBOTS:
        cmds = [c for c in bus.commands if c.robot == r]
        assert (cmds[0].reason, cmds[0].hold, cmds[0].acked, cmds[0].override_cycle) == ("deadline", True, True, -1)
        assert cmds[0].cycle <= 10
        # once, not every cycle (a reconnection on a starved host would add its own HOLD)
        assert all(c.hold and c.reason == "reconnect" for c in cmds[1:])
    assert bus.state_is("HOLD")()
    held = [j for j in window if j.robot == "ur5" and j.state == "HOLD"]
    assert held and all(j.positions == held[0].positions and not any(j.velocities) for j in held)

    # both processes announce themselves
    alive = {str(r.ok.key_expr) for r in zsession.liveliness().get(keys.all_alive(CELL), timeout=2.0) if r.ok}
    assert any(keys.parse(k).service == "gateway" for k in alive)
    assert any(keys.parse(k).service == "sim" for k in alive)
    assert gw.alive() and sim.alive()


def test_override_slows_the_robot_and_hold_stops_it_within_its_braking_distance(spawn, router, zsession, cell):
    from services.common.robot import RobotModel

    bus = Bus(zsession)
    bus.policy = (1.0, False)
    # A generous deadline: a test process starved for a moment must not hold the robots mid-measurement.
    _, sim, gw = start(spawn, router, "--start", "hold", gateway_args=("--deadline-cycles", "25"))
    seg = {r: Segment0(cell.robot(r)) for r in ROBOTS}
    models = {r: RobotModel(cell.robot(r)) for r in ROBOTS}

    def applied(value):
        return lambda: all((j := bus.latest(r)) and j.state == "RUN" and abs(j.override - value) < 1e-9 for r in ROBOTS)

    # 100 %: program time runs at wall-clock speed
    bus.wait(applied(1.0), "both robots running at 100 %")
    t0 = time.time_ns()
    bus.collect(joints=75)  # 0.3 s at 250 Hz
    for r in ROBOTS:
        assert tau_rate(bus, seg[r], r, 1.0, t0) == pytest.approx(1.0, abs=0.01)

    # 30 %: the same path, 0.3 times as fast
    bus.policy = (0.3, False)
    bus.wait(applied(0.3), "both robots at 30 %")
    t0 = time.time_ns()
    bus.collect(joints=75)
    for r in ROBOTS:
        assert tau_rate(bus, seg[r], r, 0.3, t0) == pytest.approx(0.3, abs=0.01)
        ovr = [c for c in bus.commands if c.robot == r and c.value == pytest.approx(0.3)]
        assert ovr and ovr[0].acked and ovr[0].reason == "override" and not ovr[0].hold
        assert 0 < ovr[0].latency_ns < 50e6 and 0 < ovr[0].rtt_ns < 50e6

    # back to 100 %, then HOLD at full speed
    bus.policy = (1.0, False)
    bus.wait(applied(1.0), "both robots back at 100 %")
    bus.policy = (0.0, True)
    bus.wait(lambda: any(v == (0.0, True) for v in bus.decided.values()), "the hold decision")
    c_hold = min(c for c, v in bus.decided.items() if v == (0.0, True))
    bus.wait(bus.state_is("HOLD"), "both robots held")
    t_held = time.time_ns()
    bus.collect(ticks=150)  # 0.3 s of the simulator's 500 Hz
    t_resume = time.time_ns()
    for r in ROBOTS:
        spec = cell.robot(r)
        sample = bus.cycles[c_hold][r]  # the joints the hold was decided on
        hold_cmd = next(c for c in bus.commands if c.robot == r and c.hold and c.reason == "override")
        # the first HOLD sent for this robot is on the first cycle decided so, or (a loaded machine: that cycle's
        # override for this robot came after the next one's, and the gateway keeps the newest) a cycle later; the
        # latency and the travel below are counted from the first decided cycle's joints either way
        assert hold_cmd.acked and c_hold <= hold_cmd.override_cycle <= c_hold + 1 and hold_cmd.reason == "override"
        latency = max((hold_cmd.stamp_ns + hold_cmd.rtt_ns - sample.stamp_ns) / 1e9, 1 / RATE)
        assert latency < 0.05, f"hold took {latency * 1e3:.1f} ms to be acknowledged"
        ticks = [(t.stamp_ns / 1e9, np.array(t.robots[r])) for t in bus.truth if sample.stamp_ns <= t.stamp_ns <= t_resume]
        tcp = [(t, models[r].fk(q)["tool"][:3, 3]) for t, q in ticks]
        steps = [(float(np.linalg.norm(b - a)), tb - ta) for (ta, a), (tb, b) in zip(tcp, tcp[1:])]
        travel = sum(d for d, _ in steps)
        v0 = steps[0][0] / steps[0][1]
        v_peak = max(d / dt for d, dt in steps)
        a = spec.brake_decel
        bound = v_peak * v_peak / (2 * a) + v_peak * latency + 0.002
        assert v0 > 0.3, f"{r}: the tool must be moving fast for this test ({v0:.2f} m/s)"
        assert 0.8 * v0 * v0 / (2 * a) <= travel <= bound, (r, travel, v0, v_peak, latency)
        # held: positions exactly constant from the stop until the resume
        stopped = [q for t, q in ticks if t * 1e9 >= t_held]
        assert len(stopped) > 50 and all(np.array_equal(q, stopped[0]) for q in stopped)
        assert bus.latest(r).state == "HOLD" and not any(bus.latest(r).velocities)

    # resume: OVR then RESUME, and the robots move again
    held_at = {r: bus.latest(r).positions for r in ROBOTS}
    bus.policy = (1.0, False)
    bus.wait(lambda: all(bus.latest(r).positions != held_at[r] for r in ROBOTS), "both robots moving again")
    for r in ROBOTS:
        resume = [c for c in bus.commands if c.robot == r and c.stamp_ns >= t_resume]
        assert resume and not resume[0].hold and resume[0].value == 1.0 and resume[0].acked
    bus.wait(applied(1.0), "both robots back at 100 %")
    t_quiet = time.time_ns()

    # the decider goes quiet: the deadline holds both robots
    bus.policy = None
    bus.wait(lambda: all(any(c.reason == "deadline" for c in bus.commands_since(t_quiet, r)) for r in ROBOTS), "deadline holds")
    bus.wait(bus.state_is("HOLD"), "both robots held by the deadline")
    for r in ROBOTS:
        cmds = bus.commands_since(t_quiet, r)
        assert (cmds[0].reason, cmds[0].hold, cmds[0].acked, cmds[0].override_cycle) == ("deadline", True, True, -1)
        assert all(c.hold for c in cmds), "nothing but holds once the decider is quiet"
    assert gw.alive() and sim.alive()


def test_sim_killed_and_restarted_the_gateway_reconnects_and_holds_first(spawn, router, zsession):
    bus = Bus(zsession)
    port, sim, gw = start(spawn, router)
    bus.policy = (1.0, False)
    bus.wait(lambda: all(any(not c.hold and c.acked for c in bus.commands if c.robot == r) for r in ROBOTS), "overrides applied")
    bus.wait(bus.state_is("RUN"), "both robots running")

    connects = gw.output().count("gateway connected to")
    sim.kill9()
    gw.wait_output("gateway lost controller")
    bus.drain()
    last_before = max(j.cycle for j in bus.joints)
    # overrides decided before the reconnection, arriving while the controller is away
    for r in ROBOTS:
        bus.pubs[r].put(encode(make_override(r, last_before, 1.0)))
    t_restart = time.time_ns()
    sim2 = spawn(["sim", TWO_ARM, "--port", port, "--truth", "--connect", router], name="sim2")
    sim2.wait_ready()
    bus.wait(lambda: gw.output().count("gateway connected to") > connects, "the reconnection")
    bus.wait(lambda: all(any(not c.hold for c in bus.commands_since(t_restart, r)) for r in ROBOTS), "resume after reconnect")
    bus.wait(bus.state_is("RUN"), "both robots running again")

    after = [j for j in bus.joints if j.cycle > last_before]
    assert after and min(j.cycle for j in after) == last_before + 1, "cycles go on increasing"
    assert all(j.stamp_ns > t_restart for j in after), "no sample from before the restart"
    assert all(j.cycle <= last_before for j in bus.joints if j.stamp_ns < t_restart)
    for r in ROBOTS:
        cmds = bus.commands_since(t_restart, r)
        assert (cmds[0].hold, cmds[0].reason) == (True, "reconnect")
        first_acked = next(c for c in cmds if c.acked)  # a starved host may need a second reconnection
        assert (first_acked.hold, first_acked.reason) == (True, "reconnect")
        # nothing decided before the reconnection was sent afterwards
        assert all(c.override_cycle == -1 or c.override_cycle > last_before for c in cmds)
        resumed = next(c for c in cmds if not c.hold)
        assert resumed.reason == "override" and resumed.acked
    assert "gateway lost controller" in gw.output()
    assert gw.alive()


def test_bad_overrides_are_rejected_and_never_applied(spawn, router, zsession):
    bus = Bus(zsession)
    _, sim, gw = start(spawn, router)

    def bad(cycle):
        if cycle % 2 or cycle < 3:
            return
        k = keys.override(CELL, "ur5")
        for payload in (
            encode(make_override("ur5", cycle - 3, 1.0)),  # stale: a later cycle is already decided
            encode(make_override("ur5", cycle + 1000, 1.0)),  # future
            encode(make_override("ur5", cycle, 1.0, cell="other")),  # wrong cell
            encode(make_override("ur10", cycle, 1.0)),  # ur10's payload on ur5's key
            encode(make_override("ur5", cycle, 1.5)),  # out of range
            b'{"cell": "two_arm", "robot": "ur5", "cycle": ',  # malformed
        ):
            zsession.put(k, payload)
        zsession.put(keys.override(CELL, "ghost"), encode(make_override("ghost", cycle, 1.0)))

    bus.extra = bad
    bus.policy = lambda c: (0.5 if (c // 25) % 2 == 0 else 0.4, False)
    bus.wait(lambda: all(any(not c.hold and c.acked for c in bus.commands if c.robot == r) for r in ROBOTS), "overrides applied")
    bus.run_for(1.5)

    values = {round(c.value, 9) for c in bus.commands if not c.hold}
    assert values <= {0.5, 0.4}, values
    # once the valid override took effect, the applied one never went above it
    ur5 = [j for j in bus.joints if j.robot == "ur5"]
    settled = next(i for i, j in enumerate(ur5) if j.override <= 0.5 + 1e-9 and j.state == "RUN")
    assert max(j.override for j in ur5[settled:]) <= 0.5 + 1e-9
    bus.wait(lambda: bus.commands[-1].rejected > 50, "the gateway to count more than 50 rejected overrides")
    out = gw.output()
    for kind in ("stale", "future", "cell", "robot", "range", "malformed"):
        assert f"rejected an override ({kind})" in out, kind
    assert out.count("rejected an override (stale)") <= 2, "reported once per kind, rate-limited"
    # still running: fresh joint states keep coming
    n = len(bus.joints)
    bus.wait(lambda: len(bus.joints) > n + 50, "more joint states")
    assert gw.alive()
