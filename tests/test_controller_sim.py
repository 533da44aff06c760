"""Controller simulator: the pure core (time scaling, ramp, braking, requests) and the TCP server process."""

from __future__ import annotations

import math
import random
import socket
import time

import numpy as np
import pytest

from conftest import PANEL, TWO_ARM, free_port
from protocol import ascii as A
from services.common.cell import Program, quat_matrix
from services.common.program import Trajectory, motion_pose, motion_velocity, trajectory
from services.controller_sim.core import ControllerSim, RobotSim, matrix_quat, tcp_speed_function


def const_speed(v):
    """A nominal tool speed of v m/s whenever the joints move: braking distance has a closed form."""
    return lambda q, dq: v if np.any(dq) else 0.0


def make_sim(cell, v=None, **kw):
    speeds = {r.id: const_speed(v) for r in cell.robots} if v is not None else None
    return ControllerSim(cell, tcp_speed=speeds, **kw)


def run_for(sim, seconds):
    for _ in range(int(round(seconds / sim.dt))):
        sim.step()


def line(req) -> bytes:
    return A.encode_request(req)


def reply(sim, req):
    out, ok = sim.handle_line(line(req))
    return A.parse_reply(out), ok


# --- core ---------------------------------------------------------------------


def test_full_override_follows_the_program(two_arm):
    sim = make_sim(two_arm, v=1.0, start_ns=1_000)
    run_for(sim, 0.5)
    for r in sim.robots.values():
        assert r.tau == pytest.approx(0.5, abs=1e-9)
        assert r.state == A.RUN
        np.testing.assert_allclose(r.positions, r.traj.position(0.5))
        np.testing.assert_allclose(r.velocities, r.traj.velocity(0.5))
    assert sim.tick == 250
    assert sim.time_ns == 1_000 + 250 * sim.tick_ns


def test_override_ramps_at_the_configured_rate_and_scales_tau(two_arm):
    sim = make_sim(two_arm, v=1.0, ramp=4.0)
    run_for(sim, 0.2)
    rep, ok = reply(sim, A.OverrideCommand(7, "ur5", 30.0))
    assert ok and rep == A.Ack(7, "OVR", "30")
    ur5, ur10 = sim.robots["ur5"], sim.robots["ur10"]
    run_for(sim, 0.1)
    assert ur5.s == pytest.approx(0.6, abs=1e-9)  # 4 /s for 0.1 s
    run_for(sim, 0.1)
    assert ur5.s == pytest.approx(0.3)
    tau0 = ur5.tau
    run_for(sim, 0.5)
    assert ur5.tau - tau0 == pytest.approx(0.15, abs=1e-9)
    np.testing.assert_allclose(ur5.velocities, ur5.traj.velocity(ur5.tau) * 0.3)
    assert ur10.s == 1.0 and ur10.tau == pytest.approx(0.9)
    assert sim.joint_reply(1).robots[0].override_percent == pytest.approx(30.0)


def test_positions_never_jump_whatever_the_commands(two_arm):
    sim = make_sim(two_arm)
    rng = random.Random(3)
    r = sim.robots["ur5"]
    qmax = max(np.abs(r.traj.velocity(t)).max() for t in np.linspace(0, r.traj.duration, 400))
    prev = r.positions.copy()
    for k in range(1500):
        if k % 50 == 0:
            cmd = rng.choice(
                [A.OverrideCommand(k, "ur5", rng.uniform(0, 100)), A.HoldCommand(k, "ur5"), A.ResumeCommand(k, "ur5")]
            )
            sim.handle(cmd)
        sim.step()
        assert np.abs(r.positions - prev).max() <= qmax * sim.dt * 1.01 + 1e-12
        prev = r.positions.copy()


def test_hold_brakes_at_the_tool_deceleration_then_stays_until_resume(two_arm):
    v = 1.2
    sim = make_sim(two_arm, v=v)
    run_for(sim, 0.5)
    r = sim.robots["ur10"]  # brake_decel 2.5 (the UR5 waits at home for the first 3 s)
    assert r.spec.brake_decel == 2.5
    tau0 = r.tau
    rep, _ = reply(sim, A.HoldCommand(3, "ur10"))
    assert rep == A.Ack(3, "HOLD", "STOPPING")
    t_stop = v / r.spec.brake_decel
    run_for(sim, t_stop * 0.5)
    assert r.state == A.STOPPING
    assert r.s == pytest.approx(0.5, abs=0.01)
    run_for(sim, t_stop * 0.5 + 2 * sim.dt)
    assert r.state == A.HOLD and r.s == 0.0
    # tool travel = v * dtau at constant nominal speed; v^2 / (2 a) up to one tick of discretisation
    travel = v * (r.tau - tau0)
    assert travel == pytest.approx(v * v / (2 * r.spec.brake_decel), abs=v * sim.dt)
    held = r.positions.copy()
    run_for(sim, 0.3)
    assert np.array_equal(r.positions, held) and not np.any(r.velocities)
    assert {j.robot: j.state for j in sim.joint_reply(1).robots}["ur10"] == A.HOLD
    rep, _ = reply(sim, A.ResumeCommand(4, "ur10"))
    assert rep == A.Ack(4, "RESUME", "RUN")
    run_for(sim, 0.1)
    assert r.s == pytest.approx(0.4) and r.state == A.RUN  # back up at the ramp rate
    assert not np.array_equal(r.positions, held)


def test_hold_with_real_kinematics_stops_within_the_braking_distance(two_arm):
    from services.common.robot import RobotModel

    for rid, moving_at in (("ur10", 1.0), ("ur5", 3.5)):
        sim = ControllerSim(two_arm)
        run_for(sim, moving_at)
        r = sim.robots[rid]
        model = RobotModel(r.spec)
        tcp = lambda: model.fk(r.positions)["tool"][:3, 3].copy()
        p, v0 = tcp(), r.nominal_tcp_speed() * r.s
        assert v0 > 0.3, "the test needs the tool moving"
        sim.handle(A.HoldCommand(1, rid))
        travel = 0.0
        for _ in range(2000):
            sim.step()
            q = tcp()
            travel += float(np.linalg.norm(q - p))
            p = q
            if r.state == A.HOLD:
                break
        assert r.state == A.HOLD
        bound = v0 * v0 / (2 * r.spec.brake_decel)
        assert bound - 1e-4 <= travel <= bound * 1.01 + v0 * sim.dt


def test_tcp_speed_matches_finite_difference_of_fk(two_arm):
    from services.common.robot import RobotModel

    spec = two_arm.robot("ur10")
    traj = trajectory(spec)
    speed = tcp_speed_function(spec)
    model = RobotModel(spec)
    h = 1e-5
    for tau in (0.3, 1.0, 1.7):
        p = lambda t: model.fk(traj.position(t))["tool"][:3, 3]
        fd = np.linalg.norm(p(tau + h) - p(tau - h)) / (2 * h)
        assert speed(traj.position(tau), traj.velocity(tau)) == pytest.approx(fd, rel=1e-5)


def test_program_end_is_done_and_a_loop_program_goes_on(two_arm):
    sim = make_sim(two_arm, v=1.0)
    run_for(sim, max(r.traj.duration for r in sim.robots.values()) + 0.2)
    for r in sim.robots.values():
        assert r.state == A.DONE
        assert not np.any(r.velocities)
        np.testing.assert_allclose(r.positions, r.traj.position(r.traj.duration))
    assert reply(sim, A.HoldCommand(2, "ur5"))[0] == A.Ack(2, "HOLD", "DONE")
    spec = two_arm.robot("ur10")
    looped = Trajectory(Program(spec.program.waypoints, loop=True))
    r = RobotSim(spec, looped, const_speed(1.0), ramp=4.0)
    for _ in range(int(6.0 / 0.002)):
        r.step(0.002)
    assert r.state == A.RUN
    np.testing.assert_allclose(r.positions, looped.position(6.0), atol=1e-9)


def test_start_held_waits_for_resume(two_arm):
    sim = make_sim(two_arm, v=1.0, start_held=True)
    q0 = {rid: r.positions.copy() for rid, r in sim.robots.items()}
    run_for(sim, 0.2)
    assert all(r.state == A.HOLD and np.array_equal(r.positions, q0[rid]) for rid, r in sim.robots.items())
    sim.handle(A.ResumeCommand(1, "ur10"))
    run_for(sim, 0.3)
    assert sim.robots["ur10"].state == A.RUN and sim.robots["ur10"].s == 1.0
    assert sim.robots["ur5"].state == A.HOLD


def test_resync_pauses_instead_of_jumping(two_arm):
    sim = make_sim(two_arm, v=1.0, start_ns=0)
    run_for(sim, 0.1)
    tau = sim.robots["ur5"].tau
    sim.resync(5_000_000_000)
    assert not sim.due(5_000_000_000 - 1)
    sim.step()
    assert sim.robots["ur5"].tau == pytest.approx(tau + sim.dt)
    assert sim.time_ns == 5_000_000_000


def test_requests_get_exactly_one_reply_each(two_arm):
    sim = make_sim(two_arm, v=1.0, start_ns=10**18)
    run_for(sim, 0.01)
    rep, ok = reply(sim, A.JointRequest(5))
    assert ok and isinstance(rep, A.JointReply) and rep.seq == 5 and rep.time_ns == sim.time_ns
    assert [b.robot for b in rep.robots] == ["ur5", "ur10"]
    assert rep.robots[0].positions == tuple(sim.robots["ur5"].positions.tolist())
    # the per-tick cache splices the seq correctly
    big = A.MAX_SEQ
    assert A.parse_reply(sim.handle_line(line(A.JointRequest(big)))[0]).seq == big
    assert reply(sim, A.Ping(9)) == (A.Ack(9, "PING"), True)
    rep, ok = reply(sim, A.DistanceNotice(10, "ur10", 0.25, "forearm_link", 0.5))
    assert ok and rep == A.Ack(10, "DIST") and sim.robots["ur10"].distance.distance == 0.25
    rep, ok = reply(sim, A.OverrideCommand(11, "ur7", 50.0))
    assert not ok and rep.seq == 11 and rep.code == A.UNKNOWN_ROBOT and "ur7" in rep.message
    assert sim.robots["ur5"].target == 1.0
    for bad, seq in [(b"OVR 12 ur5 150\n", 12), (b"FOO 13\n", 13), (b"JPOS?\n", None), (b"\x00\xff\n", None)]:
        out, ok = sim.handle_line(bad)
        err = A.parse_reply(out)
        assert not ok and isinstance(err, A.ErrorReply) and err.seq == seq, (bad, err)
    assert sim.robots["ur5"].target == 1.0  # OVR 150 was refused, not clamped
    (too_long,) = A.LineBuffer().feed(b"JPOS? 77 " + b"x" * 5000 + b"\n")
    err = A.parse_reply(sim.handle_line(too_long)[0])
    assert err.code == A.TOOLONG and err.seq == 77


def test_truth_and_obstacle_poses(panel):
    cell = panel
    sim = ControllerSim(cell, tcp_speed={"xarm7": const_speed(1.0)}, start_ns=1_000_000_000)
    run_for(sim, 0.02)
    t = sim.truth_tick()
    assert sim.truth([t]).ticks == (t,)
    assert t.tick == 10 and t.stamp_ns == sim.time_ns and set(t.robots) == {"xarm7"}
    assert len(t.robots["xarm7"]) == 7
    clamp = cell.obstacle("clamp")
    # the scripted obstacles' timeline starts with the first tick a robot runs
    t0 = sim.motion_start_ns
    assert t0 == 1_000_000_000 + sim.tick_ns
    assert set(t.obstacles) == {"clamp"}
    np.testing.assert_allclose(t.obstacles["clamp"][:3], motion_pose(clamp.motion, (sim.time_ns - t0) / 1e9)[:3, 3])
    for secs in (0.0, 2.5, 5.0):
        (pose,) = sim.obstacle_poses(t0 + int(secs * 1e9))
        assert pose.obstacle == "clamp"
        want = motion_pose(clamp.motion, secs)
        np.testing.assert_allclose(pose.position, want[:3, 3], atol=1e-12)
        np.testing.assert_allclose(quat_matrix(pose.position, pose.orientation), want, atol=1e-9)
        np.testing.assert_allclose(pose.velocity, motion_velocity(clamp.motion, secs), atol=1e-12)


def test_matrix_quat_round_trips():
    rng = np.random.default_rng(1)
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        m = quat_matrix((0, 0, 0), q)
        back = matrix_quat(m[:3, :3])
        assert math.isclose(abs(float(np.dot(back, q))), 1.0, abs_tol=1e-9)


# --- the process --------------------------------------------------------------


class Client:
    def __init__(self, port):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        self.buf = A.LineBuffer()
        self.lines = []

    def send(self, data: bytes):
        self.sock.sendall(data)

    def readline(self) -> bytes:
        while not self.lines:
            data = self.sock.recv(65536)
            if not data:
                raise EOFError("sim closed the connection")
            self.lines += self.buf.feed(data)
        return self.lines.pop(0)

    def ask(self, req):
        self.send(A.encode_request(req))
        return A.parse_reply(self.readline())

    def close(self):
        self.sock.close()


def check_serves(port, seq=1000):
    c = Client(port)
    try:
        rep = c.ask(A.JointRequest(seq))
        assert isinstance(rep, A.JointReply) and rep.seq == seq and len(rep.robots) == 2
        assert c.ask(A.OverrideCommand(seq + 1, "ur5", 55.5)) == A.Ack(seq + 1, "OVR", "55.5")
        assert c.ask(A.Ping(seq + 2)) == A.Ack(seq + 2, "PING")
    finally:
        c.close()


@pytest.fixture
def sim_port(spawn):
    port = free_port()
    pr = spawn(["sim", TWO_ARM, "--port", port])
    pr.wait_output(f"sim listening on 127.0.0.1:{port}")
    yield port
    assert pr.alive(), pr.output()
    assert pr.stop() == 0


def test_garbage_gets_errors_and_the_sim_keeps_serving(sim_port):
    port = sim_port
    keeper = Client(port)  # a well-behaved client connected throughout
    assert isinstance(keeper.ask(A.JointRequest(1)), A.JointReply)

    # random bytes, newline-terminated so that each chunk is a line to answer
    c = Client(port)
    rng = random.Random(7)
    for k in range(20):
        junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))).replace(b"\n", b"") + b"\n"
        c.send(junk)
        err = A.parse_reply(c.readline())
        assert isinstance(err, A.ErrorReply) and err.code in (A.BADLINE, A.TOOLONG, A.RANGE), junk
    # an over-long line is refused as soon as it is known to be too long, the next line is served
    c.send(b"JPOS? 41 " + b"9" * 10000 + b"\nPING 42\n")
    err = A.parse_reply(c.readline())
    assert err == A.ErrorReply(41, A.TOOLONG, err.message)
    assert A.parse_reply(c.readline()) == A.Ack(42, "PING")
    c.close()

    # a partial line, then the client stops sending: the partial line still gets its one reply
    c = Client(port)
    c.send(b"JPOS? 5")
    c.sock.shutdown(socket.SHUT_WR)
    err = A.parse_reply(c.readline())
    assert isinstance(err, A.ErrorReply) and err.code == A.BADLINE and "without a newline" in err.message
    with pytest.raises(EOFError):
        c.readline()
    c.close()

    # a partial line, then a hard disconnect (RST)
    c = Client(port)
    c.send(b"OVR 9 ur5 5")
    c.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
    c.close()

    assert isinstance(keeper.ask(A.JointRequest(2)), A.JointReply)
    check_serves(port)
    keeper.close()


def test_too_many_errors_or_unread_replies_drop_only_that_client(sim_port, spawn):
    port = sim_port
    keeper = Client(port)

    # consecutive invalid lines: answered one by one, then the connection is closed
    c = Client(port)
    c.send(b"nonsense\n" * 200)
    replies = []
    with pytest.raises(EOFError):
        while True:
            replies.append(A.parse_reply(c.readline()))
    assert 1 <= len(replies) <= 70 and all(isinstance(r, A.ErrorReply) for r in replies)
    assert "in a row" in replies[-1].message
    c.close()

    # a flood of valid requests from a client that never reads: dropped once its backlog is too big
    c = socket.create_connection(("127.0.0.1", port))
    c.setblocking(False)
    chunk = b"".join(b"JPOS? %d\n" % i for i in range(1000))
    end = time.monotonic() + 15
    dropped = False
    while time.monotonic() < end and not dropped:
        try:
            c.send(chunk)
        except BlockingIOError:
            # while the flood is held up, the other client is still served promptly
            t = time.monotonic()
            assert isinstance(keeper.ask(A.JointRequest(3)), A.JointReply)
            assert time.monotonic() - t < 0.5
            time.sleep(0.01)
        except (ConnectionResetError, BrokenPipeError):
            dropped = True
    assert dropped, "a client that never reads must be dropped"
    c.close()
    assert isinstance(keeper.ask(A.JointRequest(4)), A.JointReply)
    check_serves(port)
    keeper.close()


def test_bad_cell_and_busy_port_fail_with_one_line(spawn, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("cell: x\nrobots: 3\n")
    pr = spawn(["sim", str(bad), "--port", free_port()])
    assert pr.p.wait(20) == 2
    out = pr.output().strip().splitlines()
    assert len(out) == 1 and out[0].startswith("error:") and "robots" in out[0]

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        pr = spawn(["sim", TWO_ARM, "--port", port])
        assert pr.p.wait(20) == 1
        out = pr.output().strip().splitlines()
        assert len(out) == 1 and f"cannot listen on 127.0.0.1:{port}" in out[0]


def test_sim_publishes_truth_every_tick_and_plays_dynamic_obstacles(spawn, router, zsession, panel):
    import zenoh

    from protocol import keys
    from protocol.messages import ObstaclePose, SimTruth, decode

    cell = panel
    poses = zsession.declare_subscriber(keys.all_obstacle_poses("panel"), zenoh.handlers.FifoChannel(100_000))
    truth = zsession.declare_subscriber(keys.sim_truth("panel"), zenoh.handlers.FifoChannel(100_000))
    # a second simulator of the same cell with --no-obstacles: the pose rate shows it stays quiet
    quiet = spawn(["sim", PANEL, "--port", free_port(), "--no-obstacles", "--connect", router])
    sim = spawn(["sim", PANEL, "--port", free_port(), "--truth", "--connect", router])
    quiet.wait_output("sim listening on")
    sim.wait_output("sim listening on")
    got_p, got_t = [], []
    end = time.monotonic() + 10
    while time.monotonic() < end and (len(got_p) < 10 or len(got_t) < 30):
        while (s := poses.try_recv()) is not None:
            got_p.append(decode(s.payload.to_bytes(), ObstaclePose))
        while (s := truth.try_recv()) is not None:
            got_t.extend(decode(s.payload.to_bytes(), SimTruth).ticks)
        time.sleep(0.01)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.0:
        while (s := poses.try_recv()) is not None:
            got_p.append(decode(s.payload.to_bytes(), ObstaclePose))
        while (s := truth.try_recv()) is not None:
            got_t.extend(decode(s.payload.to_bytes(), SimTruth).ticks)
        time.sleep(0.01)
    span_p = (got_p[-1].stamp_ns - got_p[0].stamp_ns) / 1e9
    assert all(p.obstacle == "clamp" for p in got_p)
    assert 70 <= (len(got_p) - 1) / span_p <= 130, "one publisher at about 100 Hz"
    assert all(b.stamp_ns > a.stamp_ns for a, b in zip(got_p, got_p[1:]))
    clamp = cell.obstacle("clamp")
    stops = {tuple(pt.pose[:3, 3]) for pt in clamp.motion.points}
    lo = np.min([pt.pose[:3, 3] for pt in clamp.motion.points], axis=0) - 1e-9
    hi = np.max([pt.pose[:3, 3] for pt in clamp.motion.points], axis=0) + 1e-9
    for p in got_p:
        assert np.all(lo <= p.position) and np.all(np.array(p.position) <= hi), "on the scripted path"
        if p.velocity == (0.0, 0.0, 0.0):
            assert tuple(p.position) in stops
    ticks = [t.tick for t in got_t]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks))), "the truth of every tick"
    rate_t = (len(got_t) - 1) / ((got_t[-1].stamp_ns - got_t[0].stamp_ns) / 1e9)
    assert rate_t == pytest.approx(500, rel=0.01)  # controller time: exactly the tick rate
    assert set(got_t[0].robots) == {"xarm7"} and len(got_t[0].robots["xarm7"]) == 7
