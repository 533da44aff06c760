"""The exact engine against the exhaustive python-fcl loop, and its witness points."""

import numpy as np
import pytest
import trimesh

from conftest import PANEL, TWO_ARM, cell_of
from services.common.cell import quat_matrix
from services.common.engine import Scene, exact_pair, reference_min, reference_pair

TOL = 1e-9


@pytest.fixture(scope="module")
def two_arm():
    return Scene(cell_of(TWO_ARM))


@pytest.fixture(scope="module")
def panel():
    return Scene(cell_of(PANEL))


def random_q(spec, rng):
    return [rng.uniform(max(j.lower, -3.2), min(j.upper, 3.2)) for j in spec.joints]


def assert_equal_to_exhaustive(scene, rid):
    got = scene.query(rid)
    ref = scene.exhaustive(rid)
    assert set(got.links) == set(ref.links)
    for ln, r in ref.links.items():
        g = got.links[ln]
        assert abs(g.distance - r.distance) <= TOL, (rid, ln, g, r)
    assert abs(got.distance - ref.distance) <= TOL
    return got, ref


def world_mesh(scene, name):
    b = scene.whole[name]
    m = b.mesh.copy()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = b.R, b.t
    m.apply_transform(T)
    return m


def assert_witnesses(scene, rid, res):
    """Witness points lie on the two surfaces (within TOL) and are `distance` apart; in contact, one point on or
    inside both (inside one of a closed mesh's shells, by trimesh's signed distance to that shell: link meshes are
    often several overlapping shells, where a parity or nearest-surface test of the whole mesh is wrong)."""
    p, q = np.array(res.point), np.array(res.other_point)
    if res.distance > 0:
        assert abs(np.linalg.norm(p - q) - res.distance) <= TOL
    for name, pt in ((f"{rid}:{res.link}", p), (res.other, q)):
        m = world_mesh(scene, name)
        _, dist, _ = trimesh.proximity.closest_point(m, [pt])
        if res.distance == 0.0 and dist[0] > TOL:
            shells = [c for c in m.split(only_watertight=True)]
            assert any(trimesh.proximity.signed_distance(c, [pt])[0] > 0.0 for c in shells), (name, dist[0])
        else:
            assert dist[0] <= TOL, (name, dist[0])


@pytest.mark.parametrize("seed", range(4))
def test_two_arm_random_configurations(two_arm, seed):
    rng = np.random.default_rng(seed)
    cell = two_arm.cell
    contacts = compared = 0
    for _ in range(10):
        for r in cell.robots:
            two_arm.set_robot(r.id, random_q(r, rng))
        for r in cell.robots:
            got, ref = assert_equal_to_exhaustive(two_arm, r.id)
            assert_witnesses(two_arm, r.id, got)
            compared += len(ref.links)
            contacts += sum(x.distance == 0.0 for x in ref.links.values())
    # the comparisons are of distances, not mostly 0 == 0: these seeds put 0 to 6 of the 180 link minima in contact
    assert compared == 180 and contacts <= 18, contacts


def test_panel_random_configurations_and_obstacle_moves(panel):
    rng = np.random.default_rng(7)
    r = panel.cell.robots[0]
    contacts = 0
    for k in range(25):
        panel.set_robot(r.id, random_q(r, rng))
        xyz = rng.uniform([0.1, -0.4, 0.2], [0.6, 0.4, 0.9])
        panel.set_obstacle("clamp", quat_matrix(xyz, rng.normal(size=4)))
        got, ref = assert_equal_to_exhaustive(panel, r.id)
        assert_witnesses(panel, r.id, got)
        contacts += ref.distance == 0.0
    assert contacts <= 6, contacts  # 4 of the 25 poses touch the panel or the clamp: the rest compare distances


def test_per_link_other_is_an_argmin(two_arm):
    rng = np.random.default_rng(11)
    for _ in range(5):
        for r in two_arm.cell.robots:
            two_arm.set_robot(r.id, random_q(r, rng))
        got, _ = assert_equal_to_exhaustive(two_arm, "ur5")
        for ln, g in got.links.items():
            # the named object is at exactly the reported distance (ties may name either)
            d = reference_min(two_arm.whole[f"ur5:{ln}"], [two_arm.whole[g.other]]).distance
            assert abs(d - g.distance) <= TOL


def test_contact_is_zero_with_a_contact_point(two_arm):
    # both arms reach for the same point: interpenetrating
    two_arm.set_robot("ur5", [-0.846, -1.22, 1.318, -1.669, -1.57, 0.0])
    two_arm.set_robot("ur10", [0.416, -1.555, 2.085, -2.101, -1.57, 0.0])
    got, ref = assert_equal_to_exhaustive(two_arm, "ur5")
    assert got.distance == 0.0 and ref.distance == 0.0
    assert got.other.startswith("ur10:")
    assert got.point == got.other_point


def test_exact_pair_asks_for_collision_first_and_agrees_with_the_distance_query(two_arm):
    """Every link pair of the two arms through their open-loop collision: the engine's exact pair (collision query
    first) gives the reference's distance, contact included, and a contact point on both surfaces."""
    from services.common.program import trajectory

    cell = two_arm.cell
    trajs = {r.id: trajectory(r) for r in cell.robots}
    contacts = apart = 0
    for tau in np.arange(3.7, 4.5, 0.1):
        for r in cell.robots:
            two_arm.set_robot(r.id, trajs[r.id].position(tau))
        for a in two_arm.own("ur10"):
            for b in two_arm.own("ur5"):
                d, p, q = exact_pair(a, b)
                ref, _, _ = reference_pair(a, b)
                assert abs(d - ref) <= TOL, (tau, a.name, b.name, d, ref)
                if d == 0.0:
                    contacts += 1
                    assert np.array_equal(p, q)
                    for name in (a.name, b.name):
                        _, dist, _ = trimesh.proximity.closest_point(world_mesh(two_arm, name), [p])
                        assert dist[0] <= TOL, (tau, name, dist[0])
                else:
                    apart += 1
    assert contacts > 5 and apart > 100


def test_link_subsets_union_equals_whole(two_arm):
    rng = np.random.default_rng(5)
    for r in two_arm.cell.robots:
        two_arm.set_robot(r.id, random_q(r, rng))
    whole = two_arm.query("ur10")
    links = list(whole.links)
    a, b = two_arm.query("ur10", links[::2]), two_arm.query("ur10", links[1::2])
    merged = {**a.links, **b.links}
    assert {k: v.distance for k, v in merged.items()} == {k: v.distance for k, v in whole.links.items()}
    assert min(a.distance, b.distance) == whole.distance
    with pytest.raises(KeyError):
        two_arm.query("ur10", ["no_such_link"])


def test_disabled_obstacle_is_ignored(panel):
    r = panel.cell.robots[0]
    panel.set_robot(r.id, r.program.waypoints[2].q)
    with_all = panel.query(r.id)
    panel.set_enabled("obstacle:panel", False)
    try:
        without = panel.query(r.id)
        assert all(v.other != "obstacle:panel" for v in without.links.values())
        assert without.distance >= with_all.distance
    finally:
        panel.set_enabled("obstacle:panel", True)


def test_repeated_query_is_deterministic(two_arm):
    fresh = Scene(two_arm.cell)
    rng = np.random.default_rng(21)
    for _ in range(3):
        for r in two_arm.cell.robots:
            q = random_q(r, rng)
            two_arm.set_robot(r.id, q)
            fresh.set_robot(r.id, q)
        assert two_arm.query("ur5").as_json() == fresh.query("ur5").as_json()


def test_unchanged_scene_returns_the_same_answer_and_a_move_recomputes(two_arm):
    r = two_arm.cell.robot("ur5")
    two_arm.set_robot("ur5", r.program.waypoints[1].q)
    first = two_arm.query("ur5")
    two_arm.set_robot("ur5", r.program.waypoints[1].q)  # bit-identical: still valid
    assert two_arm.query("ur5") is first
    q = list(r.program.waypoints[1].q)
    q[0] += 1e-3
    two_arm.set_robot("ur5", q)
    moved = two_arm.query("ur5")
    assert moved is not first
    assert abs(moved.distance - two_arm.exhaustive("ur5").distance) <= TOL


def _program_steps(cell, t0, t1, dt):
    from services.common.program import trajectory

    trajs = {r.id: trajectory(r) for r in cell.robots}
    return [{r.id: trajs[r.id].position(t) for r in cell.robots} for t in np.arange(t0, t1, dt)]


def test_consecutive_cycles_with_memory_equal_exhaustive(two_arm):
    """Cycle after cycle (bounds carried over from the last query) through the approach and the contact of the
    two arms, then a jump to a far pose: every per-link minimum equals the exhaustive loop."""
    steps = _program_steps(two_arm.cell, 3.6, 4.6, 0.004)
    steps.append({r.id: r.program.waypoints[0].q for r in two_arm.cell.robots})
    steps += _program_steps(two_arm.cell, 4.6, 4.64, 0.004)
    contacts = checked = touching = 0
    for k, q in enumerate(steps):
        for rid, v in q.items():
            two_arm.set_robot(rid, v)
        for r in two_arm.cell.robots:
            if k % 4 == 0 or k >= len(steps) - 11:
                got, _ = assert_equal_to_exhaustive(two_arm, r.id)
                assert_witnesses(two_arm, r.id, got)
                contacts += got.distance == 0.0
                touching += got.stats["touching"]  # links answered by last query's touching parts
                checked += 1
            else:
                two_arm.query(r.id)  # memory builds up between the checked cycles too
    assert 0 < contacts < checked - 10  # the sequence passes through contact and well out of it
    assert touching > 0


def test_memory_saves_work_and_changes_no_result(two_arm):
    steps = _program_steps(two_arm.cell, 3.5, 3.8, 0.004)
    warm, cold = {"hull": 0}, {"hull": 0}
    for q in steps:
        for rid, v in q.items():
            two_arm.set_robot(rid, v)
        a = two_arm.query("ur10")
        two_arm.forget()
        b = two_arm.query("ur10")
        warm["hull"] += a.stats["hull"]
        cold["hull"] += b.stats["hull"]
        assert {k: v.distance for k, v in a.links.items()} == pytest.approx({k: v.distance for k, v in b.links.items()}, abs=TOL)
        assert (a.link, a.other) == (b.link, b.other)
    assert warm["hull"] < 0.8 * cold["hull"], (warm, cold)


def test_motion_bound_covers_every_point(two_arm):
    """The bound on how far a body or part moved holds for every vertex, for small and large moves."""
    rng = np.random.default_rng(3)
    cell = two_arm.cell
    for scale in (1e-4, 1e-2, 1.0, 3.0):
        for r in cell.robots:
            two_arm.set_robot(r.id, random_q(r, rng))
        R0, t0 = two_arm._Rs.copy(), two_arm._ts.copy()
        before = {b.slot: b.mesh.vertices @ b.R.T + b.t for b in two_arm._all}
        for r in cell.robots:
            q = np.array(two_arm._q.get(r.id) or r.program.waypoints[0].q)
            two_arm.set_robot(r.id, q + rng.normal(scale=scale, size=len(q)))
        move = two_arm._motion(R0, t0)
        for b in two_arm._all:
            after = b.mesh.vertices @ b.R.T + b.t
            worst = np.max(np.linalg.norm(after - before[b.slot], axis=1))
            assert worst <= move[b.slot], (b.name, scale, worst, move[b.slot])
            assert move[b.slot] <= worst * 2.0 + 1e-6 or scale >= 1.0  # and it is not uselessly loose for small moves


def test_consecutive_cycles_with_a_moving_obstacle_equal_exhaustive(panel):
    from services.common.program import motion_pose, trajectory

    cell = panel.cell
    r = cell.robots[0]
    traj = trajectory(r)
    clamp = next(o for o in cell.obstacles if o.motion)
    for k, t in enumerate(np.arange(0.0, traj.duration, 0.02)):
        panel.set_robot(r.id, traj.position(t))
        panel.set_obstacle(clamp.id, motion_pose(clamp.motion, t))
        if k % 3 == 0:
            got, _ = assert_equal_to_exhaustive(panel, r.id)
            assert_witnesses(panel, r.id, got)
        else:
            panel.query(r.id)


def test_triangles_meet_at_a_point_of_both():
    from services.common.parts import triangles_meet as _triangles_meet

    t1 = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # in z = 0
    t2 = np.array([[0.2, 0.2, -0.5], [0.2, 0.2, 0.5], [0.9, 0.9, 0.5]])  # pierces it
    p = _triangles_meet(t1, t2)
    assert p is not None and abs(p[2]) < 1e-12 and p[0] >= 0 and p[1] >= 0 and p[0] + p[1] <= 1
    # on t2's plane too: the normal of t2 is orthogonal to p - t2[0]
    n = np.cross(t2[1] - t2[0], t2[2] - t2[0])
    assert abs(n @ (p - t2[0])) < 1e-12
    assert _triangles_meet(t1, t1 + [0.0, 0.0, 0.1]) is None  # parallel, apart
    assert _triangles_meet(t1, t2 + [5.0, 0.0, 0.0]) is None  # far apart
