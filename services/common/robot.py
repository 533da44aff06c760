"""Robot geometry: per-link meshes in link frames (tool on its flange), forward kinematics, point velocities."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh

from services.common import urdf
from services.common.cell import RobotSpec

TOOL_LINK = "tool"


SELF_SAMPLES = 64  # random configurations a pair must touch in to count as "always touching"


def _always_touching(model: "RobotModel", pairs: list[tuple[str, str]]) -> list[tuple[str, str]]:
    """The pairs whose meshes are in contact at every one of SELF_SAMPLES seeded random configurations."""
    if not pairs:
        return []
    import fcl

    meshes = model.link_meshes()
    objs = {}
    for ln in {x for p in pairs for x in p}:
        m = meshes[ln]
        bvh = fcl.BVHModel()
        bvh.beginModel(len(m.vertices), len(m.faces))
        bvh.addSubModel(np.asarray(m.vertices, dtype=float), np.asarray(m.faces, dtype=np.int32))
        bvh.endModel()
        objs[ln] = fcl.CollisionObject(bvh, fcl.Transform())
    lo = np.array([max(j.lower, -math.pi) for j in model.spec.joints])
    hi = np.array([min(j.upper, math.pi) for j in model.spec.joints])
    rng = np.random.default_rng(0)
    left = list(pairs)
    req = fcl.CollisionRequest()
    for _ in range(SELF_SAMPLES):
        T = model.poses(tuple(rng.uniform(lo, hi)))
        for ln, o in objs.items():
            o.setTransform(fcl.Transform(T[ln][:3, :3], T[ln][:3, 3]))
        left = [(a, b) for a, b in left if fcl.collide(objs[a], objs[b], req, fcl.CollisionResult()) > 0]
        if not left:
            break
    return left


@dataclass
class _Joint:
    name: str
    parent: str
    child: str
    origin: np.ndarray
    kind: str  # fixed | revolute | prismatic
    axis: np.ndarray
    index: int  # into q, or -1
    multiplier: float = 1.0
    offset: float = 0.0


def _joint_factors(j: _Joint) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(M0, Mc, Ms) with origin @ motion(v) = M0 + cos(v) Mc + sin(v) Ms for a revolute joint (Rodrigues),
    M0 + v Ms for a prismatic one, M0 for a fixed one."""
    O, a = j.origin, j.axis
    M0, Mc, Ms = O.copy(), np.zeros((4, 4)), np.zeros((4, 4))
    if j.kind == "revolute":
        K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
        aa = np.outer(a, a)
        M0[:3, :3] = O[:3, :3] @ aa
        Mc[:3, :3] = O[:3, :3] @ (np.eye(3) - aa)
        Ms[:3, :3] = O[:3, :3] @ K
    elif j.kind == "prismatic":
        Ms[:3, 3] = O[:3, :3] @ a
    return M0, Mc, Ms


def _joint_axis(j: _Joint, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(axis, origin) of a moving joint in the cell frame, from its child link's pose ``C``: the joint's
    rotation (or slide) leaves its axis and origin where the joint frame has them."""
    return C[:3, :3] @ j.axis, C[:3, 3]


class RobotModel:
    """One robot of a cell: joints, link meshes in link frames and forward kinematics in the cell frame."""

    def __init__(self, spec: RobotSpec):
        self.spec = spec
        self.id = spec.id
        self.joint_names = spec.joint_names
        index = {n: i for i, n in enumerate(self.joint_names)}
        self._chain: list[_Joint] = []
        self.root, tree = urdf.tree(spec.urdf)
        for j in tree:
            kind = {"revolute": "revolute", "continuous": "revolute", "prismatic": "prismatic"}.get(j.type, "fixed")
            axis = np.array(j.axis if j.axis is not None else (1.0, 0.0, 0.0), dtype=float)
            norm = float(np.linalg.norm(axis))
            if kind != "fixed" and not norm > 0.0:
                raise ValueError(f"{spec.urdf}: joint {j.name} moves about a zero axis")
            axis = axis / norm if norm > 0.0 else np.array([1.0, 0.0, 0.0])  # a fixed joint's axis is never used
            idx, mult, off = -1, 1.0, 0.0
            if kind != "fixed":
                if j.mimic is not None:
                    idx, mult, off = index[j.mimic[0]], j.mimic[1], j.mimic[2]
                else:
                    idx = index[j.name]
            self._chain.append(_Joint(j.name, j.parent, j.child, j.origin, kind, axis, idx, mult, off))
        self.links: tuple[str, ...] = spec.all_links
        self._ancestors = self._joint_ancestors()
        self._meshes: dict[str, trimesh.Trimesh] | None = None
        self._self_excluded: dict[tuple[str, str], str] | None = None
        self._factors = [_joint_factors(j) for j in self._chain]
        # The same factors stacked by kind, so that poses() forms every joint's origin @ motion in a few array
        # operations (element by element the same arithmetic as one joint at a time).
        self._revolute = [k for k, j in enumerate(self._chain) if j.kind == "revolute"]
        self._prismatic = [k for k, j in enumerate(self._chain) if j.kind == "prismatic"]
        self._rev_factors = tuple(np.array([self._factors[k][i] for k in self._revolute]).reshape(-1, 4, 4) for i in range(3))
        self._pri_factors = tuple(np.array([self._factors[k][i] for k in self._prismatic]).reshape(-1, 4, 4) for i in (0, 2))
        self._speed_terms: tuple | None = None  # (bodies, self pairs, joint frames) for speed_bounds, built on first use

    def _joint_ancestors(self) -> dict[str, list[int]]:
        """For each link, the indices in the chain of the moving joints between the root and it."""
        parent_joint = {j.child: k for k, j in enumerate(self._chain)}
        out = {}
        for ln in [self.root] + [j.child for j in self._chain]:
            ks, cur = [], ln
            while cur in parent_joint:
                k = parent_joint[cur]
                if self._chain[k].kind != "fixed":
                    ks.append(k)
                cur = self._chain[k].parent
            out[ln] = ks[::-1]
        if self.spec.tool:
            out[TOOL_LINK] = out[self.spec.tool.link]
        return out

    def link_meshes(self) -> dict[str, trimesh.Trimesh]:
        """Each geometry link's elements (each in its ``origin`` frame) merged into one mesh in the link frame; the tool's in the tool frame."""
        if self._meshes is None:
            out = {}
            for ln in self.spec.links:
                m = urdf.link_geometry(self.spec.urdf, ln, self.spec.geometry)
                if m is not None:
                    out[ln] = m
            if self.spec.tool:
                # in the tool frame: poses() puts the tool frame at flange @ tool.pose
                out[TOOL_LINK] = trimesh.load(self.spec.tool.mesh, force="mesh")
            self._meshes = out
            self.links = tuple(ln for ln in self.links if ln in out)
        return self._meshes

    def _geometry_parent(self, link: str) -> str | None:
        """The nearest link above ``link`` in the chain that has geometry (the tool's is its flange link's chain)."""
        parent = {j.child: j.parent for j in self._chain}
        cur = self.spec.tool.link if link == TOOL_LINK else parent.get(link)
        have = set(self.link_meshes())
        while cur is not None and cur not in have:
            cur = parent.get(cur)
        return cur

    @property
    def self_excluded(self) -> dict[tuple[str, str], str]:
        """Pairs of this robot's bodies that self-collision leaves out, with why: "adjacent" (one is the nearest
        body above the other in the chain), "rigid" (no moving joint between them), "always touching" (in contact
        at every one of SELF_SAMPLES random configurations, drawn the same way every time) or "allowed by the cell"."""
        if self._self_excluded is None:
            out: dict[tuple[str, str], str] = {}
            self.link_meshes()  # settles self.links: the bodies with geometry
            links = list(self.links)
            allowed = {frozenset(p) for p in self.spec.self_allowed}
            candidates = []
            for i, a in enumerate(links):
                for b in links[i + 1:]:
                    if self._geometry_parent(a) == b or self._geometry_parent(b) == a:
                        out[(a, b)] = "adjacent"
                    elif self._ancestors[a] == self._ancestors[b]:
                        out[(a, b)] = "rigid"
                    elif frozenset((a, b)) in allowed:
                        out[(a, b)] = "allowed by the cell"
                    else:
                        candidates.append((a, b))
            for pair in _always_touching(self, candidates):
                out[pair] = "always touching"
            self._self_excluded = out
        return self._self_excluded

    @property
    def self_pairs(self) -> tuple[tuple[str, str], ...]:
        """Pairs of this robot's own bodies whose distance is checked (none when the cell turns self_collision off)."""
        if not self.spec.self_check:
            return ()
        ex = self.self_excluded
        links = list(self.links)
        return tuple((a, b) for i, a in enumerate(links) for b in links[i + 1:] if (a, b) not in ex)

    def _check(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (len(self.joint_names),):
            raise ValueError(f"robot {self.id}: expected {len(self.joint_names)} joint values, got {q.size}")
        if not np.isfinite(q).all():
            raise ValueError(f"robot {self.id}: joint values must be finite, got {q.tolist()}")
        return q

    def poses(self, q) -> dict[str, np.ndarray]:
        """link2cell 4x4 of every link and the tool at joints ``q`` (a sequence of floats), unchecked.

        The one definition of where a robot's bodies are: a link's pose is its parent's times its
        joint's origin and motion, the tool's is its flange link's times ``tool.pose`` (tool2flange),
        and each body's mesh (``link_meshes``) is given in that body's own frame.
        """
        chain = self._chain
        # per moving joint origin @ motion: M0 + cos(v) Mc + sin(v) Ms (revolute), M0 + v Ms (prismatic), see _joint_factors
        X: list = [f[0] for f in self._factors]  # fixed joints: M0
        if self._revolute:
            v = [q[chain[k].index] * chain[k].multiplier + chain[k].offset for k in self._revolute]
            M0, Mc, Ms = self._rev_factors
            R = M0 + np.array([math.cos(x) for x in v])[:, None, None] * Mc
            R += np.array([math.sin(x) for x in v])[:, None, None] * Ms
            for k, Rk in zip(self._revolute, R):
                X[k] = Rk
        if self._prismatic:
            v = [q[chain[k].index] * chain[k].multiplier + chain[k].offset for k in self._prismatic]
            M0, Ms = self._pri_factors
            Pm = M0 + np.array(v, dtype=float)[:, None, None] * Ms
            for k, Pk in zip(self._prismatic, Pm):
                X[k] = Pk
        T = {self.root: self.spec.base}
        for j, x in zip(chain, X):
            T[j.child] = T[j.parent] @ x
        if self.spec.tool:
            T[TOOL_LINK] = T[self.spec.tool.link] @ self.spec.tool.pose
        return T

    def frames(self, q) -> tuple[dict[str, np.ndarray], list[tuple[np.ndarray, np.ndarray]]]:
        """(link2cell for every link and the tool, per chain joint its (axis, origin) in the cell frame)."""
        T = self.fk(q)
        return T, self.joint_axes(T)

    def joint_axes(self, T: dict[str, np.ndarray]) -> list[tuple[np.ndarray, np.ndarray] | tuple[None, None]]:
        """Per chain joint its (axis, origin) in the cell frame with the links at ``T`` (this model's ``poses(q)``),
        (None, None) for a fixed one: the second half of ``frames``."""
        return [(None, None) if j.kind == "fixed" else _joint_axis(j, T[j.child]) for j in self._chain]

    def fk(self, q) -> dict[str, np.ndarray]:
        """link2cell 4x4 of every link (and the tool) at joints q, checked (finite, one value per joint)."""
        return self.poses(tuple(float(x) for x in self._check(q)))

    def point_velocity(self, q, qd, link: str, point, frames=None) -> np.ndarray:
        """Velocity in the cell frame of a point fixed to ``link`` (given in the cell frame) at joints q, qd.

        ``frames``: this model's ``frames(q)`` if the caller already has them, or ``(poses, None)``
        with the link2cell pose of every link at q (each joint's axis and origin are then read
        off its child link's pose, where the joint frame has them).
        """
        qd = self._check(qd)
        T, axes = frames if frames is not None else self.frames(q)
        px, py, pz = (float(c) for c in point)
        vx = vy = vz = 0.0
        for k in self._ancestors[link]:
            j = self._chain[k]
            rate = float(qd[j.index]) * j.multiplier
            axis, origin = axes[k] if axes is not None else _joint_axis(j, T[j.child])
            ax, ay, az = float(axis[0]), float(axis[1]), float(axis[2])
            if j.kind == "revolute":
                # rate * axis x (p - origin), written out: np.cross costs more than the rest of this call
                rx, ry, rz = px - float(origin[0]), py - float(origin[1]), pz - float(origin[2])
                vx += rate * (ay * rz - az * ry)
                vy += rate * (az * rx - ax * rz)
                vz += rate * (ax * ry - ay * rx)
            else:
                vx += rate * ax
                vy += rate * ay
                vz += rate * az
        return np.array([vx, vy, vz])

    def joint_reach(self) -> np.ndarray:
        """Per actuated joint i, a bound R_i on |p - o_i| for every point p that joint moves, in any configuration:
        the longest chain of joint offsets below it plus the farthest mesh vertex of a body on that chain (1 for a
        prismatic joint: its motion moves every point by the same amount). Mimic joints add to their source joint."""
        radius = {ln: float(np.max(np.linalg.norm(np.asarray(m.vertices), axis=1))) for ln, m in self.link_meshes().items()}
        children: dict[str, list[_Joint]] = {}
        for j in self._chain:
            children.setdefault(j.parent, []).append(j)

        def farthest(link: str) -> float:
            """Longest reach from the frame of ``link`` to any point of it or its descendants."""
            best = radius.get(link, 0.0)
            if self.spec.tool and link == self.spec.tool.link:
                best = max(best, float(np.linalg.norm(self.spec.tool.pose[:3, 3])) + radius.get(TOOL_LINK, 0.0))
            for j in children.get(link, []):
                best = max(best, float(np.linalg.norm(j.origin[:3, 3])) + farthest(j.child))
            return best

        R = np.zeros(len(self.joint_names))
        for j in self._chain:
            if j.index >= 0:
                R[j.index] += abs(j.multiplier) * (farthest(j.child) if j.kind == "revolute" else 1.0)
        return R

    def speed_bounds(self, poses: dict[str, np.ndarray], qd) -> tuple[float, float]:
        """(fastest point, fastest closing of a checked own pair), m/s, at joint velocities ``qd`` with the links at
        ``poses`` (this model's ``poses(q)``).

        A point p of body b moves at sum_k rate_k * axis_k x (p - o_k) over the moving joints k above b, so
        |v| <= sum_k |rate_k| * (|c_b - o_k| + r_b) with (c_b, r_b) b's bounding sphere (a prismatic joint adds
        |rate_k|): the first value is the largest over the bodies. Two bodies of one robot keep their distance
        under the joints above both (a rigid motion of the pair), so a self pair (a, b) closes at most at the sum of
        those terms over the joints above only one of them: the second value is the largest over ``self_pairs``
        (0 with none). A handful of float operations per body, joint and pair.
        """
        if self._speed_terms is None:
            bodies = []
            for ln, mesh in self.link_meshes().items():
                v = np.asarray(mesh.vertices, dtype=float)
                c = (v.min(axis=0) + v.max(axis=0)) / 2
                r = float(np.max(np.linalg.norm(v - c, axis=1))) * (1 + 1e-12)
                # per moving joint above the body: (chain index, q index, |multiplier|, origin frame or None if prismatic)
                joints = [(k, self._chain[k].index, abs(self._chain[k].multiplier),
                           self._chain[k].child if self._chain[k].kind == "revolute" else None) for k in self._ancestors[ln]]
                bodies.append((ln, joints, tuple(c.tolist()), r))
            slot = {ln: i for i, (ln, _, _, _) in enumerate(bodies)}
            pairs = []
            for a, b in self.self_pairs:
                ka, kb = set(self._ancestors[a]), set(self._ancestors[b])
                # positions, within each body's joint list, of the joints above only that body
                only_a = tuple(i for i, j in enumerate(bodies[slot[a]][1]) if j[0] not in kb)
                only_b = tuple(i for i, j in enumerate(bodies[slot[b]][1]) if j[0] not in ka)
                pairs.append((slot[a], only_a, slot[b], only_b))
            frames = tuple(sorted({j[3] for _, joints, _, _ in bodies for j in joints if j[3] is not None}))
            self._speed_terms = (bodies, pairs, frames)
        bodies, pairs, frames = self._speed_terms
        sqrt = math.sqrt
        # Plain floats throughout (poses read as lists once): the same operations in the same order as on numpy
        # scalars, without numpy's cost per element read and per operation.
        rates = [abs(float(x)) for x in qd]
        origin = {f: poses[f][:3, 3].tolist() for f in frames}  # a joint's origin is where its child frame has it
        terms: list[list[float]] = []
        best = 0.0
        for ln, joints, (c0, c1, c2), r in bodies:
            (a0, a1, a2, a3), (b0, b1, b2, b3), (e0, e1, e2, e3), _ = poses[ln].tolist()
            cx = a0 * c0 + a1 * c1 + a2 * c2 + a3
            cy = b0 * c0 + b1 * c1 + b2 * c2 + b3
            cz = e0 * c0 + e1 * c1 + e2 * c2 + e3
            per = []
            for _, qi, mult, frame in joints:
                rate = rates[qi] * mult
                if frame is not None:
                    ox, oy, oz = origin[frame]
                    per.append(rate * (sqrt((cx - ox) ** 2 + (cy - oy) ** 2 + (cz - oz) ** 2) + r))
                else:
                    per.append(rate)
            terms.append(per)
            best = max(best, sum(per))
        closing = 0.0
        for ia, only_a, ib, only_b in pairs:
            ta, tb = terms[ia], terms[ib]
            closing = max(closing, sum([ta[i] for i in only_a]) + sum([tb[i] for i in only_b]))
        return best, closing
