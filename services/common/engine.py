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

Each mesh is held as parts that partition its triangles (the connected components of a
tool built from primitives, spatial clusters of a large link mesh). The distance to a mesh
is the minimum over its triangles, so the minimum over its parts is the same number, while
the parts' hulls are tighter and more often certifiable. The exhaustive reference keeps
the whole meshes.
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


TREE_DEPTH = 1
LEAF_FACES = 64  # parts are split until they have at most this many triangles
SPLIT_WAYS = 4


def split_mesh(mesh: trimesh.Trimesh) -> list[trimesh.Trimesh]:
    """First split of a mesh: its connected components, or spatial clusters of a single large component."""
    try:
        comps = mesh.split(only_watertight=False)
    except Exception:
        comps = []
    if len(comps) > 1 and sum(len(c.faces) for c in comps) == len(mesh.faces) and all(_hull_ok(c) for c in comps):
        return list(comps)
    if len(mesh.faces) <= LEAF_FACES:
        return [mesh]
    parts = _cluster(mesh, min(SPLIT_WAYS, int(math.ceil(len(mesh.faces) / LEAF_FACES))))
    if len(parts) > 1 and all(_hull_ok(p) for p in parts):
        return parts
    return [mesh]


def _cluster(mesh: trimesh.Trimesh, k: int) -> list[trimesh.Trimesh]:
    from scipy.cluster.vq import kmeans2

    cent = mesh.triangles_center
    _, label = kmeans2(cent, k, seed=7, minit="++", iter=20)
    parts = []
    for c in range(k):
        faces = np.nonzero(label == c)[0]
        if len(faces):
            parts.append(mesh.submesh([faces], append=True, repair=False))
    return parts


SPHERES = 8  # bounding spheres per body: each covers a cluster of its triangles


def _sphere_cover(mesh: trimesh.Trimesh, center: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """SPHERES spheres whose union contains every triangle (each holds all vertices of its triangles)."""
    cs, rs = [center], [radius]
    if len(mesh.faces) > SPHERES:
        from scipy.cluster.vq import kmeans2

        _, label = kmeans2(mesh.triangles_center, SPHERES, seed=11, minit="++", iter=20)
        cs, rs = [], []
        for k in range(SPHERES):
            faces = np.nonzero(label == k)[0]
            if not len(faces):
                continue
            pts = mesh.vertices[np.unique(mesh.faces[faces])]
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            c = (lo + hi) / 2
            cs.append(c)
            rs.append(float(np.max(np.linalg.norm(pts - c, axis=1))) * (1 + 1e-12) + 1e-12)
    while len(cs) < SPHERES:
        cs.append(cs[0])
        rs.append(rs[0])
    return np.array(cs, dtype=float), np.array(rs, dtype=float)


def _sphere_bounds(pa: list, pb: list) -> np.ndarray:
    """Lower bound on the distance of every pair (a, b): the closest pair of their covering spheres."""
    ca = np.concatenate([x.world_spheres() for x in pa])
    cb = np.concatenate([y.world_spheres() for y in pb])
    ra = np.concatenate([x.sph_r for x in pa])
    rb = np.concatenate([y.sph_r for y in pb])
    d = np.sqrt(((ca[:, None, :] - cb[None, :, :]) ** 2).sum(axis=2)) - ra[:, None] - rb[None, :]
    return np.maximum(d.reshape(len(pa), SPHERES, len(pb), SPHERES).min(axis=(1, 3)), 0.0)


def _hull_ok(m: trimesh.Trimesh) -> bool:
    try:
        h = m.convex_hull
        return len(h.faces) >= 4 and h.volume > 1e-12
    except Exception:
        return False


class Body:
    """A rigid mesh with its BVH, hull and bounding sphere, and its current pose in the cell."""

    __slots__ = ("name", "robot", "link", "mesh", "bvh", "obj", "hull_v", "hull_obj", "convex", "center", "radius", "R", "t", "dirty", "_pt", "children", "sph_c", "sph_r", "_vw", "_sw")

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
        # A convex mesh is its own hull: every hull witness point is on its surface.
        self.convex = bool(mesh.is_watertight and mesh.is_convex and len(hull.vertices) == len(np.unique(v, axis=0)))
        self.hull_v = np.ascontiguousarray(hull.vertices, dtype=np.float64)
        faces = np.hstack([np.full((len(hull.faces), 1), 3), hull.faces]).ravel()
        self.hull_obj = fcl.CollisionObject(fcl.Convex(self.hull_v, len(hull.faces), faces), fcl.Transform())
        lo, hi = v.min(axis=0), v.max(axis=0)
        self.center = (lo + hi) / 2
        self.radius = float(np.max(np.linalg.norm(v - self.center, axis=1))) * (1 + 1e-12) + 1e-12
        self.sph_c, self.sph_r = _sphere_cover(mesh, self.center, self.radius)
        self.R, self.t = _EYE3.copy(), np.zeros(3)
        self.dirty = True
        self.children: list[Body] | None = None
        self._vw = None
        self._sw = None
        self._pt = fcl.CollisionObject(fcl.Sphere(0.0), fcl.Transform())

    def set_pose(self, T: np.ndarray):
        self.R = T[:3, :3]
        self.t = T[:3, 3]
        self.dirty = True
        self._vw = None
        self._sw = None
        if self.children:
            for c in self.children:
                c.set_pose(T)

    def build_tree(self, depth: int = 0) -> None:
        """Children that partition this body's triangles, recursively, for the query to descend into."""
        if depth >= TREE_DEPTH:
            return
        pieces = split_mesh(self.mesh)
        if len(pieces) > 1:
            self.children = [Body(self.name, self.robot, self.link, pm) for pm in pieces]
            for c in self.children:
                c.build_tree(depth + 1)

    def leaves(self) -> int:
        return 1 if not self.children else sum(c.leaves() for c in self.children)

    def sync(self):
        if self.dirty:
            tf = fcl.Transform(self.R, self.t)
            self.obj.setTransform(tf)
            self.hull_obj.setTransform(tf)
            self.dirty = False

    def world_spheres(self) -> np.ndarray:
        sw = self._sw
        if sw is None:
            sw = self._sw = self.sph_c @ self.R.T + self.t
        return sw

    def world_center(self) -> np.ndarray:
        return self.R @ self.center + self.t

    def support(self, n: np.ndarray) -> float:
        """max over hull vertices of n . x in the cell frame."""
        vw = self._vw
        if vw is None:
            vw = self._vw = self.hull_v @ self.R.T + self.t
        return (vw @ n).max()

    def surface_distance(self, p: np.ndarray) -> float:
        """Distance from a cell-frame point to this mesh's surface."""
        self._pt.setTranslation(p)
        return fcl.distance(self._pt, self.obj, _REQ_PLAIN)


_REQ = fcl.DistanceRequest(enable_nearest_points=True, enable_signed_distance=True)
# GJK for hulls: the solver only picks the direction of a support-gap bound, so any solver is safe; this one is the more precise.
_REQ_HULL = fcl.DistanceRequest(enable_nearest_points=True, gjk_solver_type=fcl.GJKSolverType.GST_INDEP)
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
    """A point on both surfaces where they meet: on an edge of one colliding triangle where it pierces the other."""
    cres = fcl.CollisionResult()
    if fcl.collide(a.obj, b.obj, _COLL_REQ, cres) and cres.contacts:
        c = cres.contacts[0]
        ta = a.R @ a.mesh.vertices[a.mesh.faces[c.b1]].T
        tb = b.R @ b.mesh.vertices[b.mesh.faces[c.b2]].T
        pt = _triangles_meet((ta.T + a.t), (tb.T + b.t))
        if pt is None:
            pt = np.asarray(c.pos, dtype=float)
        return pt, pt.copy()
    p = np.asarray(res.nearest_points[0], dtype=float)
    return p, p.copy()


def _triangles_meet(t1: np.ndarray, t2: np.ndarray) -> np.ndarray | None:
    """A point common to two intersecting triangles (3x3 vertex rows), or None if none is found."""
    for u, v in ((t1, t2), (t2, t1)):
        for i in range(3):
            hit = _segment_triangle(u[i], u[(i + 1) % 3], v)
            if hit is not None:
                return hit
    return None


def _segment_triangle(p0, p1, tri) -> np.ndarray | None:
    e1, e2 = tri[1] - tri[0], tri[2] - tri[0]
    d = p1 - p0
    h = np.cross(d, e2)
    det = float(e1 @ h)
    if abs(det) < 1e-18:
        return None
    f = 1.0 / det
    s = p0 - tri[0]
    u = f * float(s @ h)
    if u < -1e-12 or u > 1 + 1e-12:
        return None
    qv = np.cross(s, e1)
    v = f * float(d @ qv)
    if v < -1e-12 or u + v > 1 + 1e-12:
        return None
    t = f * float(e2 @ qv)
    if t < -1e-12 or t > 1 + 1e-12:
        return None
    return p0 + t * d


class Scene:
    """Every body of a cell with its current pose; queries one robot's links against all other bodies."""

    def __init__(self, cell: Cell, models: dict[str, RobotModel] | None = None):
        self.cell = cell
        self.models = models or {r.id: RobotModel(r) for r in cell.robots}
        self.whole: dict[str, Body] = {}  # name -> the body of a whole mesh (a link, the tool, an obstacle)
        self._cache: dict[tuple[int, int], tuple] = {}
        for r in cell.robots:
            m = self.models[r.id]
            for ln, mesh in m.link_meshes().items():
                self._add(f"{r.id}:{ln}", r.id, ln, mesh)
        for o in cell.obstacles:
            self._add(f"obstacle:{o.id}", None, o.id, obstacle_mesh(o))
            self.set_obstacle(o.id, o.pose)
        self.enabled = {name: True for name in self.whole}
        for r in cell.robots:
            self.set_robot(r.id, r.program.waypoints[0].q)

    def _add(self, name: str, robot: str | None, link: str, mesh: trimesh.Trimesh) -> None:
        whole = Body(name, robot, link, mesh)
        whole.build_tree()
        self.whole[name] = whole

    def _names(self, rid: str) -> list[str]:
        return [f"{rid}:{ln}" for ln in self.models[rid].links]

    def set_robot(self, rid: str, q) -> None:
        T = self.models[rid].fk(q)
        for ln in self.models[rid].links:
            self.whole[f"{rid}:{ln}"].set_pose(T[ln])

    def set_obstacle(self, oid: str, T: np.ndarray) -> None:
        self.whole[f"obstacle:{oid}"].set_pose(np.asarray(T, dtype=float))

    def set_enabled(self, name: str, on: bool) -> None:
        """Disable a body (e.g. an obstacle whose pose is unknown) so queries ignore it."""
        self.enabled[name] = on

    def others(self, rid: str) -> list[Body]:
        return [b for n, b in self.whole.items() if b.robot != rid and self.enabled[n]]

    def own(self, rid: str, links=None) -> list[Body]:
        names = self._names(rid)
        if links is None:
            return [self.whole[n] for n in names]
        have = set(self.models[rid].links)
        unknown = set(links) - have
        if unknown:
            raise KeyError(f"robot {rid} has no links {sorted(unknown)}")
        return [self.whole[f"{rid}:{ln}"] for ln in self.models[rid].links if ln in set(links)]

    def query(self, rid: str, links=None) -> QueryResult:
        """Exact per-link minima of robot ``rid`` (optionally a subset of its links) against all other bodies."""
        own, others = self.own(rid, links), self.others(rid)
        if not others:
            raise ValueError(f"robot {rid}: nothing else in the cell to measure against")
        lb0 = _sphere_bounds(own, others)
        stats = {"pairs": len(own) * len(others), "hull": 0, "certified": 0, "split": 0, "exact": 0, "cached": 0}
        per_link = {a.link: self._link_min(a, others, lb0[i], stats) for i, a in enumerate(own)}
        best = min(per_link, key=lambda ln: per_link[ln].distance)
        r = per_link[best]
        return QueryResult(r.distance, best, r.other, r.point, r.other_point, per_link, stats)

    def _link_min(self, link: Body, others: list[Body], lb0: np.ndarray, stats: dict) -> PairResult:
        # Best-first over bounds that only grow: 0 sphere, 1 hull support gap, then either a
        # certified hull value, a split into the two meshes' parts, or (parts) the exact BVH
        # distance. A pair is refined only while its bound is the smallest left, so the work
        # stops once the best exact value is no worse than every remaining bound.
        tick = 0
        heap = []
        for j, x in enumerate(lb0):
            heap.append((float(x), 0, tick, link, others[j], None))
            tick += 1
        heapq.heapify(heap)
        best = math.inf
        found = None
        while heap:
            bound, level, _, a, b, hull = heapq.heappop(heap)
            if bound >= best:
                break
            if level == 0:
                lb, hull = self._hull_bound(a, b, stats)
                lb = max(lb, bound)
                if lb < best:
                    heapq.heappush(heap, (lb, 1, tick, a, b, hull))
                    tick += 1
            elif level == 1:
                cert = self._certify(a, b, bound, hull, stats)
                if cert is not None:
                    if cert[0] < best:
                        best, found = cert[0], (cert[0], b, cert[1], cert[2])
                    continue
                pa, pb = a.children, b.children
                # Overlapping hulls: near or in contact; one BVH query settles it faster than descending.
                if (pa is None and pb is None) or hull is None:
                    heapq.heappush(heap, (bound, 2, tick, a, b, None))
                    tick += 1
                    continue
                # d(A, B) = min over part pairs, and each part pair is at least d(A, B) >= bound.
                stats["split"] += 1
                pa = pa if pa is not None else [a]
                pb = pb if pb is not None else [b]
                sa = _sphere_bounds(pa, pb)
                for ia, x in enumerate(pa):
                    for ib, y in enumerate(pb):
                        sb = max(float(sa[ia, ib]), bound)
                        if sb < best:
                            heapq.heappush(heap, (sb, 0, tick, x, y, None))
                            tick += 1
            else:
                d, p, q = self._exact_cached(a, b, stats)
                if d < best:
                    best, found = d, (d, b, p, q)
        d, b, p, q = found
        return PairResult(d, b.name, tuple(map(float, p)), tuple(map(float, q)))

    def _exact_cached(self, a: Body, b: Body, stats: dict):
        """BVH distance, reused while the pair's relative pose is bit-identical (e.g. a base link and a fixed obstacle)."""
        rel = np.concatenate(((a.R.T @ b.R).ravel(), a.R.T @ (b.t - a.t)))
        key = (id(a), id(b))
        hit = self._cache.get(key)
        if hit is not None and np.array_equal(hit[0], rel):
            stats["cached"] += 1
            _, d, pa, qa = hit
            return d, a.R @ pa + a.t, a.R @ qa + a.t
        stats["exact"] += 1
        d, p, q = exact_pair(a, b)
        self._cache[key] = (rel, d, a.R.T @ (p - a.t), a.R.T @ (q - a.t))
        return d, p, q

    @staticmethod
    def _hull_bound(a: Body, b: Body, stats: dict):
        """(proven lower bound, hull witness (norm, p, q) or None) from the two convex hulls."""
        stats["hull"] += 1
        a.sync()
        b.sync()
        res = fcl.DistanceResult()
        dh = fcl.distance(a.hull_obj, b.hull_obj, _REQ_HULL, res)
        if not dh > 0.0:
            return 0.0, None
        p = np.asarray(res.nearest_points[0], dtype=float)
        q = np.asarray(res.nearest_points[1], dtype=float)
        gap = q - p
        norm = math.sqrt(float(gap @ gap))
        if not norm > 0.0 or not math.isfinite(norm):
            return 0.0, None
        n = gap / norm
        # Support functions over hull vertices bound the mesh distance from below for any n,
        # so GJK's own tolerance only loosens the bound, never makes it unsafe.
        lb = -b.support(-n) - a.support(n)
        lb = lb - 1e-12 * (1.0 + abs(lb))
        if lb < 0.0:
            lb = 0.0
        return lb, (norm, p, q)

    @staticmethod
    def _certify(a: Body, b: Body, lb: float, hull, stats: dict):
        """The exact pair distance from the hull witness when it provably equals it, else None."""
        if hull is None:
            return None
        norm, p, q = hull
        if norm - lb > CERT_TOL:
            return None
        ea = 0.0 if a.convex else a.surface_distance(p)
        if ea > SURFACE_TOL:
            return None
        eb = 0.0 if b.convex else b.surface_distance(q)
        if eb > SURFACE_TOL or norm + ea + eb - lb > CERT_TOL:
            return None
        stats["certified"] += 1
        return norm, p, q

    def exhaustive(self, rid: str, links=None) -> QueryResult:
        """Reference answer: python-fcl BVH distance over every pair of whole meshes, no pruning."""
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
