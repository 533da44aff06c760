"""The pair search: one link's closest pair among other bodies, best-first over proven lower bounds, anytime.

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

A pair whose certification fails is split on the side(s) whose hull witness is off its
surface (the other side's hull already touches its surface there) into the parts of its
bodies (services.common.parts), and every child pair starts from the parent's bound (a
child pair is at least as far as its parent pair). Leaves that still fail get the exact
BVH distance.

Anytime: a search may carry a Budget (a clock passed in and a deadline). The search is best-first
over bounds, so at every step the smallest bound still open is a proven lower bound of the link's
minimum; when the budget runs out between two steps, the search stops and reports that bound
(PairResult ``exact`` False, ``gap`` to the best exact candidate, the link's last upper bound plus
the motion since, or a vertex-to-vertex upper bound), never more than the true distance. What a
search proved is kept for the next query (Learned), exact values included as bounds.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field
from enum import IntEnum
from typing import NamedTuple

import numpy as np

from services.common.parts import Body, exact_pair, hull_bound, touching

CERT_TOL = 5e-10  # m: certified hull values are within this of the BVH distance
SURFACE_TOL = 1e-10  # m: a hull witness point this close to the mesh is on its surface
PLAN_AGE = 8  # a pair is split from memory this many queries in a row before its hulls are asked again

# A worker's budget (Budget.for_cycle) ends its search this long before the deadline, for reporting the links not
# settled (about 75 us here), and starts no BVH distance (100-250 us for the small parts near contact) with less
# than BVH_RESERVE_NS left: the query then ends within its budget but for the rare longer step.
REPORT_RESERVE_NS = 80_000
BVH_RESERVE_NS = 150_000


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


class Stage(IntEnum):
    """How far a pair of the search has got; at equal bounds the earlier stage is taken first."""

    BOUND = 0  # a sphere or carried bound: its hulls are asked next (or a planned split taken)
    HULLS = 1  # its hulls asked: certify, split, or leave to the BVH distance (``hull`` None: the hulls overlap)
    EXACT = 2  # a leaf pair (or one no split helps): the BVH distance is next


class Entry(NamedTuple):
    """A pair on the search's heap, ordered by (bound, stage, tick)."""

    bound: float  # proven lower bound of the pair's distance
    stage: Stage
    tick: int  # push order, unique; a whole pair's is its column in the link's row of bounds
    a: Body  # the link or a part of it
    b: Body  # the other body or a part of it
    hull: tuple | None  # at HULLS: the hull witness (norm, p, q), or None when the hulls overlap


@dataclass(slots=True)
class Learned:
    """What a search proved, for the next query of the same key (by body slot; pair keys are (slot, slot))."""

    bounds: dict = field(default_factory=dict)  # pair -> proven lower bound (a whole pair's is in the row instead)
    plans: dict = field(default_factory=dict)  # pair -> (split a, split b, queries in a row split from memory)
    touching: dict = field(default_factory=dict)  # link slot -> the two parts whose triangles met
    outside: dict = field(default_factory=dict)  # (body, solid) -> how far outside the solid's hull its anchors are
    uppers: dict = field(default_factory=dict)  # link slot -> (upper bound of its minimum, the other body's slot)


@dataclass(slots=True)
class Memory:
    """A query key's last search: the poses it ran at, its whole-pair bounds and what it learned."""

    R: np.ndarray  # every whole body's rotation then
    t: np.ndarray  # and translation
    rows: np.ndarray  # own x others: each whole pair's best proven bound
    others: tuple  # the slots of the other bodies it ran against
    learned: Learned


class ExactCache:
    """BVH distances of pairs, reused while a pair's relative pose is bit-identical (e.g. a base link and a fixed
    obstacle); kept for a scene's lifetime."""

    def __init__(self):
        self._hits: dict[tuple[int, int], tuple] = {}

    def get(self, a: Body, b: Body, stats: dict):
        """The pair's BVH distance (d, p, q) when cached for this relative pose, else None."""
        hit = self._hits.get((id(a), id(b)))
        if hit is None or not np.array_equal(hit[0], _relative(a, b)):
            return None
        A = a.src
        stats["cached"] += 1
        _, d, pa, qa = hit
        return d, A._R @ pa + A._t, A._R @ qa + A._t

    def compute(self, a: Body, b: Body, stats: dict):
        """The pair's BVH distance (d, p, q), computed and kept for its relative pose (ask ``get`` first)."""
        A = a.src
        stats["exact"] += 1
        d, p, q = exact_pair(a, b)
        self._hits[(id(a), id(b))] = (_relative(a, b), d, A._R.T @ (p - A._t), A._R.T @ (q - A._t))
        return d, p, q


def _relative(a: Body, b: Body) -> np.ndarray:
    """b's whole body's pose in a's whole body's frame: rotation rows, then translation."""
    A, B = a.src, b.src
    return np.concatenate(((A._R.T @ B._R).ravel(), A._R.T @ (B._t - A._t)))


_SEARCH = object()  # PairSearch._bound_only: "search instead"
_entry = tuple.__new__  # _entry(Entry, fields): an Entry without the keyword handling of Entry(...)


def _never() -> bool:
    return False


class PairSearch:
    """One query's search over the pairs of one key's links, from what the last query of the key learned
    (``last``, its bounds less ``move``, how far each slot can have moved since; ``move`` None on a cold start).
    ``learned`` collects what this one proves; ``stats`` counts its steps."""

    def __init__(self, cache: ExactCache, last: Learned, move: list | None, stats: dict, budget: Budget | None):
        self.cache, self.last, self.move, self.stats, self.budget = cache, last, move, stats, budget
        self.learned = Learned()

    def link_min(self, link: Body, others: list[Body], row: list, limit: float = math.inf) -> PairResult | None:
        """``link``'s closest pair among ``others`` (see _search), or with the budget already spent its smallest
        whole-pair bound; then every whole pair's bound in ``row`` rises to what was found (each pair of the link is at
        least its minimum, or its proven bound, or with nothing found the limit), so the next query starts from this
        one's answer less the motion since."""
        r = _SEARCH
        if self.budget is not None and self.budget.spent:  # known spent (no look at the clock: the search looks first thing)
            r = self._bound_only(link, others, row, limit)
        if r is _SEARCH:
            r = self._search(link, others, row, limit)
        floor = r.distance if r is not None else limit
        if 0.0 < floor < math.inf:
            floor -= 1e-12 * (1.0 + floor)
            for j, x in enumerate(row):
                if x < floor:
                    row[j] = floor
        return r

    def finish(self) -> Learned:
        """What this query learned, with what the last one proved and this one did not get to when it was cut short."""
        if self.budget is not None and self.budget.spent and self.move is not None:
            carry_over(self.last, self.learned, self.move)
        return self.learned

    def _bound_only(self, link: Body, others: list[Body], row: list, limit: float):
        """No time left: the link's smallest whole-pair bound (carried from the last query, less the motion since),
        inexact, its points the two bodies' frame origins; _SEARCH when that pair has a planned split (the search
        takes those for free, to the parts' tighter bounds)."""
        move = self.move
        j = min(range(len(row)), key=row.__getitem__)
        bound = row[j]
        if bound >= limit:
            return None
        o = others[j]
        plan = self.last.plans.get((link.slot, o.slot))
        if plan is not None and plan[2] < PLAN_AGE:
            return _SEARCH
        self.stats["inexact"] += 1
        prev = self.last.uppers.get(link.slot)
        if prev is not None and move is not None:
            up, uo = prev[0] + move[link.slot] + move[prev[1]], prev[1]
        else:
            up, uo = upper_bound(link, o), o.slot
        self.learned.uppers[link.slot] = (up, uo)
        bound = max(bound, 0.0)
        return PairResult(bound, o.name, tuple(link._t.tolist()), tuple(o._t.tolist()), False, max(up - bound, 0.0))

    def _search(self, link: Body, others: list[Body], row: list, limit: float = math.inf) -> PairResult | None:
        # Best-first over bounds that only grow (Stage): sphere, hull support gap, then either a
        # certified hull value, a split into parts, or (leaves) the exact BVH distance. A pair
        # is refined only while its bound is the smallest left, so the work stops once the
        # best exact value is no worse than every remaining bound.
        # From the last query (``self.last``): each pair's proven lower bound, less how far each side
        # can have moved since (``self.move``), is a lower bound now too; and a pair whose hulls could
        # not be certified then is split again without asking its hulls (for at most PLAN_AGE queries
        # in a row). ``self.learned`` collects this query's.
        # A link that touched something last query (two parts whose triangles met) asks those two
        # parts first: still touching, 0 is its minimum and nothing else needs looking at.
        # Only pairs closer than ``limit`` are sought: None when there is none (pairs at inf never come up).
        # A budget that runs out stops the search before its next step: the smallest bound still open
        # is then the link's proven lower bound (every open pair's is at least it), reported inexact.
        last, learned, move, stats, budget, cache = self.last, self.learned, self.move, self.stats, self.budget, self.cache
        carried, plans = last.bounds, last.plans
        bounds, splits, touched, uppers = learned.bounds, learned.plans, learned.touching, learned.uppers
        push, pop = heapq.heappush, heapq.heappop
        best = limit
        found = None
        hint = last.touching.get(link.slot)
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
            push(heap, Entry(bound, Stage.BOUND, tick, x, y, None))
            tick += 1

        def split(a: Body, b: Body, bound: float, sa: bool, sb: bool, age: int) -> None:
            stats["split"] += 1
            splits[(a.slot, b.slot)] = (sa, sb, age)
            for x in a.children if sa else (a,):
                for y in b.children if sb else (b,):
                    add(x, y, bound)

        # whole pairs: their bounds (carried over or spheres) come in ``row``, which collects this query's. Of the
        # pairs at inf (never checked) one stands for all: the first to come up ends the search, as it alone does.
        heap = []
        spare = None
        for j, x in enumerate(row):
            if x < math.inf:
                heap.append(_entry(Entry, (x, Stage.BOUND, j, link, others[j], None)))
            elif spare is None:
                spare = j
        if spare is not None:
            heap.append(_entry(Entry, (row[spare], Stage.BOUND, spare, link, others[spare], None)))
        tick = whole = len(row)
        heapq.heapify(heap)
        while heap:
            if out():
                # Splits planned by earlier queries cost no geometry: take them, so the bound reported is the parts'
                # carried bounds rather than their whole pair's looser one (bounded by the size of the part trees).
                while heap and heap[0].stage == Stage.BOUND and heap[0].bound < best:
                    bound, _, _, a, b, _ = heap[0]
                    plan = plans.get((a.slot, b.slot))
                    if plan is None or plan[2] >= PLAN_AGE:
                        break
                    pop(heap)
                    split(a, b, bound, plan[0], plan[1], plan[2] + 1)
                bound, _, _, a, b, hull = heap[0] if heap else (math.inf, Stage.BOUND, 0, None, None, None)
                if bound < best:
                    stats["inexact"] += 1
                    if found is not None:
                        up, uo = found[0], found[2].src.slot
                    else:
                        # the last query's upper bound plus how far both bodies can have moved, or one vertex each
                        up, uo = upper_bound(link, b), b.src.slot
                        prev = last.uppers.get(link.slot)
                        if prev is not None and move is not None and prev[0] + move[link.slot] + move[prev[1]] < up:
                            up, uo = prev[0] + move[link.slot] + move[prev[1]], prev[1]
                    uppers[link.slot] = (up, uo)
                    return unsettled(bound, a, b, up, hull)
                break
            bound, stage, tick_of, a, b, hull = pop(heap)
            if bound >= best:
                break
            if stage == Stage.BOUND:
                plan = plans.get((a.slot, b.slot))
                if plan is not None and plan[2] < PLAN_AGE:
                    split(a, b, bound, plan[0], plan[1], plan[2] + 1)
                    continue
                stats["hull"] += 1
                lb, hull = hull_bound(a, b)
                if lb < bound:
                    lb = bound
                if tick_of < whole:
                    row[tick_of] = lb  # a whole pair: its tick is its column
                else:
                    bounds[(a.slot, b.slot)] = lb
                if lb < best:
                    push(heap, Entry(lb, Stage.HULLS, tick, a, b, hull))
                    tick += 1
                continue
            if stage == Stage.EXACT:
                got = cache.get(a, b, stats)
                if got is None:
                    if budget is not None and budget.bvh_ns and not budget.room(budget.bvh_ns):
                        push(heap, Entry(bound, stage, tick, a, b, hull))  # no time for it: the bound stays open
                        tick += 1
                        continue
                    got = cache.compute(a, b, stats)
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
                    push(heap, Entry(bound, Stage.EXACT, tick, a, b, None))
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
                push(heap, Entry(bound, Stage.EXACT, tick, a, b, None))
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


def carry_over(last: Learned, learned: Learned, move: list) -> None:
    """A query cut short keeps what the one before proved and it did not get to: every pair bound (and outside
    bound of a containment test) less the motion since, every split plan and touching pair, where it learned none
    of its own; so work done in a cycle is never lost, and cut queries converge over the next cycles."""
    for old, new in ((last.bounds, learned.bounds), (last.outside, learned.outside)):
        for key, c in old.items():
            if key not in new:
                c -= move[key[0]] + move[key[1]]
                if c > 0.0:
                    new[key] = c
    for old, new in ((last.plans, learned.plans), (last.touching, learned.touching)):
        for key, v in old.items():
            new.setdefault(key, v)
    for key, (u, o) in last.uppers.items():  # upper bounds grow by the motion
        if key not in learned.uppers:
            learned.uppers[key] = (u + move[key] + move[o], o)


def upper_bound(link: Body, other: Body) -> float:
    """An upper bound of the distance between two whole bodies: between one vertex of each (their first anchors)."""
    a, b = link.src, other.src
    d = (a._R @ a.anchor[0] + a._t) - (b._R @ b.anchor[0] + b._t)
    return float(math.sqrt(d @ d))


def unsettled(bound: float, a: Body, b: Body, upper: float | None = None, hull=None) -> PairResult:
    """A pair (a part of a link, a part of another body) left open when the budget ran out, at its lower bound.

    Its points are the hull witness points when the pair's hulls were asked, else the two parts'
    centres: points fixed to each body, for their velocities, not a closest pair.
    """
    bound = max(float(bound), 0.0)  # a carried bound less the motion since can fall below 0; no distance does
    if upper is None:
        upper = upper_bound(a, b)
    if hull is not None:
        p, q = hull[1], hull[2]
    else:
        p, q = a.R @ a.center + a.t, b.R @ b.center + b.t
    return PairResult(bound, b.name, tuple(map(float, p)), tuple(map(float, q)), False, max(float(upper) - bound, 0.0))
