"""Who goes first: robots that share space yield to each other before they meet, so they never lock each other up.

Each robot's program is in the cell file, so the decider can foresee where two robots' remaining
paths come close. At start-up every program is sampled every SAMPLE_S of program time and, for
each pair of robots, every pair of samples is marked "in conflict" when the two robots' bodies
(their covering spheres, which contain every triangle) could come within the conflict distance
there. At run time each robot's progress along its program is found from the joints its Closest
carries (the first path segment, from the last progress on, that holds them), and robot B yields
to robot A (is held, reason "yield", cause A) when

- B's path over the next LOOKAHEAD_S would enter A's remaining path (a conflicting sample pair),
- B's present pose is not itself in A's remaining path (B is outside, so its waiting does not
  block A: a robot already inside goes on and leaves), and
- A is already inside B's remaining path, or A goes first by priority (lower ``priority`` first,
  cell order by default).

B resumes as soon as A's remaining path no longer meets B's next stretch. Two robots can never
both yield to each other: a robot inside the other's remaining path does not yield, and of two
robots outside it only the later one by priority does. This decides liveness only; safety stays
with the distance policy, which still slows and holds on the exact distances.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.common.cell import Cell

SAMPLE_S = 0.05  # s of program time between path samples
LOOKAHEAD_S = 0.6  # s of program motion ahead that must stay clear of the other's remaining path
PAD = 0.05  # m added to the conflict distance: motion between samples (~1 m/s x SAMPLE_S) and spare
MATCH_TOL = 0.02  # rad (norm over the joints): a pose this close to a path segment is on it


@dataclass
class _Path:
    taus: np.ndarray  # program time of each sample
    q: np.ndarray  # samples x joints
    moving: np.ndarray  # per sample: whether the path moves between it and the next
    loop: bool

    def __post_init__(self):
        self.rows = [tuple(float(x) for x in row) for row in self.q]  # the samples as floats, for the scalar fast path


def _onto(a, b, q) -> tuple[float, float]:
    """(u, off): where on segment a-b (0..1) the point nearest to q lies, and how far q is from it (norm over the joints)."""
    d = [y - x for x, y in zip(a, b)]
    L2 = sum(x * x for x in d)
    u = sum((qi - x) * di for qi, x, di in zip(q, a, d)) / L2 if L2 > 0 else 0.0
    u = 0.0 if u < 0.0 else 1.0 if u > 1.0 else u
    return u, math.sqrt(sum((x + di * u - qi) ** 2 for x, di, qi in zip(a, d, q)))


def _spheres(cell: Cell):
    """Per robot: (model, {link: (centres k x 3 in the link frame, radii k)}) of covering spheres."""
    from services.common.parts import SPHERES, sphere_cover  # the engine's covers: they hold every triangle
    from services.common.robot import RobotModel

    out = {}
    for r in cell.robots:
        m = RobotModel(r)
        cover = {}
        for ln, mesh in m.link_meshes().items():
            v = np.asarray(mesh.vertices, dtype=float)
            lo, hi = v.min(axis=0), v.max(axis=0)
            c = (lo + hi) / 2
            rad = float(np.max(np.linalg.norm(v - c, axis=1))) * (1 + 1e-12)
            cover[ln] = sphere_cover(mesh, c, rad)
        out[r.id] = (m, cover)
    assert SPHERES > 0
    return out


def _world(model, cover, q) -> tuple[np.ndarray, np.ndarray]:
    T = model.poses(tuple(float(x) for x in q))
    cs, rs = [], []
    for ln, (c, r) in cover.items():
        M = T[ln]
        cs.append(c @ M[:3, :3].T + M[:3, 3])
        rs.append(r)
    return np.vstack(cs), np.concatenate(rs)


class Coordinator:
    """The yielding rule for one cell; pure: its answers depend only on the progress it was given."""

    def __init__(self, cell: Cell):
        from services.common.program import trajectory

        self.cell = cell
        self.robots = [r.id for r in cell.robots]
        self.priority = {r.id: (i if r.priority is None else r.priority, i) for i, r in enumerate(cell.robots)}
        reach = cell.policy.d_min + cell.policy.hysteresis + PAD
        self.paths: dict[str, _Path] = {}
        covers = _spheres(cell) if len(cell.robots) > 1 else {}
        world = {}
        for r in cell.robots:
            tr = trajectory(r)
            n = max(int(math.ceil(tr.duration / SAMPLE_S)), 1) + 1
            taus = np.linspace(0.0, tr.duration, n)
            q = np.array([tr.position(t) for t in taus])
            moving = np.ones(n, dtype=bool)
            moving[:-1] = np.abs(np.diff(q, axis=0)).max(axis=1) > 1e-12
            moving[-1] = False
            self.paths[r.id] = _Path(taus, q, moving, tr.loop)
            if r.id in covers:
                m, cover = covers[r.id]
                world[r.id] = [_world(m, cover, qi) for qi in q]
        # conflict[(b, a)][i, j]: b at its sample i and a at its sample j could come within ``reach``
        self.conflict: dict[tuple[str, str], np.ndarray] = {}
        for ib, b in enumerate(self.robots):
            for a in self.robots[ib + 1:]:
                ca = np.array([c for c, _ in world[a]])  # samples x spheres x 3
                ra = np.array([r for _, r in world[a]])
                C = np.zeros((len(world[b]), len(world[a])), dtype=bool)
                for i, (cb, rb) in enumerate(world[b]):
                    d = np.sqrt(((cb[None, :, None, :] - ca[:, None, :, :]) ** 2).sum(axis=3))
                    d -= rb[None, :, None] + ra[:, None, :]
                    C[i] = (d < reach).any(axis=(1, 2))
                self.conflict[(b, a)] = C
                self.conflict[(a, b)] = C.T
        self.lookahead = max(int(round(LOOKAHEAD_S / SAMPLE_S)), 1)
        self.progress: dict[str, int] = {rid: 0 for rid in self.robots}

    def fresh(self) -> "Coordinator":
        """A copy that shares the path tables and starts every robot at the beginning of its program."""
        c = object.__new__(Coordinator)
        c.__dict__.update(self.__dict__)
        c.progress = {rid: 0 for rid in self.robots}
        return c

    # --- progress ----------------------------------------------------------------

    def observe(self, robot: str, positions) -> int:
        """Take a robot's joints: its progress (sample index), the first path segment from the last progress on
        that holds them (the path may pass the same pose again later); unchanged when none does."""
        p = self.paths.get(robot)
        if p is None or len(positions) != p.q.shape[1]:
            return self.progress.get(robot, 0)
        last = self.progress[robot]
        k0 = max(last - 1, 0)  # the segment that led to the last progress may still hold it
        n = len(p.q)
        if n == 1:
            return 0
        # Nearly always one of the two segments at the last progress holds the pose: those first, in scalar
        # arithmetic (a decision a cycle; numpy's per-call cost is most of the whole scan's), then the rest.
        qt = tuple(float(x) for x in positions)
        for j in range(k0, min(k0 + 2, n - 1)):
            u, off = _onto(p.rows[j], p.rows[j + 1], qt)
            if off <= MATCH_TOL:
                k = j + 1 if p.moving[j] and u > 0.5 else j
                self.progress[robot] = max(min(k, n - 1), last)
                return self.progress[robot]
        q = np.asarray(positions, dtype=float)
        A, B = p.q[k0:-1], p.q[k0 + 1:]
        d = B - A
        L2 = np.einsum("ij,ij->i", d, d)
        u = np.where(L2 > 0, np.einsum("ij,ij->i", q - A, d) / np.where(L2 > 0, L2, 1.0), 0.0)
        u = np.clip(u, 0.0, 1.0)
        off = np.linalg.norm(A + d * u[:, None] - q, axis=1)
        hit = np.nonzero(off <= MATCH_TOL)[0]
        if len(hit):
            k = k0 + int(hit[0])
            # on a segment that moves: count from its end once past its middle
            if p.moving[k] and u[hit[0]] > 0.5:
                k += 1
            self.progress[robot] = max(min(k, n - 1), last)  # never back: a path may come back the way it went
        elif p.loop and np.linalg.norm(p.q[0] - q) <= MATCH_TOL:
            self.progress[robot] = 0  # a looping program starting over
        return self.progress[robot]

    # --- the rule ------------------------------------------------------------------

    def _ahead(self, robot: str) -> np.ndarray:
        """Sample indices of the robot's next LOOKAHEAD_S of motion (dwells at a waypoint do not count)."""
        p = self.paths[robot]
        k = self.progress[robot]
        out, moved = [], 0
        while k + 1 < len(p.q) and moved < self.lookahead:
            if p.moving[k]:
                moved += 1
            k += 1
            out.append(k)
        return np.array(out, dtype=int)

    def yield_to(self, robot: str, stuck=()) -> str | None:
        """The robot this one must wait for now, or None. ``stuck``: robots held where they are (blocked): waiting
        for them could be for good, so nobody does; should one go on later, the distance policy keeps them apart."""
        if len(self.robots) < 2:
            return None
        kb = self.progress[robot]
        ahead = self._ahead(robot)
        for other in sorted((o for o in self.robots if o != robot and o not in stuck), key=lambda o: self.priority[o]):
            C = self.conflict[(robot, other)]
            ka = self.progress[other]
            if C[kb, ka:].any():
                continue  # already in its way: waiting would block it, going on clears it
            if not len(ahead) or not C[ahead, ka:].any():
                continue  # the next stretch stays clear of everything it has left to do
            other_inside = self.conflict[(other, robot)][ka, kb:].any()
            if other_inside or self.priority[other] < self.priority[robot]:
                return other
        return None
