"""Pure steps of the worker and the aggregator."""

import numpy as np
import pytest
from msgspec.structs import replace

from conftest import TWO_ARM
from protocol.messages import DistanceReport, JointState, LinkDistance, ObstaclePose
from services.aggregator.core import Aggregator
from services.common.cell import load_cell
from services.common.engine import Scene
from services.common.program import trajectory
from services.common.robot import RobotModel
from services.worker.core import Worker, parse_shard

MS = 1_000_000


@pytest.fixture(scope="module")
def scene(two_arm):
    return Scene(two_arm)


def js(cell, robot, cycle, q, qd=None, stamp=None):
    n = len(q)
    return JointState(cell=cell.name, robot=robot, cycle=cycle, stamp_ns=stamp if stamp is not None else cycle * 4 * MS,
                      received_ns=cycle * 4 * MS, positions=tuple(q), velocities=tuple(qd or [0.0] * n), override=1.0, state="RUN")


Q5 = [-0.846, -1.0, 1.0, -1.57, -1.57, 0.0]
Q10 = [2.2, -1.6, 1.4, -1.37, -1.57, 0.0]


def test_worker_reports_the_engine_answer(two_arm, scene):
    w = Worker(two_arm, "ur5", scene=scene)
    assert w.compute() is None
    w.on_joints(js(two_arm, "ur5", 1, Q5))
    w.on_joints(js(two_arm, "ur10", 1, Q10))
    rep = w.compute()
    scene.set_robot("ur5", Q5)
    scene.set_robot("ur10", Q10)
    ref = scene.exhaustive("ur5")
    assert rep.cycle == 1 and rep.shard == "0of1" and rep.unknown == ()
    assert abs(rep.distance - ref.distance) <= 1e-9 and rep.link == ref.link
    assert set(rep.links) == set(ref.links)
    assert w.compute() is None  # each cycle once


def test_a_worker_fed_the_robots_of_one_cell_joints_reports_as_fed_one_joint_state_each(two_arm):
    """The gateway's one message a cycle, through the codec, to the step element by element: the same reports, cycle after
    cycle, as JointStates that came one a sample (schema version 3), moving robots included."""
    from protocol.messages import CellJoints, decode, encode

    rng = np.random.default_rng(8)
    per_robot, per_cycle = Worker(two_arm, "ur10"), Worker(two_arm, "ur10")
    for c in range(1, 8):
        states = tuple(js(two_arm, r, c, (np.array(q) + rng.uniform(-0.1, 0.1, 6)).tolist(), rng.uniform(-0.5, 0.5, 6).tolist())
                       for r, q in (("ur5", Q5), ("ur10", Q10)))
        for s in states:
            assert per_robot.on_joints(decode(encode(s), JointState)) is None
        for s in decode(encode(CellJoints(cell=two_arm.name, cycle=c, robots=states)), CellJoints).robots:
            assert per_cycle.on_joints(s) is None
        a, b = per_robot.compute(), per_cycle.compute()
        assert a.inputs == {"ur5": c, "ur10": c} and replace(a, compute_ns=0) == replace(b, compute_ns=0)


def test_worker_takes_the_newest_cycle_and_counts_skips(two_arm, scene):
    w = Worker(two_arm, "ur5", scene=scene)
    for c in (1, 2, 3, 4):
        w.on_joints(js(two_arm, "ur10", c, Q10))
        w.on_joints(js(two_arm, "ur5", c, Q5))
        if c == 1:
            assert w.compute().skipped == 0
    rep = w.compute()
    assert rep.cycle == 4 and rep.skipped == 2
    assert w.on_joints(js(two_arm, "ur5", 2, Q5)) is not None  # older than what it has


def test_worker_refuses_bad_joint_states(two_arm, scene):
    w = Worker(two_arm, "ur5", scene=scene)
    assert "3 values" in w.on_joints(js(two_arm, "ur5", 1, [0.0, 0.0, 0.0]))
    assert "unknown" in w.on_joints(JointState(cell="other", robot="ur5", cycle=1, stamp_ns=0, received_ns=0, positions=tuple(Q5),
                                               velocities=(0.0,) * 6, override=1.0, state="RUN"))
    assert w.state.rejected == 2 and w.compute() is None


def test_worker_other_robot_missing_is_unknown(two_arm, scene):
    w = Worker(two_arm, "ur5", scene=scene)
    w.on_joints(js(two_arm, "ur5", 10, Q5))
    rep = w.compute()
    assert rep.unknown == ("ur10",)
    assert not rep.other.startswith("ur10:")


def test_dynamic_obstacle_pose_age(panel):
    cell = panel
    w = Worker(cell, "xarm7")
    q = cell.robots[0].program.waypoints[2].q
    w.on_joints(js(cell, "xarm7", 1, q, stamp=1_000 * MS))
    assert w.compute().unknown == ("obstacle:clamp",)  # never received
    pose = ObstaclePose(cell="panel", obstacle="clamp", stamp_ns=999 * MS, position=(0.37, 0.0, 0.47))
    assert w.on_obstacle(pose) is None
    w.on_joints(js(cell, "xarm7", 2, q, stamp=1_004 * MS))
    rep = w.compute()
    assert rep.unknown == () and rep.other == "obstacle:clamp" and rep.distance < 0.05
    # too old against the joints' own stamp (max_pose_age_s 0.1)
    w.on_joints(js(cell, "xarm7", 3, q, stamp=1_200 * MS))
    assert w.compute().unknown == ("obstacle:clamp",)
    assert "static" in w.on_obstacle(ObstaclePose(cell="panel", obstacle="panel", stamp_ns=0, position=(0.0, 0.0, 0.0)))


def test_shards_union_equals_single_worker(two_arm, scene):
    single = Worker(two_arm, "ur10", scene=scene)
    shards = [Worker(two_arm, "ur10", parse_shard(f"{k}/3"), scene=scene) for k in range(3)]
    for w in [single, *shards]:
        w.on_joints(js(two_arm, "ur5", 1, Q5))
        w.on_joints(js(two_arm, "ur10", 1, Q10))
    whole = single.compute()
    parts = [w.compute() for w in shards]
    merged = {ln: v for p in parts for ln, v in p.links.items()}
    assert merged == whole.links
    assert min(p.distance for p in parts) == whole.distance
    assert {p.shard for p in parts} == {"0of3", "1of3", "2of3"}
    with pytest.raises(ValueError):
        parse_shard("3/3")


def test_worker_gives_witness_velocities_from_the_joints_it_used(two_arm):
    """Along the programs, each report's witness velocities equal the model's point velocities at the joints of
    its inputs (FK redone here through RobotModel.frames, not the engine's poses); the other robot's point too."""
    w = Worker(two_arm, "ur5")
    models = {r.id: RobotModel(r) for r in two_arm.robots}
    trajs = {r.id: trajectory(r) for r in two_arm.robots}
    seen_other_robot_moving = 0
    for k, tau in enumerate(np.arange(0.0, 6.6, 0.1)):
        sent = {}
        for r in two_arm.robots:
            q, qd = trajs[r.id].position(tau), trajs[r.id].velocity(tau)
            sent[r.id] = (q, qd)
            w.on_joints(js(two_arm, r.id, k + 1, q.tolist(), qd.tolist()))
        rep = w.compute()
        q, qd = sent["ur5"]
        assert np.allclose(rep.point_velocity, models["ur5"].point_velocity(q, qd, rep.link, rep.point), atol=1e-12)
        kind, _, name = rep.other.partition(":")
        if kind == "ur10":
            q10, qd10 = sent["ur10"]
            want = models["ur10"].point_velocity(q10, qd10, name, rep.other_point)
            assert np.allclose(rep.other_velocity, want, atol=1e-12)
            seen_other_robot_moving += np.linalg.norm(want) > 1e-3
        else:
            assert rep.other_velocity == (0.0, 0.0, 0.0)  # static obstacles
    assert seen_other_robot_moving > 3


def test_worker_gives_a_dynamic_obstacle_its_published_velocity(panel):
    cell = panel
    w = Worker(cell, "xarm7")
    q = cell.robots[0].program.waypoints[2].q
    w.on_obstacle(ObstaclePose(cell="panel", obstacle="clamp", stamp_ns=999 * MS, position=(0.37, 0.0, 0.47), velocity=(0.0, -0.3, 0.0)))
    w.on_joints(js(cell, "xarm7", 1, q, stamp=1_000 * MS))
    rep = w.compute()
    assert rep.other == "obstacle:clamp" and rep.other_velocity == (0.0, -0.3, 0.0) and rep.point_velocity == (0.0, 0.0, 0.0)
    w.on_obstacle(ObstaclePose(cell="panel", obstacle="clamp", stamp_ns=1_001 * MS, position=(0.37, 0.0, 0.47)))  # no velocity given
    w.on_joints(js(cell, "xarm7", 2, q, stamp=1_004 * MS))
    assert w.compute().other_velocity == (0.0, 0.0, 0.0)


def test_worker_refuses_joint_velocities_of_the_wrong_length(two_arm, scene):
    w = Worker(two_arm, "ur5", scene=scene)
    why = w.on_joints(replace(js(two_arm, "ur5", 1, Q5), velocities=(0.0,) * 5))
    assert "5 velocities, expected 6" in why and w.compute() is None


def report(cell, robot, shard, cycle, distance=0.3, link="forearm_link", other="obstacle:block", p=(0.0, 0.0, 0.5), q=None,
           vp=(0.0, 0.0, 0.0), vq=(0.0, 0.0, 0.0), inputs=None):
    q = q or (p[0] + distance, p[1], p[2])
    return DistanceReport(cell=cell.name, robot=robot, shard=shard, cycle=cycle, stamp_ns=cycle * 4 * MS, distance=distance,
                          link=link, other=other, point=p, other_point=q, point_velocity=tuple(vp), other_velocity=tuple(vq),
                          links={link: LinkDistance(distance, other)}, compute_ns=1, inputs=inputs or {robot: cycle})


def test_aggregator_waits_for_every_shard(tmp_path):
    import yaml
    from pathlib import Path

    d = yaml.safe_load(Path(TWO_ARM).read_text())
    for r in d["robots"]:
        r["tool"]["mesh"] = str(Path(TWO_ARM).parent / r["tool"]["mesh"])
    d["sharding"] = {"ur10": 2}
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(d))
    cell = load_cell(p)
    agg = Aggregator(cell, deadline_ns=8 * MS)
    out, why = agg.on_report(report(cell, "ur10", "0of2", 5, 0.4), now_ns=1 * MS)
    assert out == [] and why is None
    out, _ = agg.on_report(report(cell, "ur10", "1of2", 5, 0.2, link="tool"), now_ns=2 * MS)
    assert len(out) == 1 and out[0].complete and out[0].distance == 0.2 and out[0].link == "tool"
    # a cycle whose second shard never comes: incomplete at the deadline, distance 0, shard named
    agg.on_report(report(cell, "ur10", "0of2", 6, 0.4), now_ns=5 * MS)
    assert agg.tick(now_ns=12 * MS) == []
    late = agg.tick(now_ns=13 * MS)
    assert len(late) == 1 and not late[0].complete and late[0].distance == 0.0 and late[0].missing == ("1of2",)
    assert agg.tick(now_ns=14 * MS) == []  # published once
    _, why = agg.on_report(report(cell, "ur10", "2of2", 7), now_ns=21 * MS)
    assert "unknown shard" in why
    out, _ = agg.on_report(report(cell, "ur10", "1of2", 6, 0.1), now_ns=22 * MS)
    assert out == []  # cycle 6 was published (incomplete): a late shard does not publish it again


def test_aggregator_unknown_objects_make_it_incomplete(two_arm):
    agg = Aggregator(two_arm, deadline_ns=8 * MS)
    rep = replace(report(two_arm, "ur5", "0of1", 1), unknown=("ur10",))
    out, _ = agg.on_report(rep, 0)
    assert not out[0].complete and out[0].distance == 0.0 and "unknown:ur10" in out[0].missing


def test_approach_sign_and_link_speed_from_the_report_velocities(two_arm):
    p = np.array([0.2, -0.3, 0.5])
    v = np.array([0.3, 0.1, -0.2])
    for sign in (+1, -1):
        agg = Aggregator(two_arm, deadline_ns=8 * MS)
        # the obstacle point lies along the link point's own velocity (approach) or against it (recede)
        other = p + sign * 0.2 * v / np.linalg.norm(v)
        out, _ = agg.on_report(report(two_arm, "ur5", "0of1", 1, 0.2, link="tool", p=tuple(p), q=tuple(other), vp=v), 0)
        c = out[0]
        assert c.complete and np.allclose(c.point_velocity, v) and c.other_velocity == (0.0, 0.0, 0.0)
        assert c.approach_speed == pytest.approx(sign * np.linalg.norm(v))
        assert c.link_speed == pytest.approx(np.linalg.norm(v))
    # both points moving: the relative velocity along the separation counts
    agg = Aggregator(two_arm, deadline_ns=8 * MS)
    out, _ = agg.on_report(report(two_arm, "ur5", "0of1", 1, 0.3, p=(0.0, 0.0, 0.5), q=(0.3, 0.0, 0.5), vp=(0.1, 0.0, 0.0),
                                  vq=(-0.2, 0.5, 0.0), other="ur10:tool"), 0)
    assert out[0].approach_speed == pytest.approx(0.3) and out[0].other_velocity == (-0.2, 0.5, 0.0)


def test_finite_differences_of_the_link_speed(two_arm):
    agg = Aggregator(two_arm, deadline_ns=8 * MS)
    speeds = (0.1, 0.2, 0.4)
    for cyc, speed in enumerate(speeds, start=1):
        out, _ = agg.on_report(report(two_arm, "ur5", "0of1", cyc, vp=(speed, 0.0, 0.0)), 0)
    c = out[0]
    dt = 4e-3  # report stamps 4 ms apart
    assert c.link_accel == pytest.approx((0.4 - 0.2) / dt)
    assert c.link_jerk == pytest.approx(((0.4 - 0.2) / dt - (0.2 - 0.1) / dt) / dt)


def test_another_robots_report_makes_a_silent_robots_cycle_known(two_arm):
    """The ur5's worker is gone: the ur10's reports say they used the ur5's cycles, so those go out incomplete."""
    agg = Aggregator(two_arm, deadline_ns=16 * MS)
    agg.on_report(report(two_arm, "ur5", "0of1", 2), now_ns=0)
    agg.on_report(report(two_arm, "ur10", "0of1", 2), now_ns=0)
    agg.on_report(report(two_arm, "ur10", "0of1", 3, inputs={"ur10": 3, "ur5": 3}), now_ns=4 * MS)
    assert agg.tick(now_ns=19 * MS) == []
    late = agg.tick(now_ns=20 * MS)
    assert [(c.robot, c.cycle, c.complete, c.missing, c.distance) for c in late] == [("ur5", 3, False, ("0of1",), 0.0)]


def test_a_robot_that_goes_silent_is_incomplete_once_a_deadline(panel):
    cell = panel
    agg = Aggregator(cell, deadline_ns=40 * MS)  # 4 cycles at 100 Hz
    out, _ = agg.on_report(report(cell, "xarm7", "0of1", 7), now_ns=0)
    assert out[0].complete
    assert agg.tick(now_ns=39 * MS) == []
    late = agg.tick(now_ns=40 * MS)
    assert [(c.cycle, c.complete, c.missing) for c in late] == [(8, False, ("0of1",))]
    assert agg.tick(now_ns=79 * MS) == []
    assert [c.cycle for c in agg.tick(now_ns=80 * MS)] == [9]
    # the worker comes back: its cycles are newer than any the silence spoke for
    out, _ = agg.on_report(report(cell, "xarm7", "0of1", 17), now_ns=90 * MS)
    assert out[0].complete and out[0].cycle == 17
    # a deadline shorter than a cycle does not get ahead of the real cycles: silence waits two cycles
    quick = Aggregator(cell, deadline_ns=1 * MS)
    quick.on_report(report(cell, "xarm7", "0of1", 1), now_ns=0)
    assert quick.tick(now_ns=10 * MS) == []
    out, _ = quick.on_report(report(cell, "xarm7", "0of1", 2), now_ns=10 * MS)
    assert out[0].complete
