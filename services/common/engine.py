"""The exact distance engine: per-link minimum mesh distances of one robot to everything else in the cell.

A Scene holds every body of a cell (services.common.parts: each mesh a tree of parts with BVHs,
hulls and covering spheres) at its current pose, and answers a query of one robot's links with
the exact minimum of each link to every other body, found by the pair search
(services.common.pairsearch: best-first over proven lower bounds, exact or certified values only).
The exhaustive reference keeps the whole meshes and asks python-fcl every pair.

Anytime: a query may carry a Budget (a clock passed in and a deadline). When it runs out, the query
stops and reports each link's proven lower bound (PairResult/QueryResult ``exact`` False, with a
``gap`` to an upper bound), never more than the true distance. Containment tests count against the
budget (an untested containment can only be bound by 0); the self search runs first, on at most
SELF_SHARE of it, so a world search that takes all the time still leaves the own pairs some. What a
query proved is kept for the next one as usual, exact values included as bounds, and every whole pair
of a link keeps at least the link's minimum (or its bound) as its own, so a cut query costs the next
one nothing and a link the budget does not reach reports its last minimum less the motion since.

Poses come from RobotModel.poses, the one definition of every body's frame (meshes in their
body frames, the tool at flange @ tool.pose); unchanged joint values (bit-identical) keep their poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.common.bodies import obstacle_body, obstacle_mesh, robot_body
from services.common.cell import Cell, self_horizon
from services.common.pairsearch import Budget, ExactCache, Learned, Memory, PairResult, PairSearch, unsettled
from services.common.parts import SPHERES, Body, exact_pair, reference_pair, shared_body, winding
from services.common.robot import RobotModel

__all__ = ["Budget", "PairResult", "QueryResult", "Scene", "exact_pair", "reference_min", "reference_pair"]

SELF_SHARE = 0.25  # the self search runs first, on at most this share of a query's budget; the world search gets the rest
MOTION_REFRESH = 0.02  # m: a body moved further than this since the last query also gets fresh sphere bounds
_INV_SQRT2 = 1.0 / math.sqrt(2.0)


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

    @property
    def world_exact(self) -> bool:
        """The distance and every link's minimum exact (the own pair may still be a bound: ``self_pair[1].exact``)."""
        return all(r.exact for r in self.links.values())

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


class Scene:
    """Every body of a cell with its current pose; queries one robot's links against all other bodies."""

    def __init__(self, cell: Cell, models: dict[str, RobotModel] | None = None):
        self.cell = cell
        self._gen = 0  # bumped whenever a pose or an enabled flag changes
        self._pose_ver = 0  # bumped whenever a pose changes (what the pose-derived caches below are keyed on)
        self._enabled_ver = 0  # bumped whenever an enabled flag changes
        self._answers: dict = {}  # (robot, links) -> (generation, QueryResult)
        self._obstacle_pose: dict[str, bytes] = {}
        self.models = models or {r.id: RobotModel(r) for r in cell.robots}
        self.whole: dict[str, Body] = {}  # name -> the body of a whole mesh (a link, the tool, an obstacle)
        self._exact = ExactCache()
        for r in cell.robots:
            m = self.models[r.id]
            for ln, mesh in m.link_meshes().items():
                name = robot_body(r.id, ln)
                self.whole[name] = shared_body(name, r.id, ln, mesh)
        self._q: dict[str, tuple] = {}
        self._poses: dict[str, dict[str, np.ndarray]] = {}
        self._link_bodies = {r.id: [(self.whole[f"{r.id}:{ln}"]) for ln in self.models[r.id].links] for r in cell.robots}
        for o in cell.obstacles:
            name = obstacle_body(o.id)
            self.whole[name] = shared_body(name, None, o.id, obstacle_mesh(o))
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
        self._anchor_starts = starts[:-1]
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
        self._memory: dict[tuple, Memory] = {}  # query key -> what its last search left
        self._geo: dict[tuple, tuple] = {}
        # Per query shape (own bodies, other bodies): index arrays and lists, built once (see _pairing).
        self._pairings: dict[tuple, _Pairing] = {}
        self._own: dict[tuple, list[Body]] = {}  # (robot, links) -> its bodies
        self._others: dict[str, tuple] = {}  # robot -> (enabled version, the other bodies)
        self._masks: dict[tuple, np.ndarray | None] = {}  # (robot, own links) -> _self_mask's answer
        # Derived from the poses, once per pose version, whichever search asks first: every whole body's poses
        # then (the memories' copy, one for every search at these poses), the motion since such a copy, and the
        # anchor tests of the containment step.
        self._snap: tuple | None = None  # (pose version, rotations, translations)
        self._moved: tuple | None = None  # (pose version, the copy (R0, t0), _motion(R0, t0), its list)
        self._anchored: tuple | None = None  # (pose version, anchors, anchor gaps, near)
        self._frames: dict[str, tuple] = {}  # robot -> (its poses, per chain joint its axis and origin as floats)
        self._rows: dict[str, np.ndarray] = {}  # robot -> its link bodies' rows in the pose arrays
        self._link_names: dict[str, list[str]] = {}  # robot -> its link bodies' names
        # Self-collision is sought within this distance only: the closest pair of a robot's own links
        # when it is nearer, else none (every own pair proven farther).
        self.self_horizon = self_horizon(cell.policy)
        for r in cell.robots:
            self.set_robot(r.id, r.program.waypoints[0].q)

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
        self._pose_ver += 1
        T = m.poses(qt)
        bodies = self._link_bodies[rid]
        rows = self._rows.get(rid)
        if rows is None:
            rows = self._rows[rid] = np.array([self._index[b.name] for b in bodies], dtype=np.intp)
        # every link's pose in one write (each body's _R/_t are views of these rows: Body.set_pose, for all at once)
        if bodies:
            P = np.array([T[b.link] for b in bodies])
            self._Rs[rows] = P[:, :3, :3]
            self._ts[rows] = P[:, :3, 3]
        for b in bodies:
            b.ver += 1
        self._q[rid] = qt
        self._poses[rid] = T
        self._frames.pop(rid, None)

    def robot_poses(self, rid: str) -> dict[str, np.ndarray]:
        """link2cell of every link of a robot (geometry or not) at the joints last set, e.g. for point velocities."""
        return self._poses[rid]

    def robot_frames(self, rid: str) -> tuple[dict[str, np.ndarray], list]:
        """A robot's RobotModel.frames at the joints last set (its poses, per chain joint its axis and origin in the
        cell frame, here as tuples of floats), worked out once per set of joints: for RobotModel.point_velocity."""
        f = self._frames.get(rid)
        if f is None:
            T = self._poses[rid]
            axes = [(None, None) if a is None else (tuple(a.tolist()), tuple(o.tolist()))
                    for a, o in self.models[rid].joint_axes(T)]
            f = self._frames[rid] = (T, axes)
        return f

    def set_obstacle(self, oid: str, T: np.ndarray) -> None:
        T = np.asarray(T, dtype=float)
        key = T.tobytes()
        if self._obstacle_pose.get(oid) == key:
            return  # unchanged: keep the cached answers
        self._obstacle_pose[oid] = key
        self._gen += 1
        self._pose_ver += 1
        self.whole[f"obstacle:{oid}"].set_pose(T)

    def set_enabled_robot(self, rid: str, on: bool) -> None:
        """Enable or disable every link of a robot (a robot whose joints are unknown is left out and reported)."""
        names = self._link_names.get(rid)
        if names is None:
            names = self._link_names[rid] = self._names(rid)
        for name in names:
            self.set_enabled(name, on)

    def set_enabled(self, name: str, on: bool) -> None:
        """Disable a body (e.g. an obstacle whose pose is unknown) so queries ignore it."""
        if self.enabled.get(name) != on:
            self._gen += 1
            self._enabled_ver += 1
        self.enabled[name] = on

    def others(self, rid: str) -> list[Body]:
        """Every enabled body not of robot ``rid`` (a list kept while no enabled flag changes: not to be changed)."""
        hit = self._others.get(rid)
        if hit is None or hit[0] != self._enabled_ver:
            hit = self._others[rid] = (self._enabled_ver, [b for n, b in self.whole.items() if b.robot != rid and self.enabled[n]])
        return hit[1]

    def own(self, rid: str, links=None) -> list[Body]:
        """The bodies of robot ``rid``'s links (all, or those of ``links``) in the model's order (a list kept for
        the next call: not to be changed)."""
        key = (rid, None if links is None else tuple(links))
        got = self._own.get(key)
        if got is not None:
            return got
        names = self._names(rid)
        if links is None:
            got = [self.whole[n] for n in names]
        else:
            have = set(self.models[rid].links)
            unknown = set(links) - have
            if unknown:
                raise KeyError(f"robot {rid} has no links {sorted(unknown)}")
            got = [self.whole[f"{rid}:{ln}"] for ln in self.models[rid].links if ln in set(links)]
        self._own[key] = got
        return got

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
        (with its first link among ``own``), or None when nothing is (kept: not to be changed)."""
        key = (rid, tuple(a.link for a in own))
        if key in self._masks:
            return self._masks[key]
        self._masks[key] = mask = self._make_self_mask(rid, own)
        return mask

    def _make_self_mask(self, rid: str, own: list[Body]) -> np.ndarray | None:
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
        pg = self._pairing(own, others)
        okey = pg.okey
        if mem is not None and mem.others == okey:
            mv, move = self._motion_since(mem.R, mem.t)  # move: per slot, for the pair-by-pair lookups
            da, db = mv[pg.own_slots], mv[pg.other_slots]
            init = mem.rows - da[:, None] - db[None, :]
            if max(da.max(), db.max()) > MOTION_REFRESH:
                np.maximum(init, self._bounds0(own, others), out=init)
            last = mem.learned
        else:
            move, last = None, Learned()
            init = self._bounds0(own, others)
        if mask is not None:
            init[~mask] = math.inf  # pairs that are not checked never come up
        rows = init.tolist()
        search = PairSearch(self._exact, last, move, stats, budget)
        inside = self._containment(own, others, mask, last.outside, search.learned.outside, move, stats, budget, pg)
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
                r = search.link_min(a, others, rows[i], math.inf if per_link else best)
            if r is not None and r.distance < best:
                best = r.distance
            out[i] = r
        learned = search.finish()
        # rows now hold every pair's best proven bound of this query
        R, t = self._snapshot()
        self._memory[ckey] = Memory(R, t, np.array(rows), okey, learned)
        return out

    def _pairing(self, own: list[Body], others: list[Body]) -> "_Pairing":
        """The index arrays and lists of a query shape (these own bodies against those others), built once."""
        key = (tuple(b.slot for b in own), tuple(b.slot for b in others))
        pg = self._pairings.get(key)
        if pg is None:
            ia = [self._index[b.name] for b in own]
            ib = [self._index[b.name] for b in others]
            pg = self._pairings[key] = _Pairing(
                okey=key[1], own_slots=np.array(key[0], dtype=np.intp), other_slots=np.array(key[1], dtype=np.intp),
                ia=ia, ib=ib, grid=np.ix_(ia, ib))
        return pg

    def _snapshot(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of every whole body's rotation and translation now, one pair per pose version (never changed:
        every memory of a search at these poses holds the same pair, so the motion since is worked out once)."""
        s = self._snap
        if s is None or s[0] != self._pose_ver:
            s = self._snap = (self._pose_ver, self._Rs.copy(), self._ts.copy())
        return s[1], s[2]

    def _motion_since(self, R0: np.ndarray, t0: np.ndarray) -> tuple[np.ndarray, list]:
        """_motion(R0, t0) and its list, computed once per pose version for the snapshot (R0, t0) (see _snapshot)."""
        m = self._moved
        if m is None or m[0] != self._pose_ver or m[1] is not R0 or m[2] is not t0:
            mv = self._motion(R0, t0)
            m = self._moved = (self._pose_ver, R0, t0, mv, mv.tolist())
        return m[3], m[4]

    def _containment(self, own: list[Body], others: list[Body], mask, carried: dict, outside: dict, move, stats: dict,
                     budget: Budget | None = None, pg: "_Pairing | None" = None) -> dict:
        """Own bodies inside a solid other body, or holding one inside them: {row: contact PairResult}.

        With a ``budget`` that runs out, a pair left untested cannot be ruled out: its row gets distance 0
        marked inexact.

        A point of A inside solid B means A and B share a point, whether their surfaces cross or A lies
        wholly inside B; so one vertex (the anchor) per body and direction decides it. An anchor outside
        B's bounding sphere (all pairs at once, from the pose arrays) or B's hull is outside B; how far
        outside its hull is a lower bound that, less the motion since, spares the test while it stays
        positive (``carried`` from the last query, ``outside`` collects this query's).
        """
        if pg is None:
            pg = self._pairing(own, others)
        anchors, gaps, near_all = self._anchor_tests()
        ia, ib = pg.ia, pg.ib
        near = near_all[pg.grid]
        if mask is not None:
            near &= mask
        hits: dict = {}
        for i, j in zip(*np.nonzero(near)):
            i, j = int(i), int(j)
            if i in hits:
                continue
            a, b = own[i], others[j]
            for x, y, d in ((a, b, gaps[ia[i], ib[j]]), (b, a, gaps[ib[j], ia[i]])):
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
                        hits[i] = unsettled(0.0, a, b)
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

    def _anchor_tests(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(every anchor in the cell frame, gaps, near) for every pair of whole bodies at the current poses, once per
        pose version: gaps[a, b] is the least |anchor - centre of b| - radius of b over body a's anchors; near[a, b]
        where an anchor of either lies within the bounding sphere of the other, and that other is solid."""
        c = self._anchored
        if c is None or c[0] != self._pose_ver:
            src = self._anchor_of
            anchors = np.einsum("kij,kj->ki", self._Rs[src], self._anchor) + self._ts[src]
            centres = np.einsum("kij,kj->ki", self._Rs, self._centre) + self._ts
            D = np.sqrt(((anchors[:, None, :] - centres[None, :, :]) ** 2).sum(axis=2)) - self._radius[None, :]
            gaps = np.minimum.reduceat(D, self._anchor_starts, axis=0)
            inner = (gaps <= 1e-9) & self._solid[None, :]
            c = self._anchored = (self._pose_ver, anchors, gaps, inner | inner.T)
        return c[1], c[2], c[3]

    @staticmethod
    def _outside(p: np.ndarray, b: Body) -> float:
        """A positive lower bound of the distance from cell-frame point ``p`` to solid ``b`` when ``p`` is outside it,
        else 0.0 (inside, or on its surface)."""
        q = b._R.T @ (p - b._t)
        gap = float((b.hull_n @ q - b.hull_d).max())  # each face plane's excess is a lower bound of the distance
        if gap > 1e-9:
            return gap
        if b.convex or winding(b.mesh, q) > 0.5:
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


@dataclass(slots=True)
class _Pairing:
    """A query shape's indices: its own bodies' and the other bodies' slots, and their rows in the pose arrays."""

    okey: tuple  # the other bodies' slots (a memory is reused for the same ones)
    own_slots: np.ndarray
    other_slots: np.ndarray
    ia: list  # own bodies' rows
    ib: list  # other bodies' rows
    grid: tuple  # np.ix_(ia, ib)


def _settle(res: QueryResult, results) -> None:
    """A query's exact flag and gap from its per-link results (every link's true minimum is at most its upper bound)."""
    if all(r.exact for r in results):
        return
    res.exact = False
    res.gap = max(min(r.distance + r.gap for r in results) - res.distance, 0.0)


def reference_min(a: Body, others: list[Body]) -> PairResult:
    """The reference minimum of ``a`` over ``others``: python-fcl's BVH distance of each pair, 0 where a vertex of
    one lies inside the other's solid (winding number)."""
    best = None
    for b in others:
        d, p, q = reference_pair(a, b)
        for x, y in ((a, b), (b, a)):
            if d > 0.0 and y.solid:
                for pw in x.anchor @ x._R.T + x._t:
                    if winding(y.mesh, y._R.T @ (pw - y._t)) > 0.5:
                        d, p, q = 0.0, pw, pw
                        break
        if best is None or d < best.distance:
            best = PairResult(d, b.name, tuple(map(float, p)), tuple(map(float, q)))
    return best
