"""Benchmark: the exact engine vs the exhaustive python-fcl loop on a cell's program timeline.

Prints, per robot, the median and p99 time of one whole query (all its links against
everything else, after FK of every robot) for the engine and for the exhaustive loop, and
the worst difference between the two answers (must be <= 1e-9 m). The instants are
consecutive cycles at the cell's rate (or --rate), as a worker sees them: the engine carries
what it learned in one cycle into the next. Each robot gets its own Scene, as each robot's
worker process has: a scene shared between robots would let the second query of an instant
skip FK (unchanged joints keep their poses), which no worker sees.
usage: python bench/bench_engine.py [CELL] [--rate HZ] [--exhaustive-every K]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from services.common.cell import load_cell  # noqa: E402
from services.common.engine import Scene  # noqa: E402
from services.common.program import motion_pose, trajectory  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("cell", nargs="?", default=str(Path(__file__).resolve().parent.parent / "cells" / "two_arm.yaml"))
    ap.add_argument("--rate", type=float, help="cycles per second along the program timeline (default: the cell's rate)")
    ap.add_argument("--exhaustive-every", type=int, default=10, help="run the exhaustive loop on every K-th cycle")
    a = ap.parse_args()
    cell = load_cell(a.cell)
    scenes = {r.id: Scene(cell) for r in cell.robots}
    trajs = {r.id: trajectory(r) for r in cell.robots}
    span = max(t.duration for t in trajs.values())
    rate = a.rate or cell.rate_hz
    taus = np.arange(0.0, span, 1.0 / rate)
    a.samples = len(taus)
    fast = {r.id: [] for r in cell.robots}
    slow = {r.id: [] for r in cell.robots}
    worst = 0.0
    stats = {r.id: {"hull": 0, "certified": 0, "exact": 0, "pairs": 0} for r in cell.robots}
    kept = {}  # (robot, cycle) -> per-link minima, for the comparison after the timed pass

    def place(scene: Scene, tau: float) -> None:
        """Scripted obstacles at tau (not timed: a worker takes their poses apart from the joints)."""
        for o in cell.obstacles:
            if o.motion:
                scene.set_obstacle(o.id, motion_pose(o.motion, tau))

    def pose_robots(scene: Scene, tau: float) -> None:
        """The timed start of a query: FK of every robot (a worker gets all joints each cycle)."""
        for rr in cell.robots:
            scene.set_robot(rr.id, trajs[rr.id].position(tau))

    for k, tau in enumerate(taus):
        for r in cell.robots:
            scene = scenes[r.id]
            place(scene, tau)
            t0 = time.perf_counter()
            pose_robots(scene, tau)
            res = scene.query(r.id)
            fast[r.id].append(time.perf_counter() - t0)
            for key in stats[r.id]:
                stats[r.id][key] += res.stats.get(key, 0)
            if k % a.exhaustive_every == 0:
                kept[(r.id, k)] = {ln: pr.distance for ln, pr in res.links.items()}
    # the exhaustive loop afterwards, on its own scene, so that it does not disturb the timed cycles
    ref_scene = Scene(cell)
    for (rid, k), got in kept.items():
        place(ref_scene, taus[k])
        t0 = time.perf_counter()
        pose_robots(ref_scene, taus[k])
        ref = ref_scene.exhaustive(rid)
        slow[rid].append(time.perf_counter() - t0)
        for ln, pr in ref.links.items():
            worst = max(worst, abs(pr.distance - got[ln]))
    print(f"cell {cell.name}: {a.samples} consecutive cycles at {rate:g} Hz over {span:.2f} s of program")
    for r in cell.robots:
        f = np.array(fast[r.id]) * 1e3
        s = np.array(slow[r.id]) * 1e3
        n = a.samples
        st = stats[r.id]
        print(
            f"  {r.id:6s} engine median {np.median(f):.3f} ms  p99 {np.percentile(f, 99):.3f} ms | "
            f"exhaustive median {np.median(s):.2f} ms  p99 {np.percentile(s, 99):.2f} ms | "
            f"per query: {st['pairs'] / n:.0f} pairs, {st['hull'] / n:.1f} hull, {st['certified'] / n:.1f} certified, {st['exact'] / n:.2f} BVH"
        )
    print(f"  worst |engine - exhaustive| over all per-link minima: {worst:.3e} m")
    return 0 if worst <= 1e-9 else 1


if __name__ == "__main__":
    sys.exit(main())
