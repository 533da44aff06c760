"""A body's geometry for the distance engine: its mesh as a tree of parts, each with a BVH, a convex hull and
covering spheres, and the exact queries between two of them (python-fcl).

Each mesh is held as a tree of parts: every node's children partition its triangles (the
connected components of a tool built from primitives, spatial clusters of a large link
mesh, and deeper 2-way clusters of parts whose hull strays from their surface). The
distance to a mesh is the minimum over its triangles, so the minimum over the children of
any node is the same number, while the children's hulls are tighter and more often
certifiable (see services.common.pairsearch).
"""

from __future__ import annotations

import math

import fcl
import numpy as np
import trimesh

_EYE3 = np.eye(3)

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


def sphere_cover(mesh: trimesh.Trimesh, center: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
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


def winding(mesh: trimesh.Trimesh, q: np.ndarray) -> float:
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
        # A closed mesh bounds a solid: a body inside it touches it (see Scene._containment). Hull face planes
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
        self.sph_c, self.sph_r = sphere_cover(mesh, self.center, self.radius)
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


def hull_bound(a: Body, b: Body):
    """(proven lower bound, hull witness (norm, p, q) or None when the hulls overlap) from the two convex hulls."""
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


def _contact_point(a: Body, b: Body, c) -> np.ndarray:
    """A point on both surfaces where they meet: on an edge of one colliding triangle where it pierces the other."""
    ta = a.R @ a.mesh.vertices[a.mesh.faces[c.b1]].T
    tb = b.R @ b.mesh.vertices[b.mesh.faces[c.b2]].T
    pt = triangles_meet((ta.T + a.t), (tb.T + b.t))
    return np.asarray(c.pos, dtype=float) if pt is None else pt


def triangles_meet(t1: np.ndarray, t2: np.ndarray) -> np.ndarray | None:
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


_TEMPLATES: dict[bytes, Body] = {}  # mesh content -> the first body built from it in this process


def shared_body(name: str, robot: str | None, link: str, mesh: trimesh.Trimesh) -> Body:
    """A whole body with its tree of parts for ``mesh``. Building the parts, hulls and spheres takes most of a
    scene's start-up; a mesh seen before in this process (another robot of the same model, another scene of the
    same cell) is cloned from the first body built from it."""
    key = _mesh_key(mesh)
    template = _TEMPLATES.get(key)
    if template is None:
        template = Body(name, robot, link, mesh)
        template.build_tree()
        _TEMPLATES[key] = template
    return template.clone(name, robot, link)


def _mesh_key(mesh: trimesh.Trimesh) -> bytes:
    import hashlib

    h = hashlib.blake2b(digest_size=20)
    v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    f = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    for a in (np.array(v.shape), v, np.array(f.shape), f):
        h.update(a.tobytes())
    return h.digest()
