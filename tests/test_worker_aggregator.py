"""Pure steps of the worker and the aggregator."""

import numpy as np
import pytest
from msgspec.structs import replace

from conftest import PANEL, TWO_ARM
from protocol.messages import DistanceReport, JointState, LinkDistance, ObstaclePose
from services.aggregator.core import Aggregator
from services.common.cell import load_cell
from services.common.engine import Scene
from services.common.robot import RobotModel
from services.worker.core import Worker, parse_shard

MS = 1_000_000


@pytest.fixture(scope="module")
def two_arm():
    return load_cell(TWO_ARM)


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


def test_dynamic_obstacle_pose_age():
    cell = load_cell(PANEL)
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


def report(cell, robot, shard, cycle, distance=0.3, link="forearm_link", other="obstacle:block", p=(0.0, 0.0, 0.5), q=None):
    q = q or (p[0] + distance, p[1], p[2])
    return DistanceReport(cell=cell.name, robot=robot, shard=shard, cycle=cycle, stamp_ns=cycle * 4 * MS, distance=distance,
                          link=link, other=other, point=p, other_point=q, links={link: LinkDistance(distance, other)}, compute_ns=1)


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
    agg.on_joints(js(cell, "ur10", 5, Q10), now_ns=0)
    out, why = agg.on_report(report(cell, "ur10", "0of2", 5, 0.4), now_ns=1 * MS)
    assert out == [] and why is None
    out, _ = agg.on_report(report(cell, "ur10", "1of2", 5, 0.2, link="tool"), now_ns=2 * MS)
    assert len(out) == 1 and out[0].complete and out[0].distance == 0.2 and out[0].link == "tool"
    # a cycle whose second shard never comes: incomplete at the deadline, distance 0, shard named
    agg.on_joints(js(cell, "ur10", 6, Q10), now_ns=4 * MS)
    agg.on_report(report(cell, "ur10", "0of2", 6, 0.4), now_ns=5 * MS)
    assert agg.tick(now_ns=11 * MS) == []
    late = agg.tick(now_ns=12 * MS)
    assert len(late) == 1 and not late[0].complete and late[0].distance == 0.0 and late[0].missing == ("1of2",)
    assert agg.tick(now_ns=20 * MS) == []  # published once
    _, why = agg.on_report(report(cell, "ur10", "2of2", 7), now_ns=21 * MS)
    assert "unknown shard" in why


def test_aggregator_unknown_objects_make_it_incomplete(two_arm):
    agg = Aggregator(two_arm, deadline_ns=8 * MS)
    agg.on_joints(js(two_arm, "ur5", 1, Q5), 0)
    rep = replace(report(two_arm, "ur5", "0of1", 1), unknown=("ur10",))
    out, _ = agg.on_report(rep, 0)
    assert not out[0].complete and out[0].distance == 0.0 and "unknown:ur10" in out[0].missing


def test_witness_velocities_and_approach_sign(two_arm):
    model = RobotModel(two_arm.robot("ur5"))
    q = np.array(Q5)
    qd = np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0])  # panning
    T = model.fk(q)["tool"]
    p = (T @ [0.0, 0.0, 0.15, 1.0])[:3]
    v = model.point_velocity(q, qd, "tool", p)
    for sign in (+1, -1):
        agg = Aggregator(two_arm, deadline_ns=8 * MS)
        # the obstacle point lies along the tool point's own velocity (approach) or against it (recede)
        other = p + sign * 0.2 * v / np.linalg.norm(v)
        agg.on_joints(js(two_arm, "ur5", 1, q, qd.tolist()), 0)
        out, _ = agg.on_report(report(two_arm, "ur5", "0of1", 1, 0.2, link="tool", p=tuple(p), q=tuple(other)), 0)
        c = out[0]
        assert c.complete and np.allclose(c.point_velocity, v) and c.other_velocity == (0.0, 0.0, 0.0)
        assert c.approach_speed == pytest.approx(sign * np.linalg.norm(v))
        assert c.link_speed == pytest.approx(np.linalg.norm(v))


def test_other_robot_point_velocity_and_finite_differences(two_arm):
    agg = Aggregator(two_arm, deadline_ns=8 * MS)
    m10 = RobotModel(two_arm.robot("ur10"))
    qd10 = [0.0, 0.3, 0.0, 0.0, 0.0, 0.0]
    for cyc, speed in ((1, 0.1), (2, 0.2), (3, 0.4)):
        qd5 = [speed, 0, 0, 0, 0, 0]
        agg.on_joints(js(two_arm, "ur5", cyc, Q5, qd5), 0)
        agg.on_joints(js(two_arm, "ur10", cyc, Q10, qd10), 0)
        p10 = tuple((m10.fk(Q10)["forearm_link"] @ [0, 0, 0.2, 1])[:3])
        rep = replace(report(two_arm, "ur5", "0of1", cyc, 0.3, link="tool", p=(0.3, -0.3, 0.4), q=p10), other="ur10:forearm_link")
        out, _ = agg.on_report(rep, 0)
        c = out[0]
        assert np.allclose(c.other_velocity, m10.point_velocity(Q10, qd10, "forearm_link", p10))
    # accel and jerk from the link speed over the joint stamps (4 ms apart)
    assert c.link_accel != 0.0 and c.link_jerk != 0.0


def test_a_report_that_overtakes_its_joints_waits_for_them(two_arm):
    agg = Aggregator(two_arm, deadline_ns=16 * MS)
    out, _ = agg.on_report(report(two_arm, "ur5", "0of1", 3, 0.3), now_ns=0)
    assert out == []  # no joints of cycle 3 yet: no velocities to give
    out, why = agg.on_joints(js(two_arm, "ur5", 3, Q5), now_ns=1 * MS)
    assert why is None and len(out) == 1 and out[0].complete and out[0].cycle == 3
    # and if they never come, the deadline says so
    agg.on_report(report(two_arm, "ur5", "0of1", 4, 0.3), now_ns=2 * MS)
    late = agg.tick(now_ns=20 * MS)
    assert len(late) == 1 and not late[0].complete and late[0].missing == ("joints",)
