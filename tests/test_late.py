"""Late data decided on a proven motion bound: the robot's fastest point (against the oracle's FK), the decider's
bound along the shipped programs (against the oracle's distances), and its decisions: slowed, never faster, held only
when the bound reaches d_min or the data stays missing past the deadline."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from cellgen import make_cell, random_q, urdf_path
from conftest import SERVICE_CELL, TWO_ARM
from oracle import Oracle
from protocol.messages import Closest, SelfPair
from services.common.cell import load_cell
from services.common.program import trajectory
from services.common.robot import RobotModel
from services.decider.core import RESTART_VALUE, Decider

MS = 1_000_000
T0 = 10**12


def _element_points(e) -> np.ndarray:
    """Points on an oracle element, in the cell frame: a mesh's vertices, a box's corners, a cylinder's rims, a sphere's poles."""
    if e.kind == "mesh":
        local = np.asarray(e.mesh.vertices, dtype=float)
    elif e.kind == "box":
        h = np.asarray(e.size, dtype=float) / 2
        local = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
    elif e.kind == "cylinder":
        r, length = e.size
        a = np.linspace(0, 2 * math.pi, 16, endpoint=False)
        ring = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
        local = np.vstack([np.column_stack([ring, np.full(16, z)]) for z in (-length / 2, length / 2)])
    else:
        r = e.size[0]
        local = np.vstack([np.eye(3) * r, -np.eye(3) * r])
    return local @ e.T[:3, :3].T + e.T[:3, 3]


def _body_points(rob, q) -> dict[str, np.ndarray]:
    """Per body, points on it in the cell frame."""
    out = {}
    for ln, T in rob.fk(q).items():
        pts = []
        for e in rob.elements[ln]:
            e.place(T)
            pts.append(_element_points(e))
        out[ln] = np.vstack(pts)
    return out


@pytest.mark.parametrize("name", ["ur3", "ur10", "panda", "xarm7", "kinova", "z1"])
def test_the_speed_bounds_hold_against_the_oracle_fk(name, tmp_path):
    """No point of any body moves faster than RobotModel.speed_bounds' first value, and no two points of a checked
    own pair close faster than its second, by finite differences of yourdfpy's FK."""
    path = make_cell(7, tmp_path, robots=[name])
    cell = load_cell(path)
    spec = cell.robots[0]
    model = RobotModel(spec)
    rob = Oracle(path).robots[spec.id]
    pairs = [p for p in model.self_pairs if all(x in rob.elements for x in p)]
    limits = np.array([j.velocity for j in spec.joints])
    rng = np.random.default_rng(3)
    ratios, self_ratios = [], []
    for _ in range(12):
        q = np.array(random_q(urdf_path(spec.urdf), rng))
        qd = rng.uniform(-1.0, 1.0, len(q)) * limits
        h = 1e-6
        a, b = _body_points(rob, q), _body_points(rob, q + h * qd)
        moved = {ln: (b[ln] - a[ln]) / h for ln in a}
        true = max(float(np.max(np.linalg.norm(v, axis=1))) for v in moved.values())
        fast, closing = model.speed_bounds(model.poses(tuple(q)), qd)
        assert true <= fast * (1 + 1e-5) + 1e-9, (name, q.tolist(), qd.tolist(), true, fast)
        ratios.append(true / fast)
        sub = {ln: v[:: max(len(v) // 150, 1)] for ln, v in moved.items()}  # relative velocities of point pairs
        rel = max((float(np.max(np.linalg.norm(sub[x][:, None, :] - sub[y][None, :, :], axis=2))) for x, y in pairs), default=0.0)
        assert rel <= closing * (1 + 1e-5) + 1e-9, (name, q.tolist(), qd.tolist(), rel, closing)
        if closing > 0:
            self_ratios.append(rel / closing)
    assert max(ratios) > 0.2, ratios  # bounds, not vacuous ones
    assert not pairs or max(self_ratios) > 0.1, self_ratios


def test_the_late_bound_never_exceeds_the_oracle_distance_along_the_programs():
    """Along the shipped two_arm programs: from a cycle's exact distance and fastest points, the decider's bound on
    each robot's distance 5-40 ms later is at most the oracle's distance then (self pairs too)."""
    cell = load_cell(TWO_ARM)
    orc = Oracle(TWO_ARM)
    models = {r.id: RobotModel(r) for r in cell.robots}
    trajs = {r.id: trajectory(r) for r in cell.robots}

    def state(t):
        qs = {rid: trajs[rid].position(t) for rid in trajs}
        orc.set_joints({rid: list(q) for rid, q in qs.items()})
        out = {}
        for rid, q in qs.items():
            other = min(d for d, _ in orc.link_minima(rid, include_self=False).values())
            pair = orc.self_minimum(rid)
            own = pair[0] if pair is not None else math.inf
            out[rid] = (other, own, q, trajs[rid].velocity(t))
        return out

    checked = 0
    for t in np.arange(0.5, 6.5, 0.37):
        now = state(t)
        dec = Decider(cell)
        for rid, (d, own, q, qd) in now.items():
            m = models[rid]
            z = (0.0, 0.0, 0.0)
            fast, closing = m.speed_bounds(m.poses(tuple(q)), qd)
            sp = SelfPair(distance=own, link="a", other=f"{rid}:b", point=z, other_point=z, point_velocity=z, other_velocity=z)
            c = Closest(cell=cell.name, robot=rid, cycle=1, stamp_ns=T0, distance=d, link="x", other="y", point=(0.0, 0.0, 0.0),
                        other_point=(d, 0.0, 0.0), point_velocity=(0.0, 0.0, 0.0), other_velocity=(0.0, 0.0, 0.0),
                        approach_speed=0.0, link_speed=0.0, link_accel=0.0, link_jerk=0.0, complete=True,
                        max_speed=fast, max_self_speed=closing, self_pair=sp if own < 0.1 else None)
            dec.on_closest(c, T0)
        for tau in (0.005, 0.01, 0.02, 0.04):
            later = state(t + tau)
            for rid in now:
                d_b, s_b = dec.late_bound(rid, T0 + int(tau * 1e9))
                assert d_b <= later[rid][0] + 1e-9, (t, tau, rid, d_b, later[rid][0])
                assert s_b <= later[rid][1] + 1e-9, (t, tau, rid, s_b, later[rid][1])  # from the pair, or the horizon
                checked += 1
    assert checked >= 100


def _closest(robot, d, *, cycle, stamp_ns, max_speed=0.5, complete=True, speed=0.2):
    return Closest(cell="two_arm", robot=robot, cycle=cycle, stamp_ns=stamp_ns, distance=d, link="forearm_link",
                   other="obstacle:block", point=(0.0, 0.0, 0.0), other_point=(d, 0.0, 0.0), point_velocity=(speed, 0.0, 0.0),
                   other_velocity=(0.0, 0.0, 0.0), approach_speed=speed, link_speed=speed, link_accel=0.0, link_jerk=0.0,
                   complete=complete, max_speed=max_speed)


@pytest.fixture(scope="module")
def cell():
    return load_cell(SERVICE_CELL)  # two_arm at 250 Hz


def _fed(cell, d5=0.40, d10=0.40, v5=0.5, v10=0.5):
    dec = Decider(cell, "constant", "linear", start_value=1.0)
    for rid, d, v in (("ur5", d5, v5), ("ur10", d10, v10)):
        dec.on_closest(_closest(rid, d, cycle=1, stamp_ns=T0, max_speed=v, speed=0.0), T0 + MS)
    return dec


def test_late_data_far_from_everything_keeps_the_robot_moving(cell):
    dec = _fed(cell, d5=0.9, d10=0.9)
    before = dec.state("ur5").value
    assert dec.tick(T0 + MS + dec.late_ns) == []  # not late yet
    out = dec.tick(T0 + MS + dec.late_ns + 1)
    assert {o.robot for o in out} == {"ur5", "ur10"}
    o = next(o for o in out if o.robot == "ur5")
    tau = (dec.late_ns + MS + 1) / 1e9
    a = cell.policy.late_accel
    expect = 0.9 - 2 * (0.5 + a * tau) * tau  # both robots' motion since the stamp (same stamp: span = tau)
    assert (o.reason, o.hold, o.cycle) == ("late", False, 1)
    assert o.distance == pytest.approx(expect, abs=1e-12) and o.distance > o.d_max
    assert o.value == before  # clear of the zone: kept, never raised
    assert dec.tick(T0 + MS + dec.late_ns + 2) == []  # once a cycle


def test_late_bound_in_the_zone_slows_and_never_speeds_up(cell):
    dec = _fed(cell, d5=0.30, d10=0.9, v5=1.0, v10=1.0)
    values, held = [dec.state("ur5").value], []
    t = T0 + MS + dec.late_ns + 1
    while t <= T0 + MS + dec.late_deadline_ns + 1:
        for o in dec.tick(t):
            if o.robot == "ur5":
                if o.hold:
                    assert o.reason in ("late", "deadline") and o.value == 0.0
                    held.append(o)
                else:
                    assert o.reason == "late" and o.distance < 0.30
                    values.append(o.value)
        t += MS
    # slowed on the bound, never faster; held once the bound (here of its own links, from the self horizon)
    # reaches d_min, or at the deadline
    assert len(values) > 5 and values[-1] < values[0]
    assert all(b <= a for a, b in zip(values, values[1:]))
    assert held and held[0].reason == "late"


def test_late_bound_reaching_d_min_holds_and_good_data_releases_low(cell):
    dec = _fed(cell, d5=0.03, d10=0.9, v5=2.0, v10=0.1)
    (o,) = [o for o in dec.tick(T0 + MS + dec.late_ns + 1) if o.robot == "ur5"]
    assert (o.reason, o.hold, o.value) == ("late", True, 0.0) and o.distance <= o.d_min
    o = dec.on_closest(_closest("ur5", 0.3, cycle=3, stamp_ns=T0 + 12 * MS, speed=0.0), T0 + 13 * MS)[0]
    assert not o.hold and o.value <= RESTART_VALUE


def test_incomplete_data_within_the_deadline_is_decided_on_the_bound(cell):
    dec = _fed(cell, d5=0.35, d10=0.9)
    v0 = dec.state("ur5").value
    inc = _closest("ur5", 0.0, cycle=2, stamp_ns=T0 + 4 * MS, complete=False)
    (o,) = dec.on_closest(inc, T0 + 5 * MS + dec.late_ns)
    assert (o.reason, o.hold, o.cycle) == ("incomplete", False, 2) and 0.0 < o.distance < 0.35 and o.value <= v0
    inc = _closest("ur5", 0.0, cycle=3, stamp_ns=T0 + 8 * MS, complete=False)
    (o,) = dec.on_closest(inc, T0 + MS + dec.late_deadline_ns + 1)
    assert (o.reason, o.hold) == ("incomplete", True)  # the last good data is older than the late deadline


def test_unknown_speeds_give_no_bound_and_the_deadline_holds(cell):
    """Data without max_speed (an older worker), or a robot never heard of: no bound, held at the deadline as before."""
    for dec in (_fed(cell, d5=0.9, d10=0.9, v5=None), Decider(cell, "constant", "linear", start_value=1.0)):
        if not dec.state("ur5").cycle:
            dec.on_closest(_closest("ur5", 0.9, cycle=1, stamp_ns=T0), T0 + MS)  # ur10 never heard of
        assert dec.tick(T0 + MS + dec.deadline_ns) == []
        out = {o.robot: o for o in dec.tick(T0 + MS + dec.deadline_ns + 1)}
        assert (out["ur5"].reason, out["ur5"].hold) == ("deadline", True)
        inc = _closest("ur5", 0.0, cycle=5, stamp_ns=T0 + 20 * MS, complete=False)
        assert dec.on_closest(inc, T0 + 22 * MS)[0].hold


def test_late_decisions_replay_bit_identically(cell):
    """tick() changes state only when it returns an Override, so ticks at the recorded "late" stamps reproduce them."""
    def run(every_tick):
        dec = _fed(cell, d5=0.30, d10=0.5)
        out, stamps = [], []
        t = T0 + MS
        while t < T0 + 60 * MS:
            got = dec.tick(t)
            out += got
            stamps += [o.stamp_ns for o in got]
            t += MS // 4 if every_tick else MS
        return out, stamps

    live, stamps = run(True)
    dec = _fed(cell, d5=0.30, d10=0.5)
    again = []
    for s in sorted(set(stamps)):
        again += dec.tick(s)
    enc = msgspec.json.encode
    assert [enc(o) for o in again] == [enc(o) for o in live]
    assert {o.reason for o in live} == {"late", "deadline"}
