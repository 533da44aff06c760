"""The steps' public restore methods: a worker, an aggregator and a decider set up from recorded messages make them again."""

import msgspec
import pytest

from conftest import PANEL
from protocol.messages import Closest, DistanceReport, ObstaclePose, Override, encode
from services.aggregator.core import Aggregator
from services.common.cell import load_cell
from services.decider.core import Decider
from services.worker.core import Worker
from test_worker_aggregator import MS, Q5, Q10, js, report, scene  # noqa: F401  (scene: a fixture; two_arm is conftest's)


def same(a, b) -> bool:
    """Equal but for the time the computation took."""
    return encode(msgspec.structs.replace(a, compute_ns=0)) == encode(msgspec.structs.replace(b, compute_ns=0))


def test_a_restored_worker_computes_the_recorded_report_again(two_arm, scene):
    live = Worker(two_arm, "ur5", scene=scene)
    sent = {}
    reports: list[DistanceReport] = []
    for c, q5 in ((1, Q5), (2, Q5), (5, [q + 0.05 for q in Q5])):  # cycles 3 and 4 never computed: skipped
        for robot, q in (("ur5", q5), ("ur10", Q10)):
            sent[(robot, c)] = js(two_arm, robot, c, q, qd=[0.1] * 6)
            assert live.on_joints(sent[(robot, c)]) is None
        if c != 2:
            reports.append(live.compute())
    assert [r.skipped for r in reports] == [0, 3]
    for rep in reversed(reports):  # any order: each restore stands alone
        w = Worker(two_arm, "ur5", scene=scene)
        w.restore(rep, {r: sent[(r, c)] for r, c in rep.inputs.items()}, {})
        got = w.compute()
        assert same(got, rep), (got, rep)
        assert w.compute() is None  # and that cycle is then done, as it was live


def test_a_restored_worker_takes_the_obstacle_poses_it_is_given():
    cell = load_cell(PANEL)
    q = cell.robots[0].program.waypoints[2].q
    pose = ObstaclePose(cell="panel", obstacle="clamp", stamp_ns=999 * MS, position=(0.37, 0.0, 0.47), velocity=(0.0, -0.3, 0.0))
    joints = js(cell, "xarm7", 1, q, stamp=1_000 * MS)
    live = Worker(cell, "xarm7")
    assert live.on_obstacle(pose) is None and live.on_joints(joints) is None
    rep = live.compute()
    assert rep.poses == {"clamp": 999 * MS} and rep.other == "obstacle:clamp"
    w = Worker(cell, "xarm7")
    w.restore(rep, {"xarm7": joints}, {"clamp": pose})
    assert same(w.compute(), rep)


def test_a_restored_aggregator_differences_with_the_recorded_closest_before(two_arm):
    live = Aggregator(two_arm, deadline_ns=8 * MS)
    made: list[Closest] = []
    for cyc, speed in enumerate((0.1, 0.3, 0.2, 0.6), start=1):
        out, _ = live.on_report(report(two_arm, "ur5", "0of1", cyc, vp=(speed, 0.0, 0.0)), 0)
        made += out
    assert len(made) == 4 and made[-1].link_jerk != 0.0
    agg = Aggregator(two_arm, deadline_ns=8 * MS)
    for prev, want in zip(made, made[1:]):
        agg.restore("ur5", prev)
        out, why = agg.on_report(report(two_arm, "ur5", "0of1", want.cycle, vp=(want.link_speed, 0.0, 0.0)), 0)
        assert why is None and out == [want]
    # a cycle published already is taken anew after a restore (live it would be refused as old)
    _, why = agg.on_report(report(two_arm, "ur5", "0of1", 2), 0)
    assert "already published" in why
    agg.restore("ur5", made[0])
    out, why = agg.on_report(report(two_arm, "ur5", "0of1", 2, vp=(0.3, 0.0, 0.0)), 0)
    assert why is None and out == [made[1]]


def test_restoring_an_aggregator_without_a_closest_before_keeps_its_motion_memory(two_arm):
    agg = Aggregator(two_arm, deadline_ns=8 * MS)
    agg.on_report(report(two_arm, "ur5", "0of1", 1, vp=(0.1, 0.0, 0.0)), 0)
    # another robot's report says it used the ur5's cycle 3: that cycle waits for the ur5's shards
    agg.on_report(report(two_arm, "ur10", "0of1", 3, inputs={"ur10": 3, "ur5": 3}), 0)
    assert list(agg.robots["ur5"].pending) == [3]
    agg.restore("ur5")
    r = agg.robots["ur5"]
    assert not r.pending and r.last_cycle == -1 and r.last_speed == pytest.approx(0.1)
    with pytest.raises(KeyError):
        agg.restore("nobody")


def test_a_restored_decider_starts_one_deadline_before_its_first_recorded_override(two_arm):
    dec = Decider(two_arm)
    first = 7 * 10**9
    recorded = [Override(cell=two_arm.name, robot="ur5", cycle=c, stamp_ns=first + c * 4 * MS, value=1.0, hold=False,
                         policy=dec.policy, law=dec.law, distance=1.0, d_min=0.02, d_max=0.45, approaching=False, reason="clear")
                for c in (3, 0, 1)]
    dec.restore(iter(recorded))
    assert dec.start_ns == first - dec.deadline_ns - 1
    # robots never heard of are held exactly from the earliest recorded output on, not before
    assert dec.tick(first - 1) == []
    held = dec.tick(first)
    assert {o.robot for o in held} == {r.id for r in two_arm.robots} and all(o.hold and o.reason == "deadline" for o in held)
    with pytest.raises(ValueError):
        Decider(two_arm).restore([])
