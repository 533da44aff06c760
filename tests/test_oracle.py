"""The distance engine against an independent oracle (tests/oracle.py) on random cells and the shipped ones."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml
from scipy.spatial.transform import Rotation

from cellgen import TOOLS, _interior_point, make_cell, random_q, write_mesh
from conftest import PANEL, TWO_ARM
from oracle import Oracle, _mesh_elem, _settle, cylinder_point_distance, elem_distance, judge_ticks, pose, prim_elem, winding
from services.common.cell import load_cell
from services.common.engine import Scene

SEEDS = list(range(20))  # every third also gets deliberate containment
RANDOM_CONFIGS = 8  # per cell, besides its two program waypoints
EXACT = 1e-9  # m
ROUND = 3e-3  # m: circumscribed polyhedra may understate a round shape's distance by this much
POINT_TOL = 1e-6  # m: a witness point's distance to its body
ALWAYS = "always touching"


def _close(engine: float, oracle: float, rnd: bool) -> bool:
    """Equal to EXACT, or for a round pair lower by at most ROUND (never higher)."""
    return oracle - (ROUND if rnd else EXACT) <= engine <= oracle + EXACT


def _self_info(scene: Scene, rid: str):
    """(always-touching pairs, other exclusions) the engine reports, or None when it has no self-collision."""
    ex = getattr(scene.models[rid], "self_excluded", None)
    if ex is None:
        return None
    return ({frozenset(p) for p, why in ex.items() if why == ALWAYS}, {frozenset(p) for p, why in ex.items() if why != ALWAYS})


def _run_cell(path: str, qs: list[dict], label: str, rec: dict) -> None:
    """Build the engine and the oracle once, then compare at each joint configuration; findings go into rec."""
    t0 = time.perf_counter()
    scene = Scene(load_cell(path))
    o = Oracle(path)
    rec["build_s"] += time.perf_counter() - t0
    selfinfo = {rid: _self_info(scene, rid) for rid in o.robots}
    for rid, info in selfinfo.items():
        if info is None:
            rec["self"].append(f"{label}: the engine reports no self-collision exclusions for {rid}")
            continue
        o.set_always_touching(rid, info[0])
        rec["always"] += len(info[0])
        if o.robots[rid].self_check:
            mine = set(o.self_excluded(rid))
            if info[1] != mine:
                rec["exclusions"].append(f"{label} {rid}: engine only {sorted(map(sorted, info[1] - mine))}, "
                                         f"oracle only {sorted(map(sorted, mine - info[1]))}")
    for k, q in enumerate(qs):
        for rid, v in q.items():
            scene.set_robot(rid, v)
        o.set_joints(q)
        t1 = time.perf_counter()
        om = o.all_minima(include_self=False)
        rec["oracle_s"] += time.perf_counter() - t1
        rec["configs"] += 1
        where = f"{label} config {k} {q}"
        for rid in o.robots:
            t2 = time.perf_counter()
            res = scene.query(rid)
            rec["engine_s"] += time.perf_counter() - t2
            if set(res.links) != set(om[rid]):
                rec["links"].append(f"{where} {rid}: engine links {sorted(res.links)} != oracle {sorted(om[rid])}")
                continue
            for ln, pr in res.links.items():
                d, other = om[rid][ln]
                body = f"{rid}:{ln}"
                rnd = o.involves_round(body, other) or o.involves_round(body, pr.other)
                rec["n_round" if rnd else "n_exact"] += 1
                key = "max_round" if rnd else "max_exact"
                rec[key] = max(rec[key], abs(pr.distance - d))
                if rnd:
                    rec["max_round_above"] = max(rec["max_round_above"], pr.distance - d)
                if not _close(pr.distance, d, rnd):
                    rec["mismatch"].append(f"{where} {rid}:{ln}: engine {pr.distance!r} ({pr.other}) oracle {d!r} ({other})")
                if d == 0.0 and o.surface_distance(body, other) > 0.0:
                    rec["contained"].append(f"{where} {body} / {other}")
                if k < 2 or ln == res.link:  # witness points: every link at the waypoints, else the overall minimum
                    _witness(o, body, pr, rnd, where, rec)
            _self_compare(scene, o, rid, res, where, rec)


def _witness(o: Oracle, body: str, pr, rnd: bool, where: str, rec: dict) -> None:
    tol = ROUND if rnd else POINT_TOL
    da, db = o.point_distance(body, pr.point), o.point_distance(pr.other, pr.other_point)
    gap = float(np.linalg.norm(np.subtract(pr.point, pr.other_point)))
    rec["n_points"] += 1
    rec["max_point"] = max(rec["max_point"], da, db)
    if da > tol or db > tol or abs(gap - pr.distance) > EXACT:
        rec["points"].append(f"{where} {body}: point {da:.3g} m off, other point {db:.3g} m off {pr.other}, "
                             f"|p - q| = {gap!r} for distance {pr.distance!r}")


def _self_compare(scene: Scene, o: Oracle, rid: str, res, where: str, rec: dict) -> None:
    if _self_info(scene, rid) is None:
        return
    try:
        best = o.self_minimum(rid)
    except AssertionError as exc:  # a pair the engine calls always touching is not
        rec["self"].append(f"{where}: {exc}")
        return
    horizon = scene.self_horizon
    got = getattr(res, "self_pair", None)
    rec["n_self"] += 1
    if got is None:
        if best is not None and best[0] < horizon - EXACT:
            rec["self"].append(f"{where} {rid}: engine reports no self pair within {horizon} m, oracle {best}")
        return
    ln, pr = got
    if best is None:
        rec["self"].append(f"{where} {rid}: engine self pair {ln}/{pr.other} {pr.distance} but the oracle checks none")
        return
    d, a, b = best
    rnd = o.involves_round(f"{rid}:{a}", f"{rid}:{b}") or o.involves_round(f"{rid}:{ln}", pr.other)
    pair = frozenset((ln, pr.other.split(":", 1)[1]))
    if not pr.other.startswith(f"{rid}:") or pair not in {frozenset(p) for p in o.self_pairs(rid)}:
        rec["self"].append(f"{where} {rid}: engine self pair {ln}/{pr.other} is not a checked self pair")
    elif not _close(pr.distance, d, rnd):
        rec["self"].append(f"{where} {rid}: engine self {ln}/{pr.other} {pr.distance!r}, oracle {a}/{b} {d!r}")
    else:
        rec["max_self"] = max(rec["max_self"], abs(pr.distance - d))
        _witness(o, f"{rid}:{ln}", pr, rnd, where + " (self)", rec)


def _configs(path: str, seed: int) -> list[dict]:
    doc = yaml.safe_load(Path(path).read_text())
    rng = np.random.default_rng(1000 + seed)
    out = [{r["id"]: r["program"]["waypoints"][i]["q"] for r in doc["robots"]} for i in (0, 1)]
    urdfs = {r["id"]: r["urdf"] for r in doc["robots"]}
    out += [{rid: random_q(u, rng) for rid, u in urdfs.items()} for _ in range(RANDOM_CONFIGS)]
    return out


@pytest.fixture(scope="module")
def comparison(tmp_path_factory):
    rec = {k: [] for k in ("mismatch", "points", "self", "exclusions", "links", "contained", "cells")}
    rec.update({k: 0.0 for k in ("build_s", "oracle_s", "engine_s", "max_exact", "max_round", "max_round_above", "max_point", "max_self")})
    rec.update({k: 0 for k in ("configs", "n_exact", "n_round", "n_points", "n_self", "always")})
    t0 = time.perf_counter()
    folder = tmp_path_factory.mktemp("cells")
    for seed in SEEDS:
        path = make_cell(seed, folder, containment=seed % 3 == 0)
        rec["cells"].append(path)
        _run_cell(path, _configs(path, seed), f"seed {seed}", rec)
    for i, path in enumerate((TWO_ARM, PANEL)):
        _run_cell(path, _configs(path, 100 + i), Path(path).name, rec)
    rec["total_s"] = time.perf_counter() - t0
    print(f"\noracle comparison: {len(rec['cells'])} random cells + 2 shipped, {rec['configs']} configurations, "
          f"{rec['n_exact']} exact and {rec['n_round']} round link minima; max |engine - oracle| exact {rec['max_exact']:.3g} m, "
          f"round {rec['max_round']:.3g} m (engine above by at most {rec['max_round_above']:.3g} m), self {rec['max_self']:.3g} m; "
          f"witness points {rec['n_points']}, max off {rec['max_point']:.3g} m; {len(rec['contained'])} containment minima; "
          f"{rec['n_self']} self minima, {rec['always']} always-touching pairs verified; "
          f"{rec['total_s']:.0f} s (builds {rec['build_s']:.0f} s, oracle {rec['oracle_s']:.0f} s, engine {rec['engine_s']:.0f} s)")
    return rec


def _report(items: list[str], n: int = 12) -> str:
    return f"{len(items)} found:\n" + "\n".join(items[:n])


def test_cells_cover_the_robots_and_shapes(comparison):
    robots, shapes, geometry, tools = set(), set(), set(), 0
    for path in comparison["cells"]:
        doc = yaml.safe_load(Path(path).read_text())
        load_cell(path)  # the project's loader accepts every generated cell
        for r in doc["robots"]:
            robots.add(r["urdf"].rsplit("/", 1)[1])
            geometry.add(r["geometry"])
            tools += "tool" in r
        shapes.update(o["shape"] for o in doc["obstacles"])
    assert {"ur3_robot.urdf", "panda.urdf", "kinova.urdf", "z1.urdf", "ur5_robot.urdf", "ur10_robot.urdf", "xarm7.urdf"} <= robots
    assert shapes == {"box", "cylinder", "sphere", "mesh"} and geometry == {"collision", "visual"} and tools > 10
    assert comparison["configs"] >= 200 and len(comparison["cells"]) >= 20


def test_link_minima_equal_the_oracle(comparison):
    assert not comparison["links"], _report(comparison["links"])
    assert not comparison["mismatch"], _report(comparison["mismatch"])
    assert comparison["n_exact"] > 1000 and comparison["n_round"] > 100


def test_containment_happens_and_is_contact(comparison):
    # solids: minima of 0 whose surfaces are apart (a body wholly inside another) occur and matched above
    assert len(comparison["contained"]) >= 5, comparison["contained"]


def test_witness_points_on_both_bodies(comparison):
    assert comparison["n_points"] > 1000
    assert not comparison["points"], _report(comparison["points"])


def test_self_exclusions_equal_the_oracle(comparison):
    assert not comparison["exclusions"], _report(comparison["exclusions"])


def test_self_pairs_equal_the_oracle(comparison):
    assert not comparison["self"], _report(comparison["self"])
    assert comparison["n_self"] >= 200


# ---------------------------------------------------------------- regressions


def test_two_arm_ur10_tool_to_block():
    q = {"ur5": [0.921715059, 1.658734703, 2.492974835, 0.525153112, -0.578170480, 0.303085470],
         "ur10": [-1.535499925, -1.336644855, 2.092262356, -1.664705946, -1.639453706, 2.914410092]}
    o = Oracle(TWO_ARM)
    o.set_joints(q)
    d = o.body_distance("ur10:tool", "obstacle:block")
    assert abs(d - 0.258231) <= 1e-6, d
    assert o.link_minima("ur10", include_self=False)["tool"] == (d, "obstacle:block")
    scene = Scene(load_cell(TWO_ARM))
    for rid, v in q.items():
        scene.set_robot(rid, v)
    r = scene.query("ur10").links["tool"]
    assert r.other == "obstacle:block" and abs(r.distance - d) <= EXACT, (r, d)


UR5 = "package://example-robot-data/robots/ur_description/urdf/ur5_robot.urdf"
UR5_Q = [0.0, -1.2, 0.6, -1.0, 1.2, 0.3]


def _ur5_cell(folder: Path, name: str, obstacles: list[dict]) -> str:
    doc = {"cell": name, "robots": [{
        "id": "arm", "urdf": UR5, "base": {"xyz": [0.0, 0.0, 0.0]}, "geometry": "collision",
        "tool": {"mesh": TOOLS[0], "link": "wrist_3_link", "pose": {"xyz": [0.0, 0.0823, 0.0], "rpy": [-1.5707963267948966, 0.0, 0.0]}},
        "self_collision": {"check": False},
        "program": {"waypoints": [{"q": UR5_Q}, {"q": UR5_Q, "t": 2.0}]}}], "obstacles": obstacles}
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return str(path)


def _engine_link(path: str, link: str):
    scene = Scene(load_cell(path))
    scene.set_robot("arm", UR5_Q)
    return scene.query("arm").links[link]


def _tool_world(folder: Path) -> tuple[Oracle, np.ndarray]:
    o = Oracle(_ur5_cell(folder, "probe", [{"id": "far", "shape": "box", "size": [0.1, 0.1, 0.1], "pose": {"xyz": [5.0, 0.0, 0.0]}}]))
    e = o.bodies["arm:tool"].elems[0]
    return o, np.asarray(e.mesh.vertices) @ e.T[:3, :3].T + e.T[:3, 3]


def _enclosing(shape: str, v: np.ndarray, folder: Path) -> dict:
    """An obstacle of ``shape`` around points v, 1-3 cm clear of them, tilted."""
    R = pose({"rpy": [0.3, -0.2, 0.5]})[:3, :3]
    x = (v - v.mean(axis=0)) @ R
    mid = (x.min(axis=0) + x.max(axis=0)) / 2
    c = v.mean(axis=0) + R @ mid
    x = x - mid
    p = {"xyz": c.tolist(), "rpy": [0.3, -0.2, 0.5]}
    if shape == "box":
        return {"id": "solid", "shape": "box", "size": (2 * np.abs(x).max(axis=0) + 0.03).tolist(), "pose": p}
    if shape == "cylinder":
        return {"id": "solid", "shape": "cylinder", "size": [float(np.linalg.norm(x[:, :2], axis=1).max()) + 0.015,
                                                              float(2 * np.abs(x[:, 2]).max()) + 0.03], "pose": p}
    if shape == "sphere":
        return {"id": "solid", "shape": "sphere", "size": [float(np.linalg.norm(x, axis=1).max()) + 0.015], "pose": {"xyz": c.tolist()}}
    m = trimesh.creation.icosphere(subdivisions=2, radius=float(np.linalg.norm(x, axis=1).max()) + 0.03)
    m.apply_scale([1.0, 1.0, 1.1])
    m.export(folder / "shell.stl")
    return {"id": "solid", "shape": "mesh", "mesh": "shell.stl", "pose": p}


@pytest.mark.parametrize("shape", ["box", "cylinder", "sphere", "mesh"])
def test_tool_wholly_inside_a_solid_obstacle(tmp_path, shape):
    _, v = _tool_world(tmp_path)
    path = _ur5_cell(tmp_path, f"inside_{shape}", [_enclosing(shape, v, tmp_path)])
    o = Oracle(path)
    # wholly inside: every tool vertex inside the solid, the surfaces apart
    ob = o.bodies["obstacle:solid"].elems[0]
    assert all(ob.contains(p) for p in v)
    assert o.surface_distance("arm:tool", "obstacle:solid") > 0.005
    assert o.link_minima("arm", include_self=False)["tool"] == (0.0, "obstacle:solid")
    r = _engine_link(path, "tool")
    assert (r.distance, r.other) == (0.0, "obstacle:solid")


def test_small_obstacle_wholly_inside_a_closed_link(tmp_path):
    o, _ = _tool_world(tmp_path)
    e = o.bodies["arm:upper_arm_link"].elems[0]
    assert e.solid
    x, clearance = _interior_point(e.mesh, np.random.default_rng(3))
    assert clearance > 0.01
    c = e.to_world(x)
    path = _ur5_cell(tmp_path, "in_link", [
        {"id": "pebble", "shape": "sphere", "size": [0.5 * clearance], "pose": {"xyz": c.tolist()}},
        {"id": "cube", "shape": "box", "size": [0.6 * clearance] * 3, "pose": {"xyz": c.tolist(), "rpy": [0.4, 0.1, 0.2]}}])
    o = Oracle(path)
    for ob in ("obstacle:pebble", "obstacle:cube"):
        assert o.body_distance("arm:upper_arm_link", ob) == 0.0
    assert o.surface_distance("arm:upper_arm_link", "obstacle:cube") > 0.0
    assert o.link_minima("arm", include_self=False)["upper_arm_link"][0] == 0.0
    assert _engine_link(path, "upper_arm_link").distance == 0.0


def test_obstacle_in_two_pieces_one_inside_a_closed_link(tmp_path):
    # a mesh obstacle of two disjoint closed boxes: the second one wholly inside the tool's housing
    o, _ = _tool_world(tmp_path)
    write_mesh("pieces", tmp_path / "pieces.stl", np.random.default_rng(0))
    T = o.bodies["arm:tool"].T @ pose({"xyz": [-0.3, 0.0, 0.06]})  # the second box's centre 6 cm up the tool
    p = {"xyz": T[:3, 3].tolist(), "quat": Rotation.from_matrix(T[:3, :3]).as_quat().tolist()}
    path = _ur5_cell(tmp_path, "pieces", [{"id": "pieces", "shape": "mesh", "mesh": "pieces.stl", "pose": p}])
    o = Oracle(path)
    assert o.surface_distance("arm:tool", "obstacle:pieces") > 0.0
    assert o.link_minima("arm", include_self=False)["tool"] == (0.0, "obstacle:pieces")
    r = _engine_link(path, "tool")
    assert (r.distance, r.other) == (0.0, "obstacle:pieces"), r


# ---------------------------------------------------------------- the oracle's own geometry


def test_oracle_primitives_against_brute_force():
    rng = np.random.default_rng(5)
    # rpy is R = Rz(yaw) Ry(pitch) Rx(roll); quat is [x, y, z, w]
    r, p, y = 0.3, -0.7, 1.9
    Rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    Ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    Rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    assert np.allclose(pose({"rpy": [r, p, y]})[:3, :3], Rz @ Ry @ Rx, atol=1e-15)
    assert np.allclose(pose({"quat": [0, 0, math.sin(0.5), math.cos(0.5)]})[:3, :3], Rotation.from_euler("z", 1.0).as_matrix(), atol=1e-15)
    # point to solid cylinder against a fine sampling of its surface
    cyl = trimesh.creation.cylinder(radius=0.05, height=0.3, sections=4096)
    for x in rng.uniform(-0.3, 0.3, (40, 3)):
        ref = trimesh.proximity.closest_point(cyl, [x])[1][0]
        inside = math.hypot(x[0], x[1]) <= 0.05 and abs(x[2]) <= 0.15
        assert abs(cylinder_point_distance(0.05, 0.3, x) - (0.0 if inside else ref)) < 1e-6
    # winding number against trimesh's ray test on a closed non-convex mesh
    t = trimesh.creation.torus(major_radius=0.1, minor_radius=0.04)
    pts = rng.uniform(-0.15, 0.15, (200, 3))
    assert [abs(winding(t.triangles, q)) > 0.5 for q in pts] == list(t.contains(pts))
    # cylinder pairs: refined value between the distances to an inscribed and a circumscribed 4096-gon
    T = np.eye(4)
    a = prim_elem("cylinder", (0.05, 0.3), T)
    box = prim_elem("box", (0.1, 0.05, 0.2), T)
    out = trimesh.creation.cylinder(radius=0.05 / math.cos(math.pi / 4096), height=0.3, sections=4096)
    lo_e, hi_e = _mesh_elem(out, T), _mesh_elem(cyl, T)
    for _ in range(30):
        Tb = pose({"xyz": rng.uniform(-0.3, 0.3, 3).tolist(), "rpy": rng.uniform(-3, 3, 3).tolist()})
        for e in (a, lo_e, hi_e):
            e.place(np.eye(4))
        box.place(Tb)
        v = elem_distance(a, box)
        d = _settle([v], v.d)
        lo, hi = elem_distance(lo_e, box).d, elem_distance(hi_e, box).d
        low = elem_distance(a, box, lower=True).d
        assert lo - 1e-12 <= d <= hi + 1e-12 and low <= d + 1e-12, (lo, d, hi, low)


# ---------------------------------------------------------------- the closed-loop judge


def _two_arm_ticks(n: int, start: int = 0) -> list:
    """n ticks of both two_arm programs at 500 Hz from their first waypoints (linear in joints)."""
    doc = yaml.safe_load(Path(TWO_ARM).read_text())
    wps = {r["id"]: [w["q"] for w in r["program"]["waypoints"][:2]] for r in doc["robots"]}
    out = []
    for k in range(n):
        s = (start + k) / 500.0 / 2.0
        out.append((start + k, {rid: [a + s * (b - a) for a, b in zip(*w)] for rid, w in wps.items()}, {}))
    return out


def test_judge_ticks_proves_with_few_exact_ticks():
    ticks = _two_arm_ticks(40, start=300)
    o = Oracle(TWO_ARM)
    exact = {rid: [] for rid in o.robots}
    for _, q, _ in ticks:
        o.set_joints(q)
        for rid, m in o.all_minima(lower=True).items():
            exact[rid].append(min(d for d, _ in m.values()))
    truth = {rid: min(v) for rid, v in exact.items()}
    below = {rid: v - 0.01 for rid, v in truth.items()}
    res = judge_ticks(TWO_ARM, ticks, min(below.values()))
    for rid, r in res.items():
        assert r["ticks"] == 40 and r["proven_above"] and 1 <= r["exact_ticks"] < 40, r
        assert r["min_distance"] >= truth[rid] - 1e-12
    above = max(truth.values()) + 0.001
    res = judge_ticks(TWO_ARM, ticks, above)
    for rid, r in res.items():
        # a robot whose true minimum is below the threshold is not proven, and its minimum is found exactly
        assert not r["proven_above"] and abs(r["min_distance"] - truth[rid]) <= 1e-12, (rid, r, truth)
    # both minima here are self pairs (a few cm), everything else is 0.3 m away: self pairs go by self_threshold
    assert all(r["min_self_distance"] == r["min_distance"] < 0.05 < r["min_other_distance"] for r in res.values()), res
    assert all(r["proven_above"] for r in judge_ticks(TWO_ARM, ticks, 0.05, self_threshold=0.0).values())
    assert not any(r["proven_above"] for r in judge_ticks(TWO_ARM, ticks, 0.0, self_threshold=0.05).values())


def test_judge_ticks_rejects_a_gap():
    ticks = _two_arm_ticks(5)
    with pytest.raises(ValueError):
        judge_ticks(TWO_ARM, ticks[:2] + ticks[3:], 0.0)


def _panel_ticks(n: int, start: int) -> list:
    """n ticks at 500 Hz of the panel cell: the arm along its program's first two waypoints (linear in joints), the
    clamp turning and coming straight at the torch from 0.4 m out, faster than the arm moves, so that the pairs with
    the moving obstacle decide the verdict."""
    doc = yaml.safe_load(Path(PANEL).read_text())
    q0, q1 = (np.array(w["q"]) for w in doc["robots"][0]["program"]["waypoints"][:2])
    o = Oracle(PANEL)
    o.set_joints({"xarm7": list(q0 + start / 1000.0 * (q1 - q0))})
    tip = o.bodies["xarm7:tool"].T[:3, 3]
    out_dir = np.array([tip[0], tip[1], 0.0]) / np.linalg.norm(tip[:2])
    out = []
    for k in range(n):
        s = (start + k) / 500.0 / 2.0
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec([0.0, 0.0, 0.02 * k]).as_matrix()
        T[:3, 3] = tip + out_dir * (0.4 - 0.25 * k / n)
        out.append((start + k, {"xarm7": list(q0 + s * (q1 - q0))}, {"clamp": T}))
    return out


def test_judge_ticks_agrees_with_every_tick_computed_with_a_moving_obstacle():
    """The judge computes a pair again only when its past value no longer proves it: its verdict and its minima equal
    those of every pair computed at every tick (the brute force), at thresholds around the true minima."""
    ticks = _panel_ticks(60, start=700)
    o = Oracle(PANEL)
    other, own, clamp = math.inf, math.inf, math.inf
    for _, q, obst in ticks:
        o.set_joints(q)
        o.set_obstacle("clamp", obst["clamp"])
        pairs = {}
        o.all_minima(lower=True, pairs_out=pairs)
        for (a, b), d in pairs.items():
            if o.bodies[a].robot == o.bodies[b].robot:
                own = min(own, d)
            else:
                other = min(other, d)
            if "obstacle:clamp" in (a, b):
                clamp = min(clamp, d)
    # the clamp comes closest of all other bodies, at the last ticks
    assert 0.0 < other == clamp < 0.1 and 0.0 < own < math.inf, (other, clamp, own)
    for t_other, t_own in ((other - 0.02, own - 0.01), (other + 1e-4, 0.0), (0.0, own + 1e-4), (other + 1e-4, own + 1e-4)):
        r = judge_ticks(PANEL, ticks, t_other, self_threshold=t_own)["xarm7"]
        assert r["ticks"] == 60 and r["proven_above"] == (other >= t_other and own >= t_own), (t_other, t_own, r)
        # the judge skipped work: fewer pairs computed than every pair at every tick
        assert r["pairs_computed"] < 60 * len(o._pairs("xarm7", True)), r
        # a minimum below its threshold is found exactly; one above it is never understated
        for found, truth, lim in ((r["min_other_distance"], other, t_other), (r["min_self_distance"], own, t_own)):
            assert (found == truth) if truth < lim else (found >= truth), (found, truth, lim, r)


@pytest.mark.parametrize("cell_path", [TWO_ARM, PANEL], ids=["two_arm", "panel"])
def test_the_shipped_cells_allowed_own_pairs_cannot_meet(cell_path):
    """The own pairs a shipped cell lists as ``allowed`` (never measured) stay beyond self_d_min, where the decider
    would hold, in random configurations within the URDF's limits, judged by the oracle from the URDF and the cell
    file alone: leaving them out never hides a HOLD, and a pair that never comes that close needs no slowing
    before it. (The UR10's base and upper arm come to 11 mm with the arm pointing down into its base plane,
    inside self_d_max; the xArm's link6 and torch stay 28 mm apart.)"""
    doc = yaml.safe_load(Path(cell_path).read_text())
    s_min = float((doc.get("policy") or {}).get("self_d_min", 0.005))
    o = Oracle(cell_path)
    rng = np.random.default_rng(2026)
    checked = 0
    for rid, r in o.robots.items():
        if not r.allowed:
            continue
        joints = [r.urdf.joint_map[n] for n in r.joint_names]
        lo = np.array([max(j.limit.lower, -math.pi) if j.limit is not None and j.limit.lower is not None else -math.pi for j in joints])
        hi = np.array([min(j.limit.upper, math.pi) if j.limit is not None and j.limit.upper is not None else math.pi for j in joints])
        closest = {}
        for _ in range(200):
            o.set_joints({rid: rng.uniform(lo, hi)})
            for pair in r.allowed:
                a, b = sorted(pair)
                d = o.body_distance(f"{rid}:{a}", f"{rid}:{b}")
                closest[(a, b)] = min(closest.get((a, b), math.inf), d)
        checked += len(closest)
        assert all(d > s_min for d in closest.values()), (rid, {p: round(d, 4) for p, d in closest.items() if d <= s_min})
    assert checked == (11 if cell_path == TWO_ARM else 1)  # every listed pair (ur5 5, ur10 6; xarm7 1)
