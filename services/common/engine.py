"""The exact distance engine: per-link minimum mesh distances of one robot to everything else in the cell.

Exactness: every pair (link, other object) is either computed with python-fcl's BVH mesh
distance (the exhaustive answer), certified by a convex-hull query whose lower and upper
bounds agree within CERT_TOL, or skipped because a proven lower bound is already no better
than the best exact value for that link. Lower bounds used for skipping:
  - covering spheres: |c_a - c_b| - r_a - r_b, with |c_a - c_b| computed from a Gram
    matrix and the rounding of that formula subtracted inside the square root;
  - hull support gap along a direction n: min_b n.b - max_a n.a over the hull vertices,
    valid for any n (GJK only supplies a good n, so its rounding cannot make it unsafe).
A hull query is accepted as the exact value only when both hull witness points lie on
the original mesh surfaces (then d_mesh <= |p - q|) and |p - q| minus the support-gap
bound is below CERT_TOL.

Each mesh is held as a tree of parts: every node's children partition its triangles (the
connected components of a tool built from primitives, spatial clusters of a large link
mesh, and deeper 2-way clusters of parts whose hull strays from their surface). The
distance to a mesh is the minimum over its triangles, so the minimum over the children of
any node is the same number, while the children's hulls are tighter and more often
certifiable. A pair whose certification fails is split on the side(s) whose hull witness
is off its surface (the other side's hull already touches its surface there), and every
child pair starts from the parent's bound (a child pair is at least as far as its parent
pair). Leaves that still fail get the exact BVH distance. The exhaustive reference keeps
the whole meshes.

Anytime: a query may carry a Budget (a clock passed in and a deadline). The search is best-first
over bounds, so at every step the smallest bound still open is a proven lower bound of each link's
minimum; when the budget runs out between two steps, the query stops and reports that bound
(PairResult/QueryResult ``exact`` False, ``gap`` to the best exact candidate, the link's last upper
bound plus the motion since, or a vertex-to-vertex upper bound), never more than the true distance.
Containment tests count against the budget (an untested containment can only be bound by 0); the
self search runs first, on at most SELF_SHARE of it, so a world search that takes all the time still
leaves the own pairs some. What a query proved is kept for the next one as usual, exact values
included as bounds, and every whole pair of a link keeps at least the link's minimum (or its bound)
as its own, so a cut query costs the next one nothing and a link the budget does not reach reports
its last minimum less the motion since.

Poses come from RobotModel.poses, the one definition of every body's frame (meshes in their
body frames, the tool at flange @ tool.pose); unchanged joint values (bit-identical) keep their poses.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import fcl
import numpy as np
import trimesh

from services.common import meshes as meshlib
from services.common.bodies import obstacle_body, obstacle_mesh, robot_body
from services.common.cell import Cell, self_horizon
from services.common.robot import RobotModel

CERT_TOL = 5e-10  # m: certified hull values are within this of the BVH distance
SURFACE_TOL = 1e-10  # m: a hull witness point this close to the mesh is on its surface
_EYE3 = np.eye(3)
_INV_SQRT2 = 1.0 / math.sqrt(2.0)


# A worker's budget (Budget.for_cycle) ends its search this long before the deadline, for reporting the links not
# settled (about 75 us here), and starts no BVH distance (100-250 us for the small parts near contact) with less
# than BVH_RESERVE_NS left: the query then ends within its budget but for the rare longer step.
REPORT_RESERVE_NS = 80_000
BVH_RESERVE_NS = 150_000
SELF_SHARE = 0.25  # the self search runs first, on at most this share of a query's budget; the world search gets the rest
MOTION_REFRESH = 0.02  # m: a body moved further than this since the last query also gets fresh sphere bounds
PLAN_AGE = 8  # a pair is split from memory this many queries in a row before its hulls are asked again
TREE_DEPTH = 3  # levels of parts below a whole mesh
LEAF_FACES = 64  # parts are split until they have at most this many triangles
SPLIT_WAYS = 4  # clusters of the first split
DEEP_MIN_FACES = 96  # deeper splits only for parts this large ...
DEEP_CONCAVITY = 5e-4  # m: ... whose hull strays this far from their surface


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


def _winding(mesh: trimesh.Trimesh, q: np.ndarray) -> float:
    """Winding number of a closed mesh about point ``q`` (its frame): 1 inside, 0 outside (solid angles summed,
    Van Oosterom and Strackee)."""
    t = mesh.triangles - q
    a, b, c = t[:, 0], t[:, 1], t[:, 2]
    la, lb, lc = (np.sqrt(np.einsum("ij,ij->i", x, x)) for x in (a, b, c))
    num = np.einsum("ij,ij->i", a, np.cross(b, c))
    den = la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", b, c) * la + np.einsum("ij,ij->i", c, a) * lb
    return float(np.arctan2(num, den).sum() / (2.0 * math.pi))


def _hull_ok(m: trimesh.Trimesh) -> bool:
    try:
        h = m.convex_hull
        return len(h.faces) >= 4 and h.volume > 1e-12
    except Exception:
        return False


class Body:
    """A rigid mesh (a whole mesh or a part of one) with its BVH, hull and covering spheres.

    Parts share their whole mesh's pose through ``src``; fcl transforms and world-frame
    copies of hull vertices and spheres are refreshed lazily when the pose version changes.
    """

    __slots__ = (
        "name", "robot", "link", "mesh", "bvh", "obj", "hull_v", "hull_obj", "convex", "center", "radius",
        "_R", "_t", "ver", "src", "_tf_ver", "_vw_ver", "_pt", "children", "sph_c", "sph_r", "_vw", "slot",
        "solid", "anchor", "hull_n", "hull_d", "hull_geom",
    )  # fmt: skip

    def __init__(self, name: str, robot: str | None, link: str, mesh: trimesh.Trimesh, src: Body | None = None):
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
        # A closed mesh bounds a solid: a body inside it touches it (see Scene._inside). Hull face planes
        # (n . x <= d) give the first, cheap test of a point against it.
        with np.errstate(invalid="ignore", divide="ignore"):  # trimesh's mass properties of a flat part divide by 0
            self.solid = bool(src is None and mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0)
        # one vertex of each connected piece: a piece inside a solid shows as one of these inside it
        labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(f))
        _, first = np.unique(labels, return_index=True)
        self.anchor = np.ascontiguousarray(v[f[np.sort(first), 0]])
        self.hull_n = np.ascontiguousarray(hull.face_normals, dtype=np.float64)
        self.hull_d = np.einsum("ij,ij->i", self.hull_n, hull.triangles[:, 0, :])
        faces = np.hstack([np.full((len(hull.faces), 1), 3), hull.faces]).ravel()
        self.hull_geom = fcl.Convex(self.hull_v, len(hull.faces), faces)
        self.hull_obj = fcl.CollisionObject(self.hull_geom, fcl.Transform())
        lo, hi = v.min(axis=0), v.max(axis=0)
        self.center = (lo + hi) / 2
        self.radius = float(np.max(np.linalg.norm(v - self.center, axis=1))) * (1 + 1e-12) + 1e-12
        self.sph_c, self.sph_r = _sphere_cover(mesh, self.center, self.radius)
        self._R, self._t = _EYE3.copy(), np.zeros(3)
        self.ver = 0
        self.src = src if src is not None else self
        self._tf_ver = self._vw_ver = -1
        self.children: list[Body] | None = None
        self._vw = None
        self._pt = fcl.CollisionObject(fcl.Sphere(0.0), fcl.Transform())
        self.slot = -1  # this body's row in the scene's arrays of every body and part

    # what a clone shares with the body it is cloned from: geometry computed once, never changed after
    _SHARED = ("mesh", "bvh", "hull_v", "convex", "center", "radius", "sph_c", "sph_r", "solid", "anchor", "hull_n", "hull_d",
               "hull_geom")

    def clone(self, name: str, robot: str | None, link: str, src: Body | None = None) -> Body:
        """The same mesh, tree of parts, hulls and spheres for another body (another robot of the same model): the
        geometry is shared (python-fcl collision objects may share one), the pose and every per-query state its own."""
        b = Body.__new__(Body)
        for f in Body._SHARED:
            setattr(b, f, getattr(self, f))
        b.name, b.robot, b.link = name, robot, link
        b.obj = fcl.CollisionObject(self.bvh, fcl.Transform())
        b.hull_obj = fcl.CollisionObject(self.hull_geom, fcl.Transform())
        b._R, b._t = _EYE3.copy(), np.zeros(3)
        b.ver = 0
        b.src = src if src is not None else b
        b._tf_ver = b._vw_ver = -1
        b._vw = None
        b._pt = fcl.CollisionObject(fcl.Sphere(0.0), fcl.Transform())
        b.slot = -1
        b.children = None if self.children is None else [c.clone(name, robot, link, b.src) for c in self.children]
        return b

    @property
    def R(self) -> np.ndarray:
        """Rotation to the cell frame (a part's is its whole mesh's)."""
        return self.src._R

    @property
    def t(self) -> np.ndarray:
        return self.src._t

    def set_pose(self, T: np.ndarray):
        # In place: a scene keeps every whole body's pose in one array (see Scene._bounds0),
        # and a caller's array changed later must not move the body behind the engine's back.
        self._R[...] = T[:3, :3]
        self._t[...] = T[:3, 3]
        self.ver += 1

    def build_tree(self, depth: int = 0) -> None:
        """Children that partition this body's triangles, recursively, for the query to descend into."""
        if depth >= TREE_DEPTH:
            return
        if depth == 0:
            pieces = split_mesh(self.mesh)
        elif len(self.mesh.faces) >= DEEP_MIN_FACES and self._concavity() > DEEP_CONCAVITY:
            pieces = _cluster(self.mesh, 2)
            if not (len(pieces) > 1 and all(_hull_ok(p) for p in pieces)):
                pieces = [self.mesh]
        else:
            return
        if len(pieces) > 1:
            self.children = [Body(self.name, self.robot, self.link, pm, self.src) for pm in pieces]
            for c in self.children:
                c.build_tree(depth + 1)

    def _concavity(self) -> float:
        """How far the hull's faces stray from the surface (at their centroids), in the local frame."""
        h = self.mesh.convex_hull
        worst = 0.0
        tf = fcl.Transform()
        self.obj.setTransform(tf)
        for c in h.triangles_center:
            self._pt.setTranslation(c)
            worst = max(worst, fcl.distance(self._pt, self.obj, _REQ_PLAIN))
        self._tf_ver = -1
        return worst

    def sync(self):
        s = self.src
        if self._tf_ver != s.ver:
            tf = fcl.Transform(s._R, s._t)
            self.obj.setTransform(tf)
            self.hull_obj.setTransform(tf)
            self._tf_ver = s.ver

    def world_hull(self) -> np.ndarray:
        """Hull vertices in the cell frame (cached per pose)."""
        s = self.src
        if self._vw_ver != s.ver:
            self._vw = self.hull_v @ s._R.T + s._t
            self._vw_ver = s.ver
        return self._vw

    def support(self, n: np.ndarray) -> float:
        """max over hull vertices of n . x in the cell frame."""
        return float((self.world_hull() @ n).max())

    def surface_distance(self, p: np.ndarray) -> float:
        """Distance from a cell-frame point to this mesh's surface."""
        self.sync()
        self._pt.setTranslation(p)
        return fcl.distance(self._pt, self.obj, _REQ_PLAIN)


_REQ = fcl.DistanceRequest(enable_nearest_points=True, enable_signed_distance=True)
# GJK for hulls: the solver only picks the direction of a support-gap bound, so any solver is safe; this one is the more precise.
_REQ_HULL = fcl.DistanceRequest(enable_nearest_points=True, gjk_solver_type=fcl.GJKSolverType.GST_INDEP)
_REQ_PLAIN = fcl.DistanceRequest()
_COLL_REQ = fcl.CollisionRequest(num_max_contacts=1, enable_contact=True)


class Budget:
    """A query's time budget: it runs out once ``clock()`` (integer ns of any monotonic clock the caller
    passes in: the worker's time.perf_counter_ns, a test's fake clock) reaches ``deadline_ns``.

    The search asks between steps (a hull query, a BVH distance, a containment test), so a query
    overruns by at most the one step under way. Once out, it stays out for the rest of the query:
    what it answers then depends only on how many steps fitted.
    """

    __slots__ = ("clock", "deadline_ns", "spent", "stop_ns", "bvh_ns")

    def __init__(self, clock, deadline_ns: int, reserve_ns: int = 0, bvh_ns: int = 0):
        """``reserve_ns``: the search stops this long before the deadline, for the report of what is not settled;
        ``bvh_ns``: a BVH distance (the one step that can take long) is not started with less than this left."""
        self.clock, self.deadline_ns, self.spent = clock, deadline_ns, False
        self.stop_ns, self.bvh_ns = deadline_ns - reserve_ns, bvh_ns

    @classmethod
    def of(cls, clock, budget_ns: int, start_ns: int | None = None, reserve_ns: int = 0, bvh_ns: int = 0) -> "Budget":
        """``budget_ns`` from ``start_ns`` (default: now by ``clock``)."""
        return cls(clock, (clock() if start_ns is None else start_ns) + int(budget_ns), reserve_ns, bvh_ns)

    @classmethod
    def for_cycle(cls, clock, budget_ns: int, start_ns: int | None = None) -> "Budget":
        """A worker's budget on a nanosecond clock: ``budget_ns`` from ``start_ns``, ending the search early enough
        (REPORT_RESERVE_NS, BVH_RESERVE_NS) for the query to end within it."""
        return cls.of(clock, budget_ns, start_ns, REPORT_RESERVE_NS, BVH_RESERVE_NS)

    def out(self) -> bool:
        if not self.spent and self.clock() >= self.stop_ns:
            self.spent = True
        return self.spent

    def room(self, ns: int) -> bool:
        """At least ``ns`` left before the search must stop; spent (from now on) when not."""
        if self.spent:
            return False
        if self.clock() + ns >= self.stop_ns:
            self.spent = True
            return False
        return True

    def share(self, fraction: float) -> "Budget":
        """A budget on the same clock for at most ``fraction`` of what is left of this one from now."""
        if self.out():
            return self
        now = self.clock()
        return Budget(self.clock, min(self.stop_ns, now + int(fraction * (self.stop_ns - now))), 0, self.bvh_ns)


@dataclass
class PairResult:
    distance: float  # exact, or with exact False a proven lower bound (the time budget ran out)
    other: str
    point: tuple[float, float, float]
    other_point: tuple[float, float, float]
    exact: bool = True
    gap: float = 0.0  # the true minimum lies in [distance, distance + gap]; 0 when exact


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
    # the closest pair of this robot's own links (self-collision), with its first link: (link, PairResult)
    self_pair: tuple[str, PairResult] | None = None
    # False when the time budget ran out: distance (and the per-link minima, the self pair marked so) may be
    # proven lower bounds, never above the true values; the true minimum lies in [distance, distance + gap]
    exact: bool = True
    gap: float = 0.0

    def as_json(self) -> dict:
        out = {
            "distance": self.distance,
            "link": self.link,
            "other": self.other,
            "point": list(self.point),
            "other_point": list(self.other_point),
            "links": {ln: {"distance": r.distance, "other": r.other} for ln, r in self.links.items()},
        }
        out["self"] = None  # every pair of the robot's own links beyond the self horizon
        if self.self_pair is not None:
            ln, r = self.self_pair
            out["self"] = {"distance": r.distance, "link": ln, "other": r.other, "point": list(r.point),
                           "other_point": list(r.other_point)}
        return out


def exact_pair(a: Body, b: Body) -> tuple[float, np.ndarray, np.ndarray]:
    """python-fcl BVH distance with contact as 0 and witness points in the cell frame.

    Meshes that intersect are found by a collision query first: it stops at the first pair of
    triangles that meet (about 20 us here, where the distance query of such a pair takes 100 us,
    and costs 1-6 us on a pair that turns out apart).
    """
    pt = touching(a, b)
    if pt is not None:
        return 0.0, pt, pt.copy()
    res = fcl.DistanceResult()
    d = fcl.distance(a.obj, b.obj, _REQ, res)
    if d <= 0.0:
        # touching within the distance query's own tolerance, no triangles crossing: its nearest point
        p = np.asarray(res.nearest_points[0], dtype=float)
        return 0.0, p, p.copy()
    return d, np.asarray(res.nearest_points[0], dtype=float), np.asarray(res.nearest_points[1], dtype=float)


def touching(a: Body, b: Body) -> np.ndarray | None:
    """A point where the two meshes' triangles meet, or None when no triangles cross (python-fcl collision query)."""
    a.sync()
    b.sync()
    cres = fcl.CollisionResult()
    if fcl.collide(a.obj, b.obj, _COLL_REQ, cres) and cres.contacts:
        return _contact_point(a, b, cres.contacts[0])
    return None


def reference_pair(a: Body, b: Body) -> tuple[float, np.ndarray, np.ndarray]:
    """The reference: python-fcl's BVH distance query alone (contact as 0), nothing else asked first."""
    a.sync()
    b.sync()
    res = fcl.DistanceResult()
    d = max(fcl.distance(a.obj, b.obj, _REQ, res), 0.0)
    return d, np.asarray(res.nearest_points[0], dtype=float), np.asarray(res.nearest_points[1], dtype=float)


def _contact_point(a: Body, b: Body, c) -> np.ndarray:
    """A point on both surfaces where they meet: on an edge of one colliding triangle where it pierces the other."""
    ta = a.R @ a.mesh.vertices[a.mesh.faces[c.b1]].T
    tb = b.R @ b.mesh.vertices[b.mesh.faces[c.b2]].T
    pt = _triangles_meet((ta.T + a.t), (tb.T + b.t))
    return np.asarray(c.pos, dtype=float) if pt is None else pt


def _triangles_meet(t1: np.ndarray, t2: np.ndarray) -> np.ndarray | None:
    """A point common to two intersecting triangles (3x3 vertex rows), or None if none is found."""
    u1, u2 = t1.tolist(), t2.tolist()  # plain floats: these 3-vectors are far too small for numpy to pay
    for u, v in ((u1, u2), (u2, u1)):
        for i in range(3):
            hit = _segment_triangle(u[i], u[(i + 1) % 3], v)
            if hit is not None:
                return np.array(hit)
    return None


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _segment_triangle(p0, p1, tri):
    """Where the segment p0-p1 meets the triangle (Moller-Trumbore, closed edges), or None."""
    e1, e2 = _sub(tri[1], tri[0]), _sub(tri[2], tri[0])
    d = _sub(p1, p0)
    h = _cross(d, e2)
    det = _dot(e1, h)
    if abs(det) < 1e-18:
        return None
    f = 1.0 / det
    sv = _sub(p0, tri[0])
    u = f * _dot(sv, h)
    if u < -1e-12 or u > 1 + 1e-12:
        return None
    qv = _cross(sv, e1)
    v = f * _dot(d, qv)
    if v < -1e-12 or u + v > 1 + 1e-12:
        return None
    t = f * _dot(e2, qv)
    if t < -1e-12 or t > 1 + 1e-12:
        return None
    return (p0[0] + t * d[0], p0[1] + t * d[1], p0[2] + t * d[2])


class Scene:
    """Every body of a cell with its current pose; queries one robot's links against all other bodies."""

    def __init__(self, cell: Cell, models: dict[str, RobotModel] | None = None):
        self.cell = cell
        self._gen = 0  # bumped whenever a pose or an enabled flag changes
        self._answers: dict = {}  # (robot, links) -> (generation, QueryResult)
        self._obstacle_pose: dict[str, bytes] = {}
        self.models = models or {r.id: RobotModel(r) for r in cell.robots}
        self.whole: dict[str, Body] = {}  # name -> the body of a whole mesh (a link, the tool, an obstacle)
        self._cache: dict[tuple[int, int], tuple] = {}
        for r in cell.robots:
            m = self.models[r.id]
            for ln, mesh in m.link_meshes().items():
                self._add(robot_body(r.id, ln), r.id, ln, mesh)
        self._q: dict[str, tuple] = {}
        self._poses: dict[str, dict[str, np.ndarray]] = {}
        self._link_bodies = {r.id: [(self.whole[f"{r.id}:{ln}"]) for ln in self.models[r.id].links] for r in cell.robots}
        for o in cell.obstacles:
            self._add(obstacle_body(o.id), None, o.id, obstacle_mesh(o))
            self.set_obstacle(o.id, o.pose)
        self.enabled = {name: True for name in self.whole}
        # One pose array for all whole bodies (their _R/_t become views of its rows) and their
        # covering spheres, so the first bounds of a query come from a few array operations.
        bodies = list(self.whole.values())
        self._index = {b.name: i for i, b in enumerate(bodies)}
        self._Rs = np.array([b._R for b in bodies])
        self._ts = np.array([b._t for b in bodies])
        for i, b in enumerate(bodies):
            b._R, b._t = self._Rs[i], self._ts[i]
        # every body's anchors (one vertex per connected piece) in one array, body by body
        self._anchor = np.vstack([b.anchor for b in bodies])
        self._anchor_of = np.repeat(np.arange(len(bodies)), [len(b.anchor) for b in bodies])
        starts = np.concatenate(([0], np.cumsum([len(b.anchor) for b in bodies])))
        self._anchor_rows = [np.arange(starts[k], starts[k + 1]) for k in range(len(bodies))]
        self._centre = np.array([b.center for b in bodies])
        self._radius = np.array([b.radius for b in bodies])
        self._solid = np.array([b.solid for b in bodies])
        self._sph_c = np.array([b.sph_c for b in bodies])
        self._sph_r = np.array([b.sph_r for b in bodies])
        # Every body and part by slot, with its local bounding sphere, for the motion bounds
        # that let a pair's lower bound from the last query serve again (see _motion).
        self._all: list[Body] = []
        for b in bodies:
            self._number(b)
        self._part_src = np.array([self._index[b.src.name] for b in self._all])
        self._part_c = np.array([b.center for b in self._all])
        self._part_r = np.array([b.radius for b in self._all])
        # query key -> (poses at that query, whole-pair bounds, others' slots,
        #               ({(slot, slot): proven lower bound}, {(slot, slot): split}, {link slot: touching parts}))
        self._memory: dict = {}
        self._geo: dict[tuple, tuple] = {}
        # Self-collision is sought within this distance only: the closest pair of a robot's own links
        # when it is nearer, else none (every own pair proven farther).
        self.self_horizon = self_horizon(cell.policy)
        for r in cell.robots:
            self.set_robot(r.id, r.program.waypoints[0].q)

    def _add(self, name: str, robot: str | None, link: str, mesh: trimesh.Trimesh) -> None:
        # Building a body's parts, hulls and spheres takes most of a scene's start-up; a mesh seen before in this
        # process (another robot of the same model, another scene of the same cell) is cloned from the first.
        key = _mesh_key(mesh)
        template = _TEMPLATES.get(key)
        if template is None:
            template = Body(name, robot, link, mesh)
            template.build_tree()
            _TEMPLATES[key] = template
        self.whole[name] = template.clone(name, robot, link)

    def _number(self, b: Body) -> None:
        b.slot = len(self._all)
        self._all.append(b)
        for c in b.children or ():
            self._number(c)

    def _names(self, rid: str) -> list[str]:
        return [f"{rid}:{ln}" for ln in self.models[rid].links]

    def set_robot(self, rid: str, q) -> None:
        m = self.models[rid]
        try:
            qt = tuple(map(float, q))
        except (TypeError, ValueError):
            qt = None
        if qt is None or len(qt) != len(m.joint_names) or not all(map(math.isfinite, qt)):
            m.fk(q)  # the model's own checks raise on a malformed q
        if self._q.get(rid) == qt:
            return  # the same joint values give the same poses: keep the cached answers
        self._gen += 1
        T = m.poses(qt)
        for b in self._link_bodies[rid]:
            b.set_pose(T[b.link])
        self._q[rid] = qt
        self._poses[rid] = T

    def robot_poses(self, rid: str) -> dict[str, np.ndarray]:
        """link2cell of every link of a robot (geometry or not) at the joints last set, e.g. for point velocities."""
        return self._poses[rid]

    def set_obstacle(self, oid: str, T: np.ndarray) -> None:
        T = np.asarray(T, dtype=float)
        key = T.tobytes()
        if self._obstacle_pose.get(oid) == key:
            return  # unchanged: keep the cached answers
        self._obstacle_pose[oid] = key
        self._gen += 1
        self.whole[f"obstacle:{oid}"].set_pose(T)

    def set_enabled_robot(self, rid: str, on: bool) -> None:
        """Enable or disable every link of a robot (a robot whose joints are unknown is left out and reported)."""
        for ln in self.models[rid].links:
            self.set_enabled(f"{rid}:{ln}", on)

    def set_enabled(self, name: str, on: bool) -> None:
        """Disable a body (e.g. an obstacle whose pose is unknown) so queries ignore it."""
        if self.enabled.get(name) != on:
            self._gen += 1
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

    def query(self, rid: str, links=None, budget: Budget | None = None) -> QueryResult:
        """Exact per-link minima of robot ``rid`` (optionally a subset of its links) against all other bodies.

        Nothing moved since the last query of the same links (robots held, obstacles still):
        the same inputs give the same answer, which is returned again.

        With a ``budget`` that runs out first, the search stops where it is and each link not yet
        settled reports the smallest lower bound still open (the best-first order makes it the link's
        proven lower bound), with ``exact`` False and the gap to the best exact candidate; the result
        is then not kept as the answer for these inputs (the next query carries on from its bounds).
        """
        ckey = (rid, None if links is None else tuple(links))
        hit = self._answers.get(ckey)
        if hit is not None and hit[0] == self._gen:
            return hit[1]
        res = self._query(rid, links, ckey, budget)
        if res.exact:
            self._answers[ckey] = (self._gen, res)
        return res

    def _query(self, rid: str, links, ckey, budget: Budget | None = None) -> QueryResult:
        own, others = self.own(rid, links), self.others(rid)
        if not others:
            raise ValueError(f"robot {rid}: nothing else in the cell to measure against")
        stats = {"pairs": len(own) * len(others), "hull": 0, "certified": 0, "split": 0, "exact": 0, "cached": 0, "touching": 0,
                 "inside": 0, "inexact": 0}
        # The self search first, on a share of the budget: a world search that takes the whole budget must not
        # leave the own pairs with no time at all, cycle after cycle (their bounds would never tighten). Cut
        # there, it goes on after the world search with what is left (from what it proved: little is redone).
        mask = self._self_mask(rid, own)
        self_pair = None
        if mask is not None:
            self_pair = self._self_search(ckey, rid, own, mask, stats, budget.share(SELF_SHARE) if budget is not None else None)
        found = self._search(ckey, own, others, None, stats, per_link=True, budget=budget)
        if self_pair is not None and not self_pair[1].exact and not budget.out():
            self_pair = self._self_search(ckey, rid, own, mask, stats, budget)
        per_link = {a.link: r for a, r in zip(own, found)}
        # an exact link wins a tie: its value is the minimum then, whatever the bounds beside it
        best = min(per_link, key=lambda ln: (per_link[ln].distance, not per_link[ln].exact))
        r = per_link[best]
        res = QueryResult(r.distance, best, r.other, r.point, r.other_point, per_link, stats, self_pair)
        _settle(res, per_link.values())
        if self_pair is not None and not self_pair[1].exact:
            res.exact = False
        return res

    def _self_search(self, ckey, rid: str, own: list[Body], mask, stats: dict, budget: Budget | None):
        """The closest pair of the robot's own links within the self horizon: (link, PairResult) or None."""
        sp = self._search(ckey + ("self",), own, self.own(rid), mask, stats, per_link=False, limit=self.self_horizon, budget=budget)
        k = min((i for i, x in enumerate(sp) if x is not None), key=lambda i: (sp[i].distance, not sp[i].exact), default=None)
        if k is None:
            return None
        s = sp[k]
        if not s.exact:
            # every own pair's true minimum is at most the smallest upper bound found for any of them
            up = min(x.distance + x.gap for x in sp if x is not None)
            s = PairResult(s.distance, s.other, s.point, s.other_point, False, max(up - s.distance, 0.0))
        return own[k].link, s

    def _self_mask(self, rid: str, own: list[Body]) -> np.ndarray | None:
        """own x (all of the robot's bodies): True where the pair is checked for self-collision, each pair once
        (with its first link among ``own``), or None when nothing is."""
        m = self.models[rid]
        pairs = m.self_pairs
        if not pairs:
            return None
        names = list(m.links)
        col = {ln: j for j, ln in enumerate(names)}
        mask = np.zeros((len(own), len(names)), dtype=bool)
        row = {a.link: i for i, a in enumerate(own)}
        for a, b in pairs:
            if a in row:
                mask[row[a], col[b]] = True
            elif b in row:
                mask[row[b], col[a]] = True
        return mask if mask.any() else None

    def _search(self, ckey, own: list[Body], others: list[Body], mask, stats: dict, per_link: bool,
                limit: float = math.inf, budget: Budget | None = None) -> list:
        """Per body of ``own``, its closest pair among ``others`` (where ``mask`` allows): a PairResult each when
        ``per_link``, else only what is closer than ``limit`` and beats the best found so far (None elsewhere).
        With a ``budget`` that runs out, a body not settled gets a lower bound marked inexact (see query)."""
        mem = self._memory.get(ckey)
        okey = tuple(b.slot for b in others)
        if mem is not None and mem[3] == okey:
            mv = self._motion(mem[0], mem[1])
            move = mv.tolist()  # per slot, for the pair-by-pair lookups
            da, db = mv[[a.slot for a in own]], mv[list(okey)]
            init = mem[2] - da[:, None] - db[None, :]
            if max(da.max(), db.max()) > MOTION_REFRESH:
                np.maximum(init, self._bounds0(own, others), out=init)
            memory = mem[4]
        else:
            move, memory = None, ({}, {}, {}, {}, {})
            init = self._bounds0(own, others)
        if mask is not None:
            init[~mask] = math.inf  # pairs that are not checked never come up
        rows = init.tolist()
        learned: tuple = ({}, {}, {}, {}, {})
        inside = self._containment(own, others, mask, memory[3], learned[3], move, stats, budget)
        out: list = [None] * len(own)
        best = limit
        # With a budget, the bodies nearest to something (by their smallest bound) get the time first.
        order = range(len(own)) if budget is None else sorted(range(len(own)), key=lambda i: (min(rows[i]), i))
        for i in order:
            a = own[i]
            hit = inside.get(i)
            if hit is not None:
                r = hit
                if not r.exact:  # containment not decided in time: 0 is the only safe bound
                    stats["inexact"] += 1
            else:
                r = self._link_min(a, others, rows[i], stats, memory, move, learned, math.inf if per_link else best, budget)
            if r is not None and r.distance < best:
                best = r.distance
            out[i] = r
        if budget is not None and budget.spent and move is not None:
            _carry_over(memory, learned, move)
        # rows now hold every pair's best proven bound of this query
        self._memory[ckey] = (self._Rs.copy(), self._ts.copy(), np.array(rows), okey, learned)
        return out

    def _containment(self, own: list[Body], others: list[Body], mask, carried: dict, outside: dict, move, stats: dict,
                     budget: Budget | None = None) -> dict:
        """Own bodies inside a solid other body, or holding one inside them: {row: contact PairResult}.

        With a ``budget`` that runs out, a pair left untested cannot be ruled out: its row gets distance 0
        marked inexact.

        A point of A inside solid B means A and B share a point, whether their surfaces cross or A lies
        wholly inside B; so one vertex (the anchor) per body and direction decides it. An anchor outside
        B's bounding sphere (all pairs at once, from the pose arrays) or B's hull is outside B; how far
        outside its hull is a lower bound that, less the motion since, spares the test while it stays
        positive (``carried`` from the last query, ``outside`` collects this query's).
        """
        ia = [self._index[b.name] for b in own]
        ib = [self._index[b.name] for b in others]
        src = self._anchor_of
        anchors = np.einsum("kij,kj->ki", self._Rs[src], self._anchor) + self._ts[src]
        centres = np.einsum("kij,kj->ki", self._Rs, self._centre) + self._ts
        # [i, j]: own body i's nearest anchor to other centre j, less j's radius; d2 the other way round
        d1 = self._anchor_gaps(anchors, ia, centres[ib], self._radius[ib])
        d2 = self._anchor_gaps(anchors, ib, centres[ia], self._radius[ia]).T
        near = ((d1 <= 1e-9) & self._solid[ib][None, :]) | ((d2 <= 1e-9) & self._solid[ia][:, None])
        if mask is not None:
            near &= mask
        hits: dict = {}
        for i, j in zip(*np.nonzero(near)):
            if i in hits:
                continue
            a, b = own[i], others[j]
            for x, y, d in ((a, b, d1[i, j]), (b, a, d2[i, j])):
                if not y.solid or d > 1e-9:
                    continue
                key = (x.slot, y.slot)
                if move is not None:
                    c = carried.get(key)
                    if c is not None:
                        c -= move[x.slot] + move[y.slot]
                        if c > 0.0:
                            outside[key] = c
                            continue
                if budget is not None and budget.out():
                    if i not in hits:
                        hits[i] = _unsettled(0.0, a, b)
                    break
                gap, p = math.inf, None
                for p in anchors[self._anchor_rows[self._index[x.name]]]:
                    gap = min(gap, self._outside(p, y))
                    if gap <= 0.0:
                        break
                if gap > 0.0:
                    outside[key] = gap
                    continue
                stats["inside"] += 1
                pt = tuple(map(float, p))
                hits[i] = PairResult(0.0, b.name, pt, pt)
                break
        return hits

    def _anchor_gaps(self, anchors: np.ndarray, bodies: list[int], centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """[k, j]: over the anchors of body ``bodies[k]``, the least |anchor - centres[j]| - radii[j]."""
        rows = [self._anchor_rows[k] for k in bodies]
        sel = np.concatenate(rows)
        D = np.sqrt(((anchors[sel][:, None, :] - centres[None, :, :]) ** 2).sum(axis=2)) - radii[None, :]
        starts = np.concatenate(([0], np.cumsum([len(r) for r in rows])[:-1]))
        return np.minimum.reduceat(D, starts, axis=0)

    @staticmethod
    def _outside(p: np.ndarray, b: Body) -> float:
        """A positive lower bound of the distance from cell-frame point ``p`` to solid ``b`` when ``p`` is outside it,
        else 0.0 (inside, or on its surface)."""
        q = b._R.T @ (p - b._t)
        gap = float((b.hull_n @ q - b.hull_d).max())  # each face plane's excess is a lower bound of the distance
        if gap > 1e-9:
            return gap
        if b.convex or _winding(b.mesh, q) > 0.5:
            return 0.0
        return 1e-12  # in a hollow of the hull, outside the solid: no cheap bound, asked again next query

    def forget(self) -> None:
        """Drop what past queries learned (bounds, splits, answers): the next query starts cold, with the same results."""
        self._memory.clear()
        self._answers.clear()

    def _motion(self, R0: np.ndarray, t0: np.ndarray) -> np.ndarray:
        """By slot: how far any point of a body or part can have moved since the whole bodies had poses (R0, t0).

        A point x of a part within its local sphere (c, r) moves by |dR x + dt| <= |dR|_2 r + |dR c + dt|.
        For rotations |R1 - R0|_2 = |R1 - R0|_F / sqrt(2); the Frobenius norm itself caps it, and a margin
        covers rounding and the slight non-orthogonality of computed rotations.
        """
        dR = self._Rs - R0
        dt = self._ts - t0
        F = np.sqrt(np.einsum("kij,kij->k", dR, dR))
        s = np.minimum(F, F * _INV_SQRT2 + 1e-9)
        src = self._part_src
        v = np.einsum("kij,kj->ki", dR[src], self._part_c)
        v += dt[src]
        d = s[src] * self._part_r + np.sqrt(np.einsum("ki,ki->k", v, v))
        return d * (1.0 + 1e-9) + 1e-12

    def _bounds0(self, own: list[Body], others: list[Body]) -> np.ndarray:
        """Lower bound for every (own, other) pair of whole bodies, the closest pair of their covering spheres,
        from the scene's pose arrays in one pass."""
        key = (tuple(b.name for b in own), tuple(b.name for b in others))
        g = self._geo.get(key)
        if g is None:
            ia = np.array([self._index[b.name] for b in own])
            ib = np.array([self._index[b.name] for b in others])
            # sphere-major order (row k * n + i: sphere k of body i) so both minima reduce over
            # contiguous blocks, which numpy does far faster than over a short trailing axis
            ra = self._sph_r[ia].T.ravel()
            rb = self._sph_r[ib].T.ravel()
            g = self._geo[key] = (ia, ib, ra[:, None] + rb[None, :])
        ia, ib, rr = g
        no, nt = len(ia), len(ib)
        W = self._sph_c @ self._Rs.transpose(0, 2, 1)
        W += self._ts[:, None, :]
        ca = W[ia].transpose(1, 0, 2).reshape(-1, 3)
        cb = W[ib].transpose(1, 0, 2).reshape(-1, 3)
        na = np.einsum("ij,ij->i", ca, ca)
        nb = np.einsum("ij,ij->i", cb, cb)
        # |a-b|^2 = |a|^2 + |b|^2 - 2 a.b is off by at most ~8 eps (|a|^2 + |b|^2): subtract 4e-15 (|a|^2 + |b|^2)
        # before the root so the bound stays below the true centre distance.
        d2 = np.add.outer(na * (1.0 - 4e-15), nb * (1.0 - 4e-15))
        d2 -= (2.0 * ca) @ cb.T
        np.maximum(d2, 0.0, out=d2)
        np.sqrt(d2, out=d2)
        d2 -= rr
        m = d2.reshape(SPHERES, no, SPHERES * nt).min(axis=0).reshape(no, SPHERES, nt).min(axis=1)
        return np.maximum(m, 0.0, out=m)

    def _link_min(self, link: Body, others: list[Body], row: list, stats: dict, memory: tuple, move, learned: tuple,
                  limit: float = math.inf, budget: Budget | None = None) -> PairResult | None:
        """``link``'s closest pair among ``others`` (see _link_search), or with the budget already spent its smallest
        whole-pair bound; then every whole pair's bound in ``row`` rises to what was found (each pair of the link is at
        least its minimum, or its proven bound, or with nothing found the limit), so the next query starts from this
        one's answer less the motion since."""
        r = _SEARCH
        if budget is not None and budget.spent:  # known spent (no look at the clock: the search looks first thing)
            r = self._link_bound(link, others, row, stats, memory, move, learned, limit)
        if r is _SEARCH:
            r = self._link_search(link, others, row, stats, memory, move, learned, limit, budget)
        floor = r.distance if r is not None else limit
        if 0.0 < floor < math.inf:
            floor -= 1e-12 * (1.0 + floor)
            for j, x in enumerate(row):
                if x < floor:
                    row[j] = floor
        return r

    def _link_bound(self, link: Body, others: list[Body], row: list, stats: dict, memory: tuple, move, learned: tuple,
                    limit: float):
        """No time left: the link's smallest whole-pair bound (carried from the last query, less the motion since),
        inexact, its points the two bodies' frame origins; _SEARCH when that pair has a planned split (the search
        takes those for free, to the parts' tighter bounds)."""
        j = min(range(len(row)), key=row.__getitem__)
        bound = row[j]
        if bound >= limit:
            return None
        o = others[j]
        plan = memory[1].get((link.slot, o.slot))
        if plan is not None and plan[2] < PLAN_AGE:
            return _SEARCH
        stats["inexact"] += 1
        prev = memory[4].get(link.slot)
        if prev is not None and move is not None:
            up, uo = prev[0] + move[link.slot] + move[prev[1]], prev[1]
        else:
            up, uo = _upper(link, o), o.slot
        learned[4][link.slot] = (up, uo)
        bound = max(bound, 0.0)
        return PairResult(bound, o.name, tuple(link._t.tolist()), tuple(o._t.tolist()), False, max(up - bound, 0.0))

    def _link_search(self, link: Body, others: list[Body], row: list, stats: dict, memory: tuple, move, learned: tuple,
                     limit: float = math.inf, budget: Budget | None = None) -> PairResult | None:
        # Best-first over bounds that only grow: 0 sphere, 1 hull support gap, then either a
        # certified hull value, a split into parts, or (leaves) the exact BVH distance. A pair
        # is refined only while its bound is the smallest left, so the work stops once the
        # best exact value is no worse than every remaining bound.
        # From the last query (``memory``, None on the first): each pair's proven lower bound,
        # less how far each side can have moved since (``move``), is a lower bound now too; and
        # a pair whose hulls could not be certified then is split again without asking its hulls
        # (for at most PLAN_AGE queries in a row). ``learned`` collects this query's.
        # A link that touched something last query (two parts whose triangles met) asks those two
        # parts first: still touching, 0 is its minimum and nothing else needs looking at.
        # Only pairs closer than ``limit`` are sought: None when there is none (pairs at inf never come up).
        # A ``budget`` that runs out stops the search before its next step: the smallest bound still open
        # is then the link's proven lower bound (every open pair's is at least it), reported inexact.
        carried, plans, touched_before = memory[:3]
        bounds, splits, touched = learned[:3]
        uppers = learned[4]  # link slot -> (upper bound of its minimum, the other body's slot): for the gap of a bound
        push, pop = heapq.heappush, heapq.heappop
        best = limit
        found = None
        hint = touched_before.get(link.slot)
        out = budget.out if budget is not None else _never
        if hint is not None and any(o is hint[1].src for o in others) and not out():
            # only a collision query: parts no longer touching go through the search below
            pt = touching(hint[0], hint[1])
            if pt is not None:
                stats["touching"] += 1
                touched[link.slot] = hint
                uppers[link.slot] = (0.0, hint[1].src.slot)
                pt = tuple(map(float, pt))
                return PairResult(0.0, hint[1].name, pt, pt)

        def add(x: Body, y: Body, bound: float) -> None:
            nonlocal tick
            key = (x.slot, y.slot)
            if move is not None:
                c = carried.get(key)
                if c is not None:
                    c -= move[x.slot] + move[y.slot]
                    if c > bound:
                        bound = c
            bounds[key] = bound
            push(heap, (bound, 0, tick, x, y, None))
            tick += 1

        def split(a: Body, b: Body, bound: float, sa: bool, sb: bool, age: int) -> None:
            stats["split"] += 1
            splits[(a.slot, b.slot)] = (sa, sb, age)
            for x in a.children if sa else (a,):
                for y in b.children if sb else (b,):
                    add(x, y, bound)

        # whole pairs: their bounds (carried over or spheres) come in ``row``, which collects this query's
        heap = [(x, 0, j, link, others[j], None) for j, x in enumerate(row)]
        tick = whole = len(heap)
        heapq.heapify(heap)
        while heap:
            if out():
                # Splits planned by earlier queries cost no geometry: take them, so the bound reported is the parts'
                # carried bounds rather than their whole pair's looser one (bounded by the size of the part trees).
                while heap and heap[0][1] == 0 and heap[0][0] < best:
                    bound, _, _, a, b, _ = heap[0]
                    plan = plans.get((a.slot, b.slot))
                    if plan is None or plan[2] >= PLAN_AGE:
                        break
                    pop(heap)
                    split(a, b, bound, plan[0], plan[1], plan[2] + 1)
                bound, level, _, a, b, hull = heap[0] if heap else (math.inf, 0, 0, None, None, None)
                if bound < best:
                    stats["inexact"] += 1
                    if found is not None:
                        up, uo = found[0], found[2].src.slot
                    else:
                        # the last query's upper bound plus how far both bodies can have moved, or one vertex each
                        up, uo = _upper(link, b), b.src.slot
                        prev = memory[4].get(link.slot)
                        if prev is not None and move is not None and prev[0] + move[link.slot] + move[prev[1]] < up:
                            up, uo = prev[0] + move[link.slot] + move[prev[1]], prev[1]
                    uppers[link.slot] = (up, uo)
                    return _unsettled(bound, a, b, up, hull)
                break
            bound, level, _, a, b, hull = pop(heap)
            if bound >= best:
                break
            if level == 0:
                plan = plans.get((a.slot, b.slot))
                if plan is not None and plan[2] < PLAN_AGE:
                    split(a, b, bound, plan[0], plan[1], plan[2] + 1)
                    continue
                lb, hull = self._hull_bound(a, b, stats)
                if lb < bound:
                    lb = bound
                if _ < whole:
                    row[_] = lb  # a whole pair: its tick is its column
                else:
                    bounds[(a.slot, b.slot)] = lb
                if lb < best:
                    push(heap, (lb, 1, tick, a, b, hull))
                    tick += 1
                continue
            if level == 2:
                got = self._cached_exact(a, b, stats)
                if got is None:
                    if budget is not None and budget.bvh_ns and not budget.room(budget.bvh_ns):
                        push(heap, (bound, level, tick, a, b, hull))  # no time for it: the bound stays open
                        tick += 1
                        continue
                    got = self._exact_cached(a, b, stats)
                d, p, q = got
                # the exact value is the pair's best lower bound (less rounding): carried into the next query,
                # less the motion since, it keeps a near pair's bound tight when a budget stops the search early
                lo = d - 1e-12 * (1.0 + d)
                if a is link and b.src is b:
                    j = others.index(b)
                    if lo > row[j]:
                        row[j] = lo
                elif lo > bounds.get((a.slot, b.slot), 0.0):
                    bounds[(a.slot, b.slot)] = lo
                if d < best:
                    best, found = d, (d, a, b, p, q)
                    if d == 0.0:
                        break  # contact: nothing can be closer
                continue
            pa, pb = a.children, b.children
            if hull is None:
                # Overlapping hulls: in contact or near. A collision query settles contact (and costs
                # little when there is none); apart, the parts' hulls usually separate and certify
                # for less than one BVH distance query of the whole pair.
                if pa is None and pb is None:
                    push(heap, (bound, 2, tick, a, b, None))
                    tick += 1
                    continue
                pt = touching(a, b)
                if pt is not None:
                    stats["exact"] += 1
                    best, found = 0.0, (0.0, a, b, pt, pt.copy())
                    break
                split(a, b, bound, pa is not None, pb is not None, 0)
                continue
            norm, p, q = hull
            # Certify: both witnesses on their surfaces and the gap closed (see the module docstring).
            ea = 0.0 if a.convex else a.surface_distance(p)
            eb = 0.0 if b.convex else b.surface_distance(q)
            if ea <= SURFACE_TOL and eb <= SURFACE_TOL and norm + ea + eb - bound <= CERT_TOL:
                stats["certified"] += 1
                if norm < best:
                    best, found = norm, (norm, a, b, p, q)
                continue
            # Split the side(s) whose witness is off the surface; an on-surface side's hull is
            # already right where it matters. d(A, B) = min over child pairs, each >= d(A, B) >= bound.
            sa = pa is not None and (ea > SURFACE_TOL or pb is None or eb <= SURFACE_TOL)
            sb = pb is not None and (eb > SURFACE_TOL or pa is None or ea <= SURFACE_TOL)
            if not (sa or sb):
                push(heap, (bound, 2, tick, a, b, None))
                tick += 1
                continue
            split(a, b, bound, sa, sb, 0)
        if found is None:
            return None
        d, a, b, p, q = found
        if d == 0.0:
            touched[link.slot] = (a, b)  # the next query asks these two parts first
        uppers[link.slot] = (d, b.src.slot)
        return PairResult(d, b.name, tuple(map(float, p)), tuple(map(float, q)))

    def _cached_exact(self, a: Body, b: Body, stats: dict):
        """The BVH distance of the pair when _exact_cached has it for this relative pose, else None."""
        A, B = a.src, b.src
        hit = self._cache.get((id(a), id(b)))
        if hit is None:
            return None
        rel = np.concatenate(((A._R.T @ B._R).ravel(), A._R.T @ (B._t - A._t)))
        if not np.array_equal(hit[0], rel):
            return None
        stats["cached"] += 1
        _, d, pa, qa = hit
        return d, A._R @ pa + A._t, A._R @ qa + A._t

    def _exact_cached(self, a: Body, b: Body, stats: dict):
        """BVH distance, reused while the pair's relative pose is bit-identical (e.g. a base link and a fixed obstacle)."""
        A, B = a.src, b.src
        rel = np.concatenate(((A._R.T @ B._R).ravel(), A._R.T @ (B._t - A._t)))
        key = (id(a), id(b))
        hit = self._cache.get(key)
        if hit is not None and np.array_equal(hit[0], rel):
            stats["cached"] += 1
            _, d, pa, qa = hit
            return d, A._R @ pa + A._t, A._R @ qa + A._t
        stats["exact"] += 1
        d, p, q = exact_pair(a, b)
        self._cache[key] = (rel, d, A._R.T @ (p - A._t), A._R.T @ (q - A._t))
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
        p, q = res.nearest_points
        gap = q - p
        norm = math.sqrt(gap @ gap)
        if not norm > 0.0 or not math.isfinite(norm):
            return 0.0, None
        n = gap / norm
        # Support functions over hull vertices bound the mesh distance from below for any n,
        # so GJK's own tolerance only loosens the bound, never makes it unsafe.
        lb = float((b.world_hull() @ n).min()) - float((a.world_hull() @ n).max())
        lb = lb - 1e-12 * (1.0 + abs(lb))
        if lb < 0.0:
            lb = 0.0
        return lb, (norm, p, q)

    def exhaustive(self, rid: str, links=None) -> QueryResult:
        """Reference answer: python-fcl BVH distance over every pair of whole meshes, no pruning; a body with a
        vertex inside a solid one touches it (winding number, no hull shortcut); self pairs likewise."""
        own, others = self.own(rid, links), self.others(rid)
        per_link = {a.link: reference_min(a, others) for a in own}
        bl = min(per_link, key=lambda ln: per_link[ln].distance)
        r = per_link[bl]
        res = QueryResult(r.distance, bl, r.other, r.point, r.other_point, per_link, {"pairs": len(own) * len(others)})
        names = {a.link for a in own}
        best = None
        for x, y in self.models[rid].self_pairs if self.models[rid].spec.self_check else ():
            if x not in names and y not in names:
                continue
            first, second = (x, y) if x in names else (y, x)
            pr = reference_min(self.whole[f"{rid}:{first}"], [self.whole[f"{rid}:{second}"]])
            if best is None or pr.distance < best[1].distance:
                best = (first, pr)
        res.self_pair = best
        return res


def _carry_over(memory: tuple, learned: tuple, move: list) -> None:
    """A query cut short keeps what the one before proved and it did not get to: every pair bound (and outside
    bound of a containment test) less the motion since, every split plan and touching pair, where it learned none
    of its own; so work done in a cycle is never lost, and cut queries converge over the next cycles."""
    for old, new in ((memory[0], learned[0]), (memory[3], learned[3])):
        for key, c in old.items():
            if key not in new:
                c -= move[key[0]] + move[key[1]]
                if c > 0.0:
                    new[key] = c
    for old, new in ((memory[1], learned[1]), (memory[2], learned[2])):
        for key, v in old.items():
            new.setdefault(key, v)
    for key, (u, o) in memory[4].items():  # upper bounds grow by the motion
        if key not in learned[4]:
            learned[4][key] = (u + move[key] + move[o], o)


_SEARCH = object()  # _link_bound: "search instead"
_TEMPLATES: dict[bytes, Body] = {}  # mesh content -> the first body built from it (see Scene._add)


def _mesh_key(mesh: trimesh.Trimesh) -> bytes:
    import hashlib

    h = hashlib.blake2b(digest_size=20)
    v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    f = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    for a in (np.array(v.shape), v, np.array(f.shape), f):
        h.update(a.tobytes())
    return h.digest()


def _never() -> bool:
    return False


def _upper(link: Body, other: Body) -> float:
    """An upper bound of the distance between two whole bodies: between one vertex of each (their first anchors)."""
    a, b = link.src, other.src
    d = (a._R @ a.anchor[0] + a._t) - (b._R @ b.anchor[0] + b._t)
    return float(math.sqrt(d @ d))


def _unsettled(bound: float, a: Body, b: Body, upper: float | None = None, hull=None) -> PairResult:
    """A pair (a part of a link, a part of another body) left open when the budget ran out, at its lower bound.

    Its points are the hull witness points when the pair's hulls were asked, else the two parts'
    centres: points fixed to each body, for their velocities, not a closest pair.
    """
    bound = max(float(bound), 0.0)  # a carried bound less the motion since can fall below 0; no distance does
    if upper is None:
        upper = _upper(a, b)
    if hull is not None:
        p, q = hull[1], hull[2]
    else:
        p, q = a.R @ a.center + a.t, b.R @ b.center + b.t
    return PairResult(bound, b.name, tuple(map(float, p)), tuple(map(float, q)), False, max(float(upper) - bound, 0.0))


def _settle(res: QueryResult, results) -> None:
    """A query's exact flag and gap from its per-link results (every link's true minimum is at most its upper bound)."""
    if all(r.exact for r in results):
        return
    res.exact = False
    res.gap = max(min(r.distance + r.gap for r in results) - res.distance, 0.0)


def reference_min(a: Body, others: list[Body]) -> PairResult:
    best = None
    for b in others:
        d, p, q = reference_pair(a, b)
        for x, y in ((a, b), (b, a)):
            if d > 0.0 and y.solid:
                for pw in x.anchor @ x._R.T + x._t:
                    if _winding(y.mesh, y._R.T @ (pw - y._t)) > 0.5:
                        d, p, q = 0.0, pw, pw
                        break
        if best is None or d < best.distance:
            best = PairResult(d, b.name, tuple(map(float, p)), tuple(map(float, q)))
    return best
