"""Random cells written as YAML files (deterministic from a seed), and random joint vectors within URDF limits."""

from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path

import numpy as np
import trimesh
import yaml
import yourdfpy
from scipy.spatial.transform import Rotation

from oracle import Oracle, erd_root, winding

ROOT = Path(__file__).resolve().parent.parent
MESHES = ROOT / "cells" / "meshes"
TOOLS = [str(MESHES / "gripper.stl"), str(MESHES / "welding_torch.stl")]
ERD = "package://example-robot-data/robots/"

# key: (urdf, flange links a tool may go on, weight); the robots no shipped cell uses weigh more
ROBOTS = {
    "ur3": (ERD + "ur_description/urdf/ur3_robot.urdf", ("wrist_3_link",), 3.0),
    "ur5": (ERD + "ur_description/urdf/ur5_robot.urdf", ("wrist_3_link",), 0.8),
    "ur10": (ERD + "ur_description/urdf/ur10_robot.urdf", ("wrist_3_link",), 0.8),
    "panda": (ERD + "panda_description/urdf/panda.urdf", ("panda_link7", "panda_hand"), 3.0),
    "xarm7": (ERD + "xarm_description/urdf/xarm7.urdf", ("link7",), 1.0),
    "kinova": (ERD + "kinova_description/robots/kinova.urdf", ("j2s6s200_link_6",), 2.0),
    "z1": (ERD + "z1_description/urdf/z1.urdf", ("link06", "gripperStator"), 2.5),
}
SHAPES = ("box", "cylinder", "sphere", "mesh")
VISUAL = ("ur5", "xarm7")  # the engine builds the others' visual meshes in 7-45 s (Panda's and Z1's: 10^4 pieces)


def urdf_path(uri: str) -> str:
    return str(erd_root() / uri[len(ERD) - len("robots/"):]) if uri.startswith("package://") else uri


@lru_cache(maxsize=16)
def joint_limits(urdf: str) -> tuple[tuple[float, float], ...]:
    """(lower, upper) of each actuated joint in yourdfpy's order; continuous (or unlimited) joints: +-pi."""
    u = yourdfpy.URDF.load(urdf_path(urdf), build_scene_graph=False, load_meshes=False, load_collision_meshes=False)
    out = []
    for n in u.actuated_joint_names:
        j = u.joint_map[n]
        if j.type == "continuous" or j.limit is None or j.limit.lower is None or j.limit.upper is None:
            out.append((-math.pi, math.pi))
        else:
            out.append((float(j.limit.lower), float(j.limit.upper)))
    return tuple(out)


def random_q(urdf: str, rng: np.random.Generator) -> list[float]:
    """A joint vector uniformly within the URDF limits (continuous joints within +-pi)."""
    return [float(rng.uniform(lo, hi)) for lo, hi in joint_limits(urdf)]


def _pose_dict(T: np.ndarray, rng: np.random.Generator | None = None) -> dict:
    """A cell pose: {xyz, rpy} or (sometimes) {xyz, quat}."""
    xyz = [float(x) for x in T[:3, 3]]
    R = Rotation.from_matrix(T[:3, :3])
    if rng is not None and rng.random() < 0.3:
        return {"xyz": xyz, "quat": [float(x) for x in R.as_quat()]}
    return {"xyz": xyz, "rpy": [float(x) for x in R.as_euler("xyz")]}


def _T(xyz, R=None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = xyz
    return T


def write_mesh(kind: str, path: Path, rng: np.random.Generator) -> str:
    """An STL obstacle mesh: "torus" and "annulus" (closed, non-convex), "convex" (closed hull of random points),
    "pieces" (two disjoint closed boxes, 0.3 m apart)."""
    if kind == "torus":
        R = rng.uniform(0.08, 0.2)
        m = trimesh.creation.torus(major_radius=R, minor_radius=rng.uniform(0.02, 0.6 * R))
    elif kind == "annulus":
        r1 = rng.uniform(0.05, 0.15)
        m = trimesh.creation.annulus(r_min=r1, r_max=r1 + rng.uniform(0.03, 0.1), height=rng.uniform(0.03, 0.3))
    elif kind == "convex":
        m = trimesh.convex.convex_hull(rng.normal(size=(40, 3)) * rng.uniform(0.04, 0.15, 3))
    elif kind == "pieces":
        a = trimesh.creation.box(extents=[0.04, 0.04, 0.04])
        b = trimesh.creation.box(extents=[0.05, 0.03, 0.06], transform=_T([0.3, 0.0, 0.0]))
        m = trimesh.util.concatenate([a, b])
    else:
        raise ValueError(kind)
    assert m.is_watertight and m.volume > 0, kind
    m.export(path, file_type="stl")
    return str(path)


def _random_rotation(rng) -> np.ndarray:
    return Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()


def _obstacle(i: int, shape: str, centre, rng, folder: Path, seed: int) -> dict:
    o: dict = {"id": f"ob{i}", "shape": shape, "pose": _pose_dict(_T(centre, _random_rotation(rng)), rng)}
    if shape == "box":
        o["size"] = [float(x) for x in rng.uniform(0.04, 0.45, 3)]
    elif shape == "cylinder":
        o["size"] = [float(rng.uniform(0.03, 0.18)), float(rng.uniform(0.08, 0.7))]
    elif shape == "sphere":
        o["size"] = [float(rng.uniform(0.03, 0.2))]
    else:
        kind = ("torus", "annulus", "convex")[int(rng.integers(3))]
        o["mesh"] = write_mesh(kind, folder / f"random_{seed}_ob{i}_{kind}.stl", rng)
        if rng.random() < 0.4:
            o["size"] = [float(rng.uniform(0.6, 1.6))]
    return o


def make_cell(seed: int, folder, *, robots: list[str] | None = None, containment: bool = False,
              geometry: str | None = None, self_collision: bool = True) -> str:
    """Write a random cell file into ``folder`` and return its path.

    1-3 robots from ROBOTS (weighted), bases 0.6-1.2 m from a previous one, random yaw and sometimes a
    tilt; a tool (gripper or torch) on a random flange of the arm at a rotated pose; 1-3 obstacles of
    every shape near the robots; each robot a two-waypoint program. ``containment`` adds, at the first
    robot's first waypoint, a small obstacle inside one of its closed link meshes and a large box or
    cylinder around one of its links. ``self_collision`` sometimes writes allowed pairs or check: false.
    """
    rng = np.random.default_rng(seed)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    keys = list(ROBOTS)
    w = np.array([ROBOTS[k][2] for k in keys])
    if robots is None:
        n = int(rng.choice(3, p=[0.5, 0.35, 0.15])) + 1
        robots = [keys[int(rng.choice(len(keys), p=w / w.sum()))] for _ in range(n)]
    bases: list[np.ndarray] = []
    rdocs = []
    for i, key in enumerate(robots):
        uri, flanges, _ = ROBOTS[key]
        if not bases:
            p = np.array([0.0, 0.0, rng.uniform(0.0, 0.2)])
        else:
            ang = rng.uniform(-math.pi, math.pi)
            p = bases[int(rng.integers(len(bases)))] + rng.uniform(0.6, 1.2) * np.array([math.cos(ang), math.sin(ang), 0.0])
            p[2] = rng.uniform(0.0, 0.3)
        bases.append(p)
        tilt = rng.uniform(-0.3, 0.3, 2) if rng.random() < 0.3 else np.zeros(2)
        R = Rotation.from_euler("xyz", [tilt[0], tilt[1], rng.uniform(-math.pi, math.pi)]).as_matrix()
        d: dict = {"id": f"{key}_{i}", "urdf": uri, "base": _pose_dict(_T(p, R), rng)}
        d["geometry"] = geometry or ("visual" if rng.random() < 0.15 and key in VISUAL else "collision")
        if rng.random() < 0.85:
            rpy = [rng.uniform(-0.7, 0.7), rng.uniform(-0.7, 0.7), rng.uniform(-math.pi, math.pi)]
            tp = _T([rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), rng.uniform(0.0, 0.08)], Rotation.from_euler("xyz", rpy).as_matrix())
            d["tool"] = {"mesh": TOOLS[int(rng.integers(2))], "link": flanges[int(rng.integers(len(flanges)))], "pose": _pose_dict(tp, rng)}
        q0, q1 = random_q(uri, rng), random_q(uri, rng)
        d["program"] = {"loop": False, "waypoints": [{"q": q0}, {"q": q1, "t": 2.0}]}
        rdocs.append(d)
    obstacles = []
    for i in range(int(rng.integers(1, 4))):
        shape = SHAPES[(seed + i) % 4] if i == 0 else SHAPES[int(rng.integers(4))]
        b = bases[int(rng.integers(len(bases)))]
        ang = rng.uniform(-math.pi, math.pi)
        centre = b + rng.uniform(0.2, 0.8) * np.array([math.cos(ang), math.sin(ang), 0.0])
        centre[2] = rng.uniform(0.05, 0.9)
        obstacles.append(_obstacle(i, shape, centre, rng, folder, seed))
    doc = {"cell": f"random_{seed}", "rate_hz": 100, "robots": rdocs, "obstacles": obstacles}
    path = folder / f"random_{seed}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    if self_collision:
        _self_collision(doc, path, rng)
    if containment:
        _containment(doc, path, rng, folder)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return str(path)


def _self_collision(doc: dict, path: Path, rng) -> None:
    o = Oracle(path)
    for d in doc["robots"]:
        u = rng.random()
        if u < 0.15:
            d["self_collision"] = {"check": False}
        elif u < 0.5:
            pairs = o.robots[d["id"]].self_pairs()
            pick = rng.choice(len(pairs), size=min(len(pairs), int(rng.integers(1, 4))), replace=False) if pairs else []
            d["self_collision"] = {"allowed": [list(pairs[int(k)]) for k in pick]}


def _containment(doc: dict, path: Path, rng, folder: Path) -> None:
    """At the first robot's first waypoint: a small obstacle inside a closed link element, and a large box
    or cylinder around a link (with a margin, so that the surfaces do not meet)."""
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    o = Oracle(path, include_self=False)
    rid = doc["robots"][0]["id"]
    bodies = [b for b in o.bodies.values() if b.robot == rid]
    closed = [(b, e) for b in bodies for e in b.elems if e.kind == "mesh" and e.solid and e.mesh.volume > 1e-5]
    n = len(doc["obstacles"])
    if closed:
        b, e = closed[int(rng.integers(len(closed)))]
        x, clearance = _interior_point(e.mesh, rng)
        if clearance > 0.004:
            c = e.to_world(x)
            r = min(0.5 * clearance, 0.02)
            if rng.random() < 0.5:
                doc["obstacles"].append({"id": f"ob{n}", "shape": "sphere", "size": [float(r)], "pose": {"xyz": [float(v) for v in c]}})
            else:
                s = 2 * r / math.sqrt(3)  # half diagonal r
                doc["obstacles"].append({"id": f"ob{n}", "shape": "box", "size": [float(s)] * 3,
                                         "pose": _pose_dict(_T(c, _random_rotation(rng)), rng)})
            n += 1
    b = bodies[int(rng.integers(len(bodies)))]
    pts = np.vstack([_world_points(e) for e in b.elems])
    R = _random_rotation(rng)
    local = pts @ R
    margin = 0.02
    if rng.random() < 0.5:
        lo, hi = local.min(axis=0) - margin, local.max(axis=0) + margin
        doc["obstacles"].append({"id": f"ob{n}", "shape": "box", "size": [float(v) for v in hi - lo],
                                 "pose": _pose_dict(_T(R @ ((lo + hi) / 2), R), rng)})
    else:
        lo, hi = local.min(axis=0), local.max(axis=0)
        mid = (lo + hi) / 2
        r = float(np.linalg.norm(local[:, :2] - mid[:2], axis=1).max()) + margin
        doc["obstacles"].append({"id": f"ob{n}", "shape": "cylinder", "size": [r, float(hi[2] - lo[2] + 2 * margin)],
                                 "pose": _pose_dict(_T(R @ mid, R), rng)})


def _world_points(e) -> np.ndarray:
    """Points whose hull holds the element (vertices; a primitive's corners or its bounding box's)."""
    if e.kind == "mesh":
        return np.asarray(e.mesh.vertices) @ e.T[:3, :3].T + e.T[:3, 3]
    if e.kind == "box":
        h = np.asarray(e.size) / 2
    elif e.kind == "cylinder":
        h = np.array([e.size[0], e.size[0], e.size[1] / 2])
    else:
        h = np.full(3, e.size[0])
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
    return corners @ e.T[:3, :3].T + e.T[:3, 3]


def _interior_point(m: trimesh.Trimesh, rng) -> tuple[np.ndarray, float]:
    """A point inside a closed mesh (its frame) as far from the surface as a few hundred samples find."""
    lo, hi = m.bounds
    pts = rng.uniform(lo, hi, size=(300, 3))
    tris = np.asarray(m.triangles, dtype=float)
    inside = [p for p in pts if abs(winding(tris, p)) > 0.5]
    if not inside:
        return lo, 0.0
    d = trimesh.proximity.closest_point(m, np.array(inside))[1]
    k = int(np.argmax(d))
    return np.asarray(inside[k]), float(d[k])
