"""The exact distance engine: per-link minimum mesh distances of one robot to everything else in the cell.

Exactness: every pair (link, other object) is either computed with python-fcl's BVH mesh
distance (the exhaustive answer), certified by a convex-hull query whose lower and upper
bounds agree within CERT_TOL, or skipped because a proven lower bound is already no better
than the best exact value for that link. Lower bounds used for skipping:
  - bounding spheres: |c_a - c_b| - r_a - r_b;
  - hull support gap along a direction n: min_b n.b - max_a n.a over the hull vertices,
    valid for any n (GJK only supplies a good n, so its rounding cannot make it unsafe).
A hull query is accepted as the exact value only when both hull witness points lie on
the original mesh surfaces (then d_mesh <= |p - q|) and |p - q| minus the support-gap
bound is below CERT_TOL.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import fcl
import numpy as np
import trimesh

from services.common import meshes as meshlib
from services.common.cell import Cell, ObstacleSpec
from services.common.robot import RobotModel

CERT_TOL = 5e-10  # m: certified hull values are within this of the BVH distance
SURFACE_TOL = 1e-10  # m: a hull witness point this close to the mesh is on its surface
_EYE3 = np.eye(3)


def obstacle_mesh(o: ObstacleSpec) -> trimesh.Trimesh:
    if o.shape == "box":
        return meshlib.box(o.size)
    if o.shape == "cylinder":
        return meshlib.cylinder(o.size[0], o.size[1])
    if o.shape == "sphere":
        return meshlib.sphere(o.size[0])
    m = trimesh.load(o.mesh, force="mesh")
    if o.size and o.size[0] != 1.0:
        m.apply_scale(o.size[0])
    return m


class Body:
    """A rigid mesh with its BVH, hull and bounding sphere, and its current pose in the cell."""

    __slots__ = ("name", "robot", "link", "mesh", "bvh", "obj", "hull_v", "hull_obj", "center", "radius", "R", "t", "dirty", "_pt")

    def __init__(self, name: str, robot: str | None, link: str, mesh: trimesh.Trimesh):
        self.name, self.robot, self.link, self.mesh = name, robot, link, mesh
        v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
        f = np.ascontiguousarray(mesh.faces, dtype=np.int32)
        self.bvh = fcl.BVHModel()
        self.bvh.beginModel(len(v), len(f))
        self.bvh.addSubModel(v, f)
        self.bvh.endModel()
        self.obj = fcl.CollisionObject(self.bvh, fcl.Transform())
        hull = mesh.convex_hull
        self.hull_v = np.ascontiguousarray(hull.vertices, dtype=np.float64)
        faces = np.hstack([np.full((len(hull.faces), 1), 3), hull.faces]).ravel()
        self.hull_obj = fcl.CollisionObject(fcl.Convex(self.hull_v, len(hull.faces), faces), fcl.Transform())
        lo, hi = v.min(axis=0), v.max(axis=0)
        self.center = (lo + hi) / 2
        self.radius = float(np.max(np.linalg.norm(v - self.center, axis=1))) * (1 + 1e-12) + 1e-12
        self.R, self.t = _EYE3.copy(), np.zeros(3)
        self.dirty = True
        self._pt = fcl.CollisionObject(fcl.Sphere(0.0), fcl.Transform())

    def set_pose(self, T: np.ndarray):
        self.R = T[:3, :3]
        self.t = T[:3, 3]
        self.dirty = True

    def sync(self):
        if self.dirty:
            tf = fcl.Transform(self.R, self.t)
            self.obj.setTransform(tf)
            self.hull_obj.setTransform(tf)
            self.dirty = False

    def world_center(self) -> np.ndarray:
        return self.R @ self.center + self.t

    def support(self, n: np.ndarray) -> float:
        """max over hull vertices of n . x in the cell frame."""
        return float(np.max(self.hull_v @ (self.R.T @ n))) + float(n @ self.t)

    def surface_distance(self, p: np.ndarray) -> float:
        """Distance from a cell-frame point to this mesh's surface."""
        self._pt.setTranslation(p)
        return fcl.distance(self._pt, self.obj, _REQ_PLAIN)


_REQ = fcl.DistanceRequest(enable_nearest_points=True, enable_signed_distance=True)
_REQ_PLAIN = fcl.DistanceRequest()
_COLL_REQ = fcl.CollisionRequest(num_max_contacts=1, enable_contact=True)


@dataclass
class PairResult:
    distance: float
    other: str
    point: tuple[float, float, float]
    other_point: tuple[float, float, float]


@dataclass
class QueryResult:
    """Minimum of a robot's links: overall and per link."""

    distance: float
    link: str
    other: str
    point: tuple[float, float, float]
    other_point: tuple[float, float, float]
    links: dict[str, PairResult]
    stats: dict = field(default_factory=dict)

    def as_json(self) -> dict:
        return {
            "distance": self.distance,
            "link": self.link,
            "other": self.other,
            "point": list(self.point),
            "other_point": list(self.other_point),
            "links": {ln: {"distance": r.distance, "other": r.other} for ln, r in self.links.items()},
        }


def exact_pair(a: Body, b: Body) -> tuple[float, np.ndarray, np.ndarray]:
    """python-fcl BVH distance with contact as 0 and witness points in the cell frame."""
    a.sync()
    b.sync()
    res = fcl.DistanceResult()
    d = fcl.distance(a.obj, b.obj, _REQ, res)
    if d <= 0.0:
        return 0.0, *_contact_point(a, b, res)
    return d, np.asarray(res.nearest_points[0], dtype=float), np.asarray(res.nearest_points[1], dtype=float)


def _contact_point(a: Body, b: Body, res) -> tuple[np.ndarray, np.ndarray]:
    cres = fcl.CollisionResult()
    if fcl.collide(a.obj, b.obj, _COLL_REQ, cres) and cres.contacts:
        p = np.asarray(cres.contacts[0].pos, dtype=float)
        return p, p.copy()
    p = np.asarray(res.nearest_points[0], dtype=float)
    return p, p.copy()


class Scene:
    """Every body of a cell with its current pose; queries one robot's links against all other bodies."""

    def __init__(self, cell: Cell, models: dict[str, RobotModel] | None = None):
        self.cell = cell
        self.models = models or {r.id: RobotModel(r) for r in cell.robots}
        self.bodies: list[Body] = []
        self.robot_bodies: dict[str, list[Body]] = {}
        for r in cell.robots:
            m = self.models[r.id]
            lm = m.link_meshes()
            bl = [Body(f"{r.id}:{ln}", r.id, ln, lm[ln]) for ln in m.links]
            self.robot_bodies[r.id] = bl
            self.bodies.extend(bl)
        self.obstacle_bodies: dict[str, Body] = {}
        for o in cell.obstacles:
            b = Body(f"obstacle:{o.id}", None, o.id, obstacle_mesh(o))
            b.set_pose(o.pose)
            self.obstacle_bodies[o.id] = b
            self.bodies.append(b)
        self.enabled = {b.name: True for b in self.bodies}
        for r in cell.robots:
            self.set_robot(r.id, [w for w in r.program.waypoints[0].q])

    def set_robot(self, rid: str, q) -> None:
        T = self.models[rid].fk(q)
        for b in self.robot_bodies[rid]:
            b.set_pose(T[b.link])

    def set_obstacle(self, oid: str, T: np.ndarray) -> None:
        self.obstacle_bodies[oid].set_pose(T)

    def set_enabled(self, name: str, on: bool) -> None:
        """Disable a body (e.g. an obstacle whose pose is unknown) so queries ignore it."""
        self.enabled[name] = on

    def others(self, rid: str) -> list[Body]:
        return [b for b in self.bodies if b.robot != rid and self.enabled[b.name]]

    def own(self, rid: str, links=None) -> list[Body]:
        bl = self.robot_bodies[rid]
        if links is None:
            return bl
        want = set(links)
        unknown = want - {b.link for b in bl}
        if unknown:
            raise KeyError(f"robot {rid} has no links {sorted(unknown)}")
        return [b for b in bl if b.link in want]

    def query(self, rid: str, links=None) -> QueryResult:
        """Exact per-link minima of robot ``rid`` (optionally a subset of its links) against all other bodies."""
        own, others = self.own(rid, links), self.others(rid)
        if not others:
            raise ValueError(f"robot {rid}: nothing else in the cell to measure against")
        ca = np.array([b.world_center() for b in own])
        cb = np.array([b.world_center() for b in others])
        ra = np.array([b.radius for b in own])
        rb = np.array([b.radius for b in others])
        lb0 = np.linalg.norm(ca[:, None, :] - cb[None, :, :], axis=2) - ra[:, None] - rb[None, :]
        stats = {"pairs": len(own) * len(others), "hull": 0, "certified": 0, "exact": 0}
        per_link: dict[str, PairResult] = {}
        for i, a in enumerate(own):
            per_link[a.link] = self._link_min(a, others, lb0[i], stats)
        best = min(per_link, key=lambda ln: per_link[ln].distance)
        r = per_link[best]
        return QueryResult(r.distance, best, r.other, r.point, r.other_point, per_link, stats)

    def _link_min(self, a: Body, others: list[Body], lb0: np.ndarray, stats: dict) -> PairResult:
        heap = [(max(float(x), 0.0), 0, j) for j, x in enumerate(lb0)]
        heapq.heapify(heap)
        best = math.inf
        found: tuple[float, int, np.ndarray, np.ndarray] | None = None
        while heap:
            bound, level, j = heapq.heappop(heap)
            if bound >= best:
                break
            b = others[j]
            if level == 0:
                lb, cert = self._hull_bound(a, b, stats)
                if cert is not None:
                    d, p, q = cert
                    if d < best:
                        best, found = d, (d, j, p, q)
                elif lb < best:
                    heapq.heappush(heap, (lb, 1, j))
            else:
                stats["exact"] += 1
                d, p, q = exact_pair(a, b)
                if d < best:
                    best, found = d, (d, j, p, q)
        d, j, p, q = found
        return PairResult(d, others[j].name, tuple(map(float, p)), tuple(map(float, q)))

    def _hull_bound(self, a: Body, b: Body, stats: dict):
        """(proven lower bound, certified exact (d, p, q) or None) from the two convex hulls."""
        stats["hull"] += 1
        a.sync()
        b.sync()
        res = fcl.DistanceResult()
        dh = fcl.distance(a.hull_obj, b.hull_obj, _REQ, res)
        if not dh > 0.0:
            return 0.0, None
        p = np.asarray(res.nearest_points[0], dtype=float)
        q = np.asarray(res.nearest_points[1], dtype=float)
        gap = q - p
        norm = math.sqrt(float(gap @ gap))
        if not norm > 0.0 or not math.isfinite(norm):
            return 0.0, None
        n = gap / norm
        # Support functions over hull vertices bound the mesh distance from below for any n.
        lb = -b.support(-n) - a.support(n)
        lb = lb - 1e-12 * (1.0 + abs(lb))
        if lb < 0.0:
            lb = 0.0
        if norm - lb <= CERT_TOL:
            ea = a.surface_distance(p)
            if ea <= SURFACE_TOL:
                eb = b.surface_distance(q)
                if eb <= SURFACE_TOL and norm + ea + eb - lb <= CERT_TOL:
                    stats["certified"] += 1
                    return lb, (norm, p, q)
        return lb, None

    def exhaustive(self, rid: str, links=None) -> QueryResult:
        """Reference answer: python-fcl BVH distance over every pair, no pruning."""
        own, others = self.own(rid, links), self.others(rid)
        per_link = {}
        for a in own:
            best = None
            for b in others:
                d, p, q = exact_pair(a, b)
                if best is None or d < best.distance:
                    best = PairResult(d, b.name, tuple(map(float, p)), tuple(map(float, q)))
            per_link[a.link] = best
        bl = min(per_link, key=lambda ln: per_link[ln].distance)
        r = per_link[bl]
        return QueryResult(r.distance, bl, r.other, r.point, r.other_point, per_link, {"pairs": len(own) * len(others)})
