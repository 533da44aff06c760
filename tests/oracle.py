"""An independent geometry oracle for cells: exact per-link minimum distances, sharing no code with ``services``.

It reads the cell YAML itself, poses robots with yourdfpy's own forward kinematics, keeps every URDF
element in its own ``origin`` frame and measures every pair of elements (no pruning, nothing cached
between calls):

- mesh-mesh: python-fcl BVH distance (a surface distance), then containment: a closed (watertight)
  mesh is solid, so a piece of one body inside a closed component of the other is distance 0
  (generalized winding number, one vertex per connected piece: with the surfaces apart, a piece is
  wholly inside or wholly outside);
- boxes: their 12 exact triangles (BVH distance) and a closed-form solid test: python-fcl's fcl.Box
  (GJK) overstated a Kinova hand-to-box distance by 3.5e-7 m (a 3.5 x 0.6 mm triangle) and a thin
  prism's by 2e-8 m, where the triangle-triangle distance is exact;
- cylinders: python-fcl's fcl.Cylinder (solid); a box, cylinder or piece of mesh wholly inside a
  solid is 0 (one point per piece: box and cylinder centres, a mesh's vertex per connected piece);
- spheres: exact (centre to the other solid, minus r; python-fcl's Sphere is never used);
- cylinders: python-fcl's GJK overstates cylinder distances by up to ~0.2 mm and can understate them
  by ~1e-8 m, so a cylinder pair that may hold a link's minimum is refined by alternating exact
  projections from fcl's witness points: the value is |p - q| for a point on each solid, a proven
  upper bound within ~1e-8 m of the truth. ``lower=True`` instead measures each cylinder as a
  circumscribed prism (a proven lower bound within r (1/cos(pi/N) - 1)), which the judge uses.

python-fcl 0.7 answers the same to the last bit with GST_LIBCCD and GST_INDEP (measured on box,
cylinder and mesh pairs): the solver type makes no difference, so the default request is used.
"""

from __future__ import annotations

import math
import site
import sysconfig
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import fcl
import numpy as np
import trimesh
import yaml
import yourdfpy
from scipy.spatial.transform import Rotation

ERD = "example-robot-data"
TOOL = "tool"
REFINE_MARGIN = 1e-3  # m: cylinder pairs within this of a link's best fcl value are refined (fcl's error < 0.2 mm)
PRISM_SECTIONS = 1024  # sides of the circumscribed prism of a cylinder for lower bounds
_REQ = fcl.DistanceRequest()
_REQ_PTS = fcl.DistanceRequest(enable_nearest_points=True)


# ---------------------------------------------------------------- files and poses


@lru_cache(maxsize=1)
def erd_root() -> Path:
    """The share folder of the installed example-robot-data (under site-packages/cmeel.prefix)."""
    paths = sysconfig.get_paths()
    for c in (paths.get("purelib"), paths.get("platlib"), *site.getsitepackages()):
        if c:
            p = Path(c) / "cmeel.prefix" / "share" / ERD
            if p.is_dir():
                return p
    raise FileNotFoundError("example-robot-data is not installed under site-packages/cmeel.prefix")


def resolve(uri: str, base_dir: Path) -> str:
    """``package://example-robot-data/...`` to a file; other relative paths against ``base_dir``."""
    if uri.startswith("package://"):
        pkg, _, rest = uri[len("package://"):].partition("/")
        if pkg != ERD:
            raise FileNotFoundError(f"unknown package {pkg!r} in {uri!r}")
        return str(erd_root() / rest)
    p = Path(uri)
    return str(p if p.is_absolute() else Path(base_dir) / p)


def pose(d: dict | None) -> np.ndarray:
    """4x4 from ``{xyz, rpy}`` (URDF: R = Rz(yaw) Ry(pitch) Rx(roll)) or ``{xyz, quat: [x, y, z, w]}``."""
    d = d or {}
    T = np.eye(4)
    if "quat" in d:
        T[:3, :3] = Rotation.from_quat([float(x) for x in d["quat"]]).as_matrix()
    else:
        T[:3, :3] = Rotation.from_euler("xyz", [float(x) for x in d.get("rpy", (0, 0, 0))]).as_matrix()
    T[:3, 3] = [float(x) for x in d.get("xyz", (0, 0, 0))]
    return T


def load_urdf(path: str) -> yourdfpy.URDF:
    base = Path(path).parent

    def handler(fname: str) -> str:
        return resolve(fname, base)

    return yourdfpy.URDF.load(
        path, filename_handler=handler, build_scene_graph=True, load_meshes=False,
        build_collision_scene_graph=True, load_collision_meshes=False,
    )  # fmt: skip


def _mesh_file(path: str, scale: tuple | None) -> trimesh.Trimesh:
    st = Path(path).stat()
    return _mesh_loaded(str(Path(path).resolve()), st.st_mtime_ns, st.st_size, scale)


@lru_cache(maxsize=128)
def _mesh_loaded(path: str, mtime_ns: int, size: int, scale: tuple | None) -> trimesh.Trimesh:
    """A mesh file as loaded (once per file version: the file's time and size are part of the key)."""
    m = trimesh.load(path, force="mesh")
    if scale is not None:
        m.apply_scale(np.asarray(scale, dtype=float) if len(scale) > 1 else float(scale[0]))
    return m


def _bvh(m: trimesh.Trimesh) -> fcl.BVHModel:
    b = fcl.BVHModel()
    b.beginModel(len(m.vertices), len(m.faces))
    b.addSubModel(np.ascontiguousarray(m.vertices, dtype=float), np.ascontiguousarray(m.faces, dtype=np.int32))
    b.endModel()
    return b


# ---------------------------------------------------------------- exact point geometry


def winding(tris: np.ndarray, p: np.ndarray) -> float:
    """Generalized winding number of a closed triangle set (F, 3, 3) about p: +-1 inside, 0 outside."""
    a = tris - p
    la = np.linalg.norm(a, axis=2)
    A, B, C = a[:, 0], a[:, 1], a[:, 2]
    det = np.einsum("ij,ij->i", A, np.cross(B, C))
    div = (la[:, 0] * la[:, 1] * la[:, 2] + np.einsum("ij,ij->i", A, B) * la[:, 2]
           + np.einsum("ij,ij->i", B, C) * la[:, 0] + np.einsum("ij,ij->i", C, A) * la[:, 1])  # fmt: skip
    return float(np.arctan2(det, div).sum() / (2 * math.pi))


def box_closest(e: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Closest point of the solid box of full extents e (centred) to x, local frame."""
    h = np.asarray(e, dtype=float) / 2
    return np.minimum(np.maximum(x, -h), h)


def cylinder_closest(r: float, length: float, x: np.ndarray) -> np.ndarray:
    """Closest point of the solid cylinder (radius r, along z, centred) to x, local frame."""
    y = np.array(x, dtype=float)
    rho = math.hypot(y[0], y[1])
    if rho > r:
        y[:2] *= r / rho
    y[2] = min(max(y[2], -length / 2), length / 2)
    return y


def cylinder_point_distance(r: float, length: float, x: np.ndarray) -> float:
    """Distance from x to the solid cylinder, closed form (0 inside)."""
    dr = math.hypot(x[0], x[1]) - r
    dz = abs(x[2]) - length / 2
    if dr <= 0 and dz <= 0:
        return 0.0
    return math.hypot(max(dr, 0.0), max(dz, 0.0))


# ---------------------------------------------------------------- elements and bodies


@dataclass(eq=False)
class Elem:
    """One geometry element of a body, in its own frame ``local`` within the body frame."""

    kind: str  # mesh | box | cylinder | sphere
    local: np.ndarray
    size: tuple = ()  # box extents, cylinder (r, length), sphere (r,)
    mesh: trimesh.Trimesh | None = None
    solid: bool = True
    comps: list = field(default_factory=list)  # closed components: (lo, hi, triangles) in the local frame
    seeds: np.ndarray | None = None  # one vertex per connected piece (local frame)
    obj: fcl.CollisionObject | None = None
    lower: "Elem | None" = None  # for lower bounds: a cylinder's circumscribed prism
    radius: float = 0.0  # max |x| over the element in the body frame
    T: np.ndarray = field(default_factory=lambda: np.eye(4))  # element to cell
    Tinv: np.ndarray = field(default_factory=lambda: np.eye(4))

    def place(self, body_T: np.ndarray) -> None:
        self.T = body_T @ self.local
        self.Tinv = np.linalg.inv(self.T)
        if self.obj is not None:
            self.obj.setTransform(fcl.Transform(self.T[:3, :3], self.T[:3, 3]))
        if self.lower is not None:
            self.lower.place(body_T)

    def to_local(self, p: np.ndarray) -> np.ndarray:
        return self.Tinv[:3, :3] @ p + self.Tinv[:3, 3]

    def to_world(self, x: np.ndarray) -> np.ndarray:
        return self.T[:3, :3] @ x + self.T[:3, 3]

    def contains(self, p: np.ndarray) -> bool:
        """Whether a cell-frame point lies in this element's solid (a non-closed mesh has none)."""
        return self.contains_any(np.asarray(p, dtype=float)[None, :])

    def contains_any(self, pts: np.ndarray) -> bool:
        """Whether any of the cell-frame points (N, 3) lies in this element's solid."""
        X = (pts - self.T[:3, 3]) @ self.T[:3, :3]
        if self.kind == "box":
            return bool(np.any(np.all(np.abs(X) <= np.asarray(self.size) / 2, axis=1)))
        if self.kind == "cylinder":
            rho = np.hypot(X[:, 0], X[:, 1])
            return bool(np.any((rho <= self.size[0]) & (np.abs(X[:, 2]) <= self.size[1] / 2)))
        if self.kind == "sphere":
            return bool(np.any(np.linalg.norm(X, axis=1) <= self.size[0]))
        if not self.solid:
            return False
        for lo, hi, tris in self.comps:
            for x in X[np.all((X >= lo) & (X <= hi), axis=1)]:
                if abs(winding(tris, x)) > 0.5:
                    return True
        return False

    def closest(self, p: np.ndarray, surface: bool = False) -> np.ndarray:
        """Closest cell-frame point of this element's solid (of its surface for a mesh with ``surface``)."""
        x = self.to_local(p)
        if self.kind == "box":
            y = box_closest(self.size, x)
        elif self.kind == "cylinder":
            y = cylinder_closest(self.size[0], self.size[1], x)
        elif self.kind == "sphere":
            n = float(np.linalg.norm(x))
            y = x if n <= self.size[0] else x * (self.size[0] / n)
        else:
            if not surface and self.solid and self.contains(p):
                return np.array(p, dtype=float)
            y = trimesh.proximity.closest_point(self.mesh, [x])[0][0]
        return self.to_world(y)

    def point_distance(self, p: np.ndarray) -> float:
        """Distance of a cell-frame point to this element's solid (0 inside)."""
        x = self.to_local(p)
        if self.kind == "box":
            return float(np.linalg.norm(x - box_closest(self.size, x)))
        if self.kind == "cylinder":
            return cylinder_point_distance(self.size[0], self.size[1], x)
        if self.kind == "sphere":
            return max(0.0, float(np.linalg.norm(x)) - self.size[0])
        if self.solid and self.contains(p):
            return 0.0
        return float(trimesh.proximity.closest_point(self.mesh, [x])[1][0])

    def pieces(self) -> np.ndarray:
        """Cell-frame points, one in each connected piece of this element."""
        return self.seeds @ self.T[:3, :3].T + self.T[:3, 3]


_ANALYSED: dict[int, tuple] = {}


def _analyse(m: trimesh.Trimesh) -> tuple:
    """(solid, closed components, one vertex per connected piece, BVH) of a mesh, once per mesh object."""
    hit = _ANALYSED.get(id(m))
    if hit is None or hit[0] is not m:
        solid = bool(m.is_watertight)
        label = trimesh.graph.connected_component_labels(m.face_adjacency, node_count=len(m.faces))
        first = np.unique(label, return_index=True)[1]
        seeds = np.asarray(m.vertices, dtype=float)[m.faces[first, 0]]
        comps = []
        if solid:
            tris = np.asarray(m.triangles, dtype=float)
            for k in np.unique(label):
                t = tris[label == k]
                comps.append((t.reshape(-1, 3).min(axis=0), t.reshape(-1, 3).max(axis=0), t))
        hit = _ANALYSED[id(m)] = (m, solid, comps, seeds, _bvh(m))
    return hit[1:]


def _mesh_elem(m: trimesh.Trimesh, local: np.ndarray) -> Elem:
    solid, comps, seeds, bvh = _analyse(m)
    v = np.asarray(m.vertices, dtype=float) @ local[:3, :3].T + local[:3, 3]
    e = Elem("mesh", local, mesh=m, solid=solid, comps=comps, seeds=seeds, radius=float(np.linalg.norm(v, axis=1).max()))
    e.obj = fcl.CollisionObject(bvh, fcl.Transform())
    return e


@lru_cache(maxsize=64)
def _prism_mesh(r: float, length: float) -> trimesh.Trimesh:
    """The solid prism that circumscribes a cylinder: its flat sides touch the cylinder from outside."""
    return trimesh.creation.cylinder(radius=r / math.cos(math.pi / PRISM_SECTIONS), height=length, sections=PRISM_SECTIONS)


@lru_cache(maxsize=64)
def _box_mesh(size: tuple) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=size)


def prim_elem(kind: str, size, local: np.ndarray) -> Elem:
    size = tuple(float(s) for s in size)
    c = float(np.linalg.norm(local[:3, 3]))
    if kind == "box":
        e = Elem("box", local, size, obj=fcl.CollisionObject(_surface_bvh("box", size), fcl.Transform()))
        e.radius = c + float(np.linalg.norm(size)) / 2
    elif kind == "cylinder":
        e = Elem("cylinder", local, size, obj=fcl.CollisionObject(fcl.Cylinder(size[0], size[1]), fcl.Transform()))
        e.lower = _mesh_elem(_prism_mesh(size[0], size[1]), local)
        e.radius = c + math.hypot(size[0] / math.cos(math.pi / PRISM_SECTIONS), size[1] / 2)
    elif kind == "sphere":
        e = Elem("sphere", local, size)
        e.radius = c + size[0]
    else:
        raise ValueError(kind)
    e.seeds = np.zeros((1, 3))  # the centre
    return e


@lru_cache(maxsize=64)
def _surface_bvh(kind: str, size: tuple) -> fcl.BVHModel:
    if kind == "box":
        m = _box_mesh(size)
    elif kind == "cylinder":
        m = _prism_mesh(*size)
    else:
        m = trimesh.creation.icosphere(subdivisions=5, radius=size[0])
    return _bvh(m)


def _surface_obj(e: Elem) -> fcl.CollisionObject:
    """An fcl object of the element's surface at its pose (a mesh's own BVH)."""
    if e.kind == "mesh":
        return e.obj
    return fcl.CollisionObject(_surface_bvh(e.kind, e.size), fcl.Transform(e.T[:3, :3], e.T[:3, 3]))


@dataclass(eq=False)
class Body:
    name: str  # "<robot>:<link>", "<robot>:tool", "obstacle:<id>"
    robot: str | None
    link: str
    elems: list[Elem]
    T: np.ndarray = field(default_factory=lambda: np.eye(4))

    @property
    def radius(self) -> float:
        """Bound on |x| over every point of the body, in the body frame."""
        return max(e.radius for e in self.elems)

    @property
    def round(self) -> bool:
        return any(e.kind in ("cylinder", "sphere") for e in self.elems)

    def place(self, T: np.ndarray) -> None:
        self.T = np.array(T, dtype=float)
        for e in self.elems:
            e.place(self.T)

    def point_distance(self, p) -> float:
        p = np.asarray(p, dtype=float)
        return min(e.point_distance(p) for e in self.elems)


# ---------------------------------------------------------------- element pairs


def _contained(a: Elem, b: Elem) -> bool:
    """With the surfaces apart: a piece of one inside the other's solid (a box, a cylinder or a closed mesh)."""
    for x, y in ((a, b), (b, a)):
        if x.solid and x.contains_any(y.pieces()):
            return True
    return False


def _refine(a: Elem, b: Elem, p: np.ndarray, q: np.ndarray) -> float:
    """Alternating exact projections from fcl's witness points: |p - q| for a point of each solid, decreasing.
    (A mesh side projects onto its surface, a primitive onto its solid.)"""
    best = math.inf
    p = a.closest(np.asarray(p, dtype=float), surface=True)
    for _ in range(200):
        q = b.closest(p, surface=True)
        d = float(np.linalg.norm(p - q))
        if not d < best - 1e-15:
            best = min(best, d)
            break
        best = d
        if d == 0.0:
            break
        p = a.closest(q, surface=True)
    return best


@dataclass
class _PairValue:
    d: float
    refine: tuple | None = None  # (a, b, p, q): a cylinder pair whose value is fcl's, not yet refined


def elem_distance(a: Elem, b: Elem, lower: bool = False) -> _PairValue:
    """Distance of two solid elements at their current poses (see the module docstring)."""
    if lower:
        a, b = a.lower or a, b.lower or b
    if a.kind == "sphere" or b.kind == "sphere":
        if a.kind == "sphere" and b.kind == "sphere":
            gap = float(np.linalg.norm(a.T[:3, 3] - b.T[:3, 3])) - a.size[0] - b.size[0]
            return _PairValue(max(0.0, gap))
        s, o = (a, b) if a.kind == "sphere" else (b, a)
        return _PairValue(max(0.0, o.point_distance(s.T[:3, 3]) - s.size[0]))
    cyl = a.kind == "cylinder" or b.kind == "cylinder"
    if cyl:
        res = fcl.DistanceResult()
        d = fcl.distance(a.obj, b.obj, _REQ_PTS, res)
    else:
        d = fcl.distance(a.obj, b.obj, _REQ)
    if not d > 0.0:
        return _PairValue(0.0)
    if _contained(a, b):
        return _PairValue(0.0)
    if cyl:
        return _PairValue(d, (a, b, np.asarray(res.nearest_points[0]), np.asarray(res.nearest_points[1])))
    return _PairValue(d)


def body_pair(A: Body, B: Body, lower: bool = False) -> list[_PairValue]:
    return [elem_distance(a, b, lower) for a in A.elems for b in B.elems]


def _settle(values: list[_PairValue], bound: float) -> float:
    """Min over element pairs, refining the cylinder pairs within REFINE_MARGIN of ``bound``."""
    best = math.inf
    for v in values:
        if v.refine is not None and v.d <= bound + REFINE_MARGIN:
            v.d = _refine(*v.refine)
            v.refine = None
        best = min(best, v.d)
    return best


# ---------------------------------------------------------------- robots


class _Robot:
    def __init__(self, d: dict, base_dir: Path):
        self.id = str(d["id"])
        self.urdf_path = resolve(str(d["urdf"]), base_dir)
        self.urdf = load_urdf(self.urdf_path)
        self.base = pose(d.get("base"))
        self.geometry = d.get("geometry", "collision")
        self.joint_names = list(self.urdf.actuated_joint_names)
        self.program_q0 = [float(x) for x in d["program"]["waypoints"][0]["q"]]
        self.root = self.urdf.base_link
        self.parent: dict[str, tuple[str, str]] = {j.child: (j.parent, j.type) for j in self.urdf.robot.joints}
        urdf_dir = Path(self.urdf_path).parent
        self.elements: dict[str, list[Elem]] = {}
        for ln, link in self.urdf.link_map.items():
            els = link.collisions if self.geometry == "collision" else link.visuals
            out = []
            for el in els:
                local = np.eye(4) if el.origin is None else np.asarray(el.origin, dtype=float)
                g = el.geometry
                if g.mesh is not None:
                    sc = None if g.mesh.scale is None else tuple(np.atleast_1d(np.asarray(g.mesh.scale, dtype=float)).tolist())
                    m = _mesh_file(resolve(g.mesh.filename, urdf_dir), sc)
                    if len(m.faces):
                        out.append(_mesh_elem(m, local))
                elif g.box is not None:
                    out.append(prim_elem("box", g.box.size, local))
                elif g.cylinder is not None:
                    out.append(prim_elem("cylinder", (g.cylinder.radius, g.cylinder.length), local))
                elif g.sphere is not None:
                    out.append(prim_elem("sphere", (g.sphere.radius,), local))
            if out:
                self.elements[ln] = out
        self.tool = None
        if d.get("tool"):
            t = d["tool"]
            self.tool = (str(t["link"]), pose(t.get("pose")))
            self.elements[TOOL] = [_mesh_elem(_mesh_file(resolve(str(t["mesh"]), base_dir), None), np.eye(4))]
        sc = d.get("self_collision") or {}
        self.self_check = bool(sc.get("check", True))
        self.allowed = {frozenset(map(str, p)) for p in sc.get("allowed", []) or []}
        self.excluded = self._exclusions()

    def _up(self, link: str) -> str | None:
        """The parent of a body in the tree (the tool's is its flange link)."""
        if link == TOOL:
            return self.tool[0]
        p = self.parent.get(link)
        return p[0] if p else None

    def _rigid_root(self, link: str) -> str:
        """The top of the chain of fixed joints a body hangs on (the tool is fixed to its flange)."""
        cur = self.tool[0] if link == TOOL else link
        while cur in self.parent and self.parent[cur][1] == "fixed":
            cur = self.parent[cur][0]
        return cur

    def _exclusions(self) -> dict[frozenset, str]:
        out: dict[frozenset, str] = {}
        bodies = list(self.elements)
        for b in bodies:
            cur = self._up(b)
            while cur is not None and cur not in self.elements:
                cur = self._up(cur)
            if cur is not None:
                out[frozenset((b, cur))] = "adjacent"
        for i, a in enumerate(bodies):
            for b in bodies[i + 1:]:
                k = frozenset((a, b))
                if k not in out and self._rigid_root(a) == self._rigid_root(b):
                    out[k] = "rigid"
        for k in self.allowed:
            out.setdefault(k, "allowed")
        return out

    def self_pairs(self) -> list[tuple[str, str]]:
        """Unordered self pairs to check (before the engine's "always touching" ones are verified and dropped)."""
        if not self.self_check:
            return []
        bodies = list(self.elements)
        return [(a, b) for i, a in enumerate(bodies) for b in bodies[i + 1:] if frozenset((a, b)) not in self.excluded]

    def reach(self) -> dict[str, np.ndarray]:
        """Per body (link with geometry, tool): per joint of q, a bound on how far any point of the body moves per unit
        of that joint's motion, whatever the others: the lengths of the joint origins from the joint down to the
        body's frame plus the body's radius (1 for a prismatic joint). Then a joint-space step dq moves no point of
        the body further than sum |dq_i| reach_i (along the straight joint-space path between the two)."""
        index = {n: i for i, n in enumerate(self.joint_names)}
        by_child = {j.child: j for j in self.urdf.robot.joints}
        out = {}
        for ln, els in self.elements.items():
            radius = max(e.radius for e in els)
            cur = self.tool[0] if ln == TOOL else ln
            length = float(np.linalg.norm(self.tool[1][:3, 3])) if ln == TOOL else 0.0
            r = np.zeros(len(self.joint_names))
            while cur in by_child:
                j = by_child[cur]
                if j.type != "fixed":
                    name, mult = j.name, 1.0
                    if j.mimic is not None:
                        name, mult = j.mimic.joint, abs(float(j.mimic.multiplier if j.mimic.multiplier is not None else 1.0))
                    if name in index:
                        r[index[name]] += mult * (1.0 if j.type == "prismatic" else length + radius)
                if j.origin is not None:
                    length += float(np.linalg.norm(np.asarray(j.origin, dtype=float)[:3, 3]))
                cur = j.parent
            out[ln] = r
        return out

    def fk(self, q) -> dict[str, np.ndarray]:
        """body -> 4x4 in the cell frame: cell base @ yourdfpy's root-relative link transform (tool: @ tool pose)."""
        q = [float(x) for x in q]
        if len(q) != len(self.joint_names):
            raise ValueError(f"robot {self.id}: {len(self.joint_names)} joints, got {len(q)}")
        self.urdf.update_cfg(dict(zip(self.joint_names, q)))
        out = {}
        for ln in self.elements:
            if ln == TOOL:
                continue
            out[ln] = self.base @ self.urdf.get_transform(ln, self.root, collision_geometry=True)
        if self.tool:
            out[TOOL] = self.base @ self.urdf.get_transform(self.tool[0], self.root, collision_geometry=True) @ self.tool[1]
        return out


# ---------------------------------------------------------------- the oracle


class Oracle:
    """Per-link exact minima of a cell's robots, from the cell file alone.

    ``set_joints({robot: q})``, ``set_obstacle(id, T)``, then ``link_minima(robot)`` ->
    {link: (distance, other)} against every other robot's links and tool, every obstacle and (with
    ``include_self``) the robot's own checked self pairs. Bodies are named "<robot>:<link>",
    "<robot>:tool", "obstacle:<id>"; link_minima keys are the bare link names ("tool" for the tool).
    """

    def __init__(self, cell_path, include_self: bool = True):
        self.path = Path(cell_path).resolve()
        doc = yaml.safe_load(self.path.read_text(encoding="utf-8"))
        base_dir = self.path.parent
        self.include_self = include_self
        self.robots: dict[str, _Robot] = {}
        self.bodies: dict[str, Body] = {}
        for rd in doc["robots"]:
            r = _Robot(rd, base_dir)
            self.robots[r.id] = r
            for ln, els in r.elements.items():
                self.bodies[f"{r.id}:{ln}"] = Body(f"{r.id}:{ln}", r.id, ln, els)
        self.obstacle_ids = []
        for od in doc.get("obstacles") or []:
            oid, shape = str(od["id"]), od["shape"]
            if shape == "mesh":
                size = od.get("size") or [1.0]
                m = _mesh_file(resolve(str(od["mesh"]), base_dir), (float(size[0]),) if float(size[0]) != 1.0 else None)
                el = _mesh_elem(m, np.eye(4))
            else:
                el = prim_elem(shape, od["size"], np.eye(4))
            b = Body(f"obstacle:{oid}", None, oid, [el])
            if "pose" in od or not od.get("motion"):
                T = pose(od.get("pose"))
            else:
                T = pose({k: v for k, v in od["motion"]["waypoints"][0].items() if k != "t"})
            b.place(T)
            self.bodies[b.name] = b
            self.obstacle_ids.append(oid)
        self.always_touching: dict[str, set[frozenset]] = {rid: set() for rid in self.robots}
        self.q: dict[str, list[float]] = {}
        self.set_joints({rid: r.program_q0 for rid, r in self.robots.items()})

    # -- state

    def set_joints(self, joints: dict) -> None:
        for rid, q in joints.items():
            r = self.robots[rid]
            for ln, T in r.fk(q).items():
                self.bodies[f"{rid}:{ln}"].place(T)
            self.q[rid] = [float(x) for x in q]

    def set_obstacle(self, oid: str, T) -> None:
        self.bodies[f"obstacle:{oid}"].place(np.asarray(T, dtype=float))

    def set_always_touching(self, rid: str, pairs) -> None:
        """Self pairs the engine found touching in every configuration: verified 0 at every query, then left out."""
        self.always_touching[rid] = {frozenset(p) for p in pairs}

    def poses(self) -> dict[str, np.ndarray]:
        return {n: b.T.copy() for n, b in self.bodies.items()}

    # -- questions

    def links(self, rid: str) -> list[str]:
        return list(self.robots[rid].elements)

    def self_excluded(self, rid: str) -> dict[frozenset, str]:
        """The oracle's own exclusions (adjacent, rigid, allowed); with check false every pair is off."""
        return dict(self.robots[rid].excluded)

    def self_pairs(self, rid: str) -> list[tuple[str, str]]:
        """Self pairs measured: the checked ones less the verified "always touching" ones."""
        at = self.always_touching[rid]
        return [p for p in self.robots[rid].self_pairs() if frozenset(p) not in at]

    def involves_round(self, link_body: str, other: str) -> bool:
        """Whether a cylinder or a sphere (obstacle or URDF element) is part of either body."""
        return self.bodies[link_body].round or self.bodies[other].round

    def point_distance(self, name: str, p) -> float:
        """Distance of a cell-frame point to a body's solid (0 inside)."""
        return self.bodies[name].point_distance(p)

    def body_distance(self, a: str, b: str, lower: bool = False) -> float:
        vals = body_pair(self.bodies[a], self.bodies[b], lower)
        return _settle(vals, min(v.d for v in vals))

    def surface_distance(self, a: str, b: str) -> float:
        """Distance between the two bodies' surfaces, solids ignored: to tell containment from contact in
        tests (boxes exact; cylinders and spheres as fine polyhedra, within 2e-4 r)."""
        out = math.inf
        for x in self.bodies[a].elems:
            for y in self.bodies[b].elems:
                ox, oy = _surface_obj(x), _surface_obj(y)
                out = min(out, max(0.0, fcl.distance(ox, oy, _REQ)))
        return out

    def _pairs(self, rid: str, include_self: bool) -> list[tuple[str, str]]:
        own = [f"{rid}:{ln}" for ln in self.robots[rid].elements]
        others = [n for n, b in self.bodies.items() if b.robot != rid]
        pairs = [(a, b) for a in own for b in others]
        if include_self:
            pairs += [(f"{rid}:{x}", f"{rid}:{y}") for x, y in self.self_pairs(rid)]
        return pairs

    def _verify_touching(self, rid: str, lower: bool) -> None:
        for p in sorted(self.always_touching[rid], key=sorted):
            x, y = sorted(p)
            d = self.body_distance(f"{rid}:{x}", f"{rid}:{y}", lower)
            assert d == 0.0, f"{rid}: pair ({x}, {y}) listed as always touching is {d!r} m apart at q={self.q[rid]}"

    def all_minima(self, rids=None, include_self: bool | None = None, lower: bool = False,
                   pairs_out: dict | None = None) -> dict[str, dict[str, tuple[float, str]]]:
        """{robot: {link: (distance, other)}} for the given robots (default all); every pair measured once.
        ``pairs_out`` (with ``lower``) receives every pair's value: {(body, body): distance}."""
        rids = list(self.robots) if rids is None else list(rids)
        inc = self.include_self if include_self is None else include_self
        vals: dict[tuple[str, str], list[_PairValue]] = {}
        per_body: dict[str, list[tuple[str, tuple]]] = {}
        for rid in rids:
            if inc:
                self._verify_touching(rid, lower)
            for a, b in self._pairs(rid, inc):
                key = (a, b) if a < b else (b, a)
                if key not in vals:
                    vals[key] = body_pair(self.bodies[a], self.bodies[b], lower)
                per_body.setdefault(a, []).append((b, key))
                if self.bodies[b].robot == rid:
                    per_body.setdefault(b, []).append((a, key))
        out: dict[str, dict[str, tuple[float, str]]] = {rid: {} for rid in rids}
        for a, items in per_body.items():
            bound = min(min(v.d for v in vals[k]) for _, k in items)
            best = (math.inf, "")
            for other, k in items:
                d = _settle(vals[k], bound)
                if d < best[0]:
                    best = (d, other)
            body = self.bodies[a]
            out[body.robot][body.link] = best
        if pairs_out is not None:
            assert lower, "only lower bounds are final for every pair (cylinder pairs far from a minimum stay unrefined)"
            pairs_out.update({k: min(v.d for v in vs) for k, vs in vals.items()})
        return out

    def self_minimum(self, rid: str, lower: bool = False) -> tuple[float, str, str] | None:
        """(distance, link, link) of the robot's closest checked self pair, or None when it checks none."""
        self._verify_touching(rid, lower)
        vals = {(x, y): body_pair(self.bodies[f"{rid}:{x}"], self.bodies[f"{rid}:{y}"], lower) for x, y in self.self_pairs(rid)}
        if not vals:
            return None
        bound = min(v.d for vs in vals.values() for v in vs)
        return min((_settle(vs, bound), x, y) for (x, y), vs in vals.items())

    def link_minima(self, rid: str, include_self: bool | None = None, lower: bool = False) -> dict[str, tuple[float, str]]:
        return self.all_minima([rid], include_self, lower)[rid]


# ---------------------------------------------------------------- the closed-loop judge


def _pair_reach(va: np.ndarray, vb: np.ndarray) -> np.ndarray:
    """Per joint, how fast the gap between two bodies of one robot can change: a joint above both (reach in both)
    moves them rigidly together, one above only one of them moves that one by its reach."""
    both = (va > 0) & (vb > 0)
    return np.where(both, 0.0, va + vb)


def judge_ticks(cell_path, ticks, threshold: float, always_touching: dict | None = None,
                self_threshold: float | None = None) -> dict:
    """Prove every robot's true distance (self pairs included) >= threshold at every tick.

    ``ticks``: [(tick_number, {robot: q}, {obstacle_id: 4x4}), ...] at consecutive tick numbers
    (a gap raises ValueError); every tick gives every robot's joints, an obstacle not given keeps its
    last pose (at first the cell's). Every pair of bodies (a robot's link or tool with every other
    body, and the robot's own checked self pairs) is computed at the first tick (proven lower bounds:
    cylinders as circumscribed prisms); at a later tick a pair is computed again only where its last
    value less how far its two bodies can have moved since that value's tick falls below the threshold
    (a robot's body: sum |dq_i| reach_i, see _Robot.reach; two bodies of one robot: only the joints
    that move one without the other; an obstacle: |dR|_F r + |dt|, r its radius about its frame
    origin), so each pair is proven at every tick, by a value of its own or by one of its past ones.
    ``self_threshold`` (default ``threshold``) is the bound for the robot's own pairs;
    ``always_touching``: {robot: pairs} the engine leaves out, each verified 0 at every tick where the
    robot has a pair computed. Returns {robot: {"min_distance" (the smallest value computed, self pairs
    included), "min_other_distance", "min_self_distance", "exact_ticks" (ticks with a pair computed),
    "pairs_computed", "ticks", "proven_above"}}.
    """
    ticks = list(ticks)
    if not ticks:
        raise ValueError("no ticks to judge")
    for (n0, _, _), (n1, _, _) in zip(ticks, ticks[1:]):
        if int(n1) != int(n0) + 1:
            raise ValueError(f"tick numbers jump from {n0} to {n1}: every tick must be judged")
    self_threshold = threshold if self_threshold is None else self_threshold
    o = Oracle(cell_path, include_self=True)
    for rid, pairs in (always_touching or {}).items():
        o.set_always_touching(rid, pairs)
    rids = list(o.robots)
    out = {rid: {"min_distance": math.inf, "min_other_distance": math.inf, "min_self_distance": math.inf,
                 "exact_ticks": 0, "pairs_computed": 0, "ticks": 0, "proven_above": True} for rid in rids}
    reach = {rid: r.reach() for rid, r in o.robots.items()}
    T_obst = {oid: o.bodies[f"obstacle:{oid}"].T.copy() for oid in o.obstacle_ids}
    books = {rid: _PairBook(o, rid, reach, self_threshold, threshold) for rid in rids}
    for _, joints, obstacles in ticks:
        missing = [rid for rid in rids if rid not in joints]
        if missing:
            raise KeyError(f"tick without joints of {missing}")
        for oid, T in (obstacles or {}).items():
            T_obst[oid] = np.asarray(T, dtype=float)
        q_now = {rid: np.asarray(joints[rid], dtype=float) for rid in rids}
        for rid in rids:
            out[rid]["ticks"] += 1
        stale = {rid: books[rid].stale(q_now, T_obst) for rid in rids}
        if not any(m.any() for m in stale.values()):
            continue
        # pose only the bodies of the pairs to compute (the others keep older poses, and no pair of theirs is computed)
        robots, obst = set(), set()
        for rid in rids:
            if stale[rid].any():
                robots.add(rid)
                robots.update(r for r, (rows, _, _) in books[rid].other.items() if stale[rid][rows].any())
                obst.update(i for i, (rows, _, _) in books[rid].obst.items() if stale[rid][rows].any())
        o.set_joints({rid: joints[rid] for rid in robots})
        for oid in obst:
            o.set_obstacle(oid, T_obst[oid])
        now: dict[tuple[str, str], float] = {}  # this tick's values, a pair of two robots' bodies measured once
        for rid in rids:
            if not stale[rid].any():
                continue
            r = out[rid]
            o._verify_touching(rid, True)
            d, own = books[rid].compute(stale[rid], now, q_now, T_obst)
            r["exact_ticks"] += 1
            r["pairs_computed"] += int(stale[rid].sum())
            m_other = float(d[~own].min()) if (~own).any() else math.inf
            m_self = float(d[own].min()) if own.any() else math.inf
            r["min_other_distance"] = min(r["min_other_distance"], m_other)
            r["min_self_distance"] = min(r["min_self_distance"], m_self)
            r["min_distance"] = min(r["min_other_distance"], r["min_self_distance"])
            if m_other < threshold or m_self < self_threshold:
                r["proven_above"] = False
    return out


class _PairBook:
    """One robot's pairs for the judge: each pair's last computed value and the state (joints, obstacle poses) it was
    computed in, to bound how far its two bodies can have moved since."""

    def __init__(self, o: Oracle, rid: str, reach: dict, self_threshold: float, threshold: float):
        self.o, self.rid = o, rid
        self.pairs = o._pairs(rid, True)
        P, nj = len(self.pairs), len(o.robots[rid].joint_names)
        bodies = [(o.bodies[a], o.bodies[b]) for a, b in self.pairs]
        self.own = np.array([B.robot == rid for _, B in bodies], dtype=bool)
        self.lim = np.where(self.own, self_threshold, threshold)
        # nothing proven yet: every pair is computed at the first tick, which sets the states below (zeros until then)
        self.d = np.full(P, -math.inf)
        # body a (always this robot's): its joints' reach, and this robot's joints when the value was computed
        self.Ra = np.array([reach[rid][A.link] for A, _ in bodies]).reshape(P, nj)
        self.W = np.array([_pair_reach(reach[rid][A.link], reach[rid][B.link]) if B.robot == rid else np.zeros(nj)
                           for A, B in bodies]).reshape(P, nj)
        self.Q = np.zeros((P, nj))
        # body b of another robot, by robot: rows, the body's reach, that robot's joints then
        self.other = {}
        for other in o.robots:
            rows = np.array([k for k, (_, B) in enumerate(bodies) if B.robot == other and other != rid], dtype=int)
            if len(rows):
                Rb = np.array([reach[other][bodies[k][1].link] for k in rows])
                self.other[other] = (rows, Rb, np.zeros(Rb.shape))
        # body b an obstacle, by obstacle: rows, its radius about its frame origin, its pose then (per row)
        self.obst = {}
        for oid in o.obstacle_ids:
            rows = np.array([k for k, (_, B) in enumerate(bodies) if B.name == f"obstacle:{oid}"], dtype=int)
            if len(rows):
                self.obst[oid] = (rows, o.bodies[f"obstacle:{oid}"].radius, np.zeros((len(rows), 4, 4)))

    def stale(self, q_now: dict, T_now: dict) -> np.ndarray:
        """The pairs whose last value, less how far their bodies can have moved since, no longer proves their bound."""
        dq = np.abs(q_now[self.rid] - self.Q)
        close = np.where(self.own, (dq * self.W).sum(axis=1), (dq * self.Ra).sum(axis=1))
        for other, (rows, Rb, Qb) in self.other.items():
            close[rows] += (np.abs(q_now[other] - Qb) * Rb).sum(axis=1)
        for oid, (rows, radius, Tb) in self.obst.items():
            A = T_now[oid]
            dR = (A[:3, :3] - Tb[:, :3, :3]).reshape(len(rows), 9)
            dt = A[:3, 3] - Tb[:, :3, 3]
            close[rows] += np.sqrt((dR * dR).sum(axis=1)) * radius + np.sqrt((dt * dt).sum(axis=1))
        return ~(self.d - close * (1 + 1e-9) - 1e-12 >= self.lim)

    def compute(self, mask: np.ndarray, now: dict, q_now: dict, T_now: dict) -> tuple[np.ndarray, np.ndarray]:
        """Compute the pairs in ``mask`` at the oracle's current poses; their values and whether each is an own pair."""
        rows = np.flatnonzero(mask)
        vals = np.empty(len(rows))
        for i, k in enumerate(rows):
            a, b = self.pairs[k]
            key = (a, b) if a < b else (b, a)
            if key not in now:
                now[key] = min(v.d for v in body_pair(self.o.bodies[a], self.o.bodies[b], lower=True))
            vals[i] = now[key]
        self.d[rows] = vals
        self.Q[rows] = q_now[self.rid]
        for other, (orow, _, Qb) in self.other.items():
            Qb[mask[orow]] = q_now[other]
        for oid, (orow, _, Tb) in self.obst.items():
            Tb[mask[orow]] = T_now[oid]
        return vals, self.own[rows]
