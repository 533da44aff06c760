"""The true minimum distance over every simulator tick, exactly, without computing every tick.

Between two configurations no point of a robot moves farther than sum_i |dq_i| * R_i, where
R_i bounds the distance of any point downstream of joint i from that joint (chain lengths
plus mesh radii). So a tick whose last exact distance minus the displacement since cannot go
below the running minimum is skipped; every other tick is computed with the exact engine.

A run's ticks are cut into contiguous pieces, each worked out on its own (its first tick computed, the
skipping as above within it) by a pool of processes, one per CPU: the minimum of the pieces' minima is
the minimum over every tick.
"""

from __future__ import annotations

import functools
import math
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from services.common.cell import Cell
from services.common.engine import Scene


def reach_bounds(scene: Scene, rid: str) -> np.ndarray:
    """R_i per actuated joint: an upper bound on |p - o_i| for every point p moved by joint i (RobotModel.joint_reach)."""
    return scene.models[rid].joint_reach()


def true_min_distances(cell: Cell, ticks: list[tuple[int, dict[str, tuple[float, ...]], dict[str, np.ndarray]]],
                       scene: Scene | None = None) -> tuple[dict[str, float], int, dict[str, float]]:
    """Per robot, the exact minimum over every tick of (stamp_ns, joints per robot, 4x4 pose per dynamic obstacle).

    Returns (minimum to anything else per robot, number of ticks computed exactly, minimum between the
    robot's own links per robot: inf when every own pair stayed beyond the engine's self horizon).
    """
    scene = scene or Scene(cell)
    R = {r.id: reach_bounds(scene, r.id) for r in cell.robots}
    obstacle_r = {o.id: float(np.max(np.linalg.norm(scene.whole[f"obstacle:{o.id}"].mesh.vertices, axis=1))) for o in cell.obstacles}
    best = {r.id: math.inf for r in cell.robots}
    best_self = {r.id: math.inf for r in cell.robots}
    horizon = scene.self_horizon
    last_d = {r.id: None for r in cell.robots}
    last_self = {r.id: None for r in cell.robots}
    moved = {r.id: 0.0 for r in cell.robots}
    computed = 0
    prev = None
    for stamp, joints, poses in ticks:
        if prev is not None:
            _, pj, pp = prev
            disp = {rid: float(np.abs(np.subtract(joints[rid], pj[rid])) @ R[rid]) for rid in joints if rid in pj}
            odisp = 0.0
            for oid, T in poses.items():
                if oid in pp:
                    P = pp[oid]
                    dtheta = _angle(P[:3, :3].T @ T[:3, :3])
                    odisp = max(odisp, float(np.linalg.norm(T[:3, 3] - P[:3, 3])) + dtheta * obstacle_r[oid])
            for rid in moved:
                # any pair involving this robot closes by at most its own and the fastest other's displacement
                # (two of its own links: its own twice)
                own = disp.get(rid, math.inf)
                others = max([disp.get(o, math.inf) for o in disp if o != rid] + [odisp, own])
                moved[rid] += own + others
        # once a robot's minimum is 0 (contact) nothing can lower it
            # own pairs are followed exactly below half the self horizon (beyond, a query only says "beyond")
        todo = [rid for rid in best if min(best[rid], best_self[rid]) > 0.0 and (
            last_d[rid] is None or last_d[rid] - moved[rid] <= best[rid]
            or last_self[rid] - moved[rid] <= min(best_self[rid], horizon / 2))]
        if todo:
            for rid, q in joints.items():
                scene.set_robot(rid, q)
            for oid, T in poses.items():
                scene.set_obstacle(oid, T)
            for rid in todo:
                res = scene.query(rid)
                d_self = res.self_pair[1].distance if res.self_pair is not None else horizon
                computed += 1
                last_d[rid], last_self[rid], moved[rid] = res.distance, d_self, 0.0
                best[rid] = min(best[rid], res.distance)
                if res.self_pair is not None:
                    best_self[rid] = min(best_self[rid], d_self)
        prev = (stamp, joints, poses)
    return best, computed, best_self


PIECES_PER_PROCESS = 4  # pieces of the run per process of the pool: a piece near a minimum costs more than one far
MIN_PIECE = 1000  # ticks: fewer than this per piece and the run is worked out in this process alone


def true_min_in_parallel(cell: Cell, ticks: list, processes: int | None = None) -> tuple[dict[str, float], int, dict[str, float]]:
    """``true_min_distances`` of every tick, the run cut into pieces for a pool of ``processes`` (default: the CPUs
    this process may use). Each process loads the cell from its file (``cell.path``) once; a cell that has no file
    (one fetched from the network) is worked out here alone."""
    n = len(os.sched_getaffinity(0)) if processes is None else processes
    pieces = min(n * PIECES_PER_PROCESS, len(ticks) // MIN_PIECE)
    if n <= 1 or pieces <= 1 or not os.path.isfile(cell.path):
        return true_min_distances(cell, ticks)
    bounds = np.linspace(0, len(ticks), pieces + 1).astype(int)
    chunks = [ticks[a:b] for a, b in zip(bounds, bounds[1:])]
    # spawned, not forked: the caller may hold threads (Zenoh's) that a forked child would inherit mid-work
    with ProcessPoolExecutor(n, mp_context=multiprocessing.get_context("spawn")) as pool:
        parts = list(pool.map(_piece_min, [str(cell.path)] * len(chunks), chunks))
    best = {r.id: min(p[0][r.id] for p in parts) for r in cell.robots}
    best_self = {r.id: min(p[2][r.id] for p in parts) for r in cell.robots}
    return best, sum(p[1] for p in parts), best_self


@functools.cache
def _scene_of(path: str) -> tuple[Cell, Scene]:
    from services.common.cell import load_cell

    cell = load_cell(path)
    return cell, Scene(cell)


def _piece_min(path: str, ticks: list):
    cell, scene = _scene_of(path)
    return true_min_distances(cell, ticks, scene)


def _angle(R: np.ndarray) -> float:
    c = (float(np.trace(R)) - 1.0) / 2.0
    return math.acos(max(-1.0, min(1.0, c)))
