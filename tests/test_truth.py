"""The run's true minimum distance over every simulator tick (services/launcher/truth.py): the ticks it skips never
hide a lower value, and the run cut into pieces for a pool of processes gives the minimum of the whole."""

import math

import numpy as np
import pytest
import yaml

from conftest import TWO_ARM, cell_of
from services.common.engine import Scene
from services.launcher import truth


def _ticks(n: int) -> list:
    """n ticks of both two_arm programs along their first segment, 10 ms of program apart (linear in joints)."""
    doc = yaml.safe_load(open(TWO_ARM).read())
    seg = {r["id"]: [np.array(w["q"]) for w in r["program"]["waypoints"][:2]] for r in doc["robots"]}
    return [(k, {rid: tuple(a + (k / n) * (b - a)) for rid, (a, b) in seg.items()}, {}) for k in range(n)]


@pytest.fixture(scope="module")
def brute():
    """Per robot, the minimum over every tick of the reference (every pair of whole meshes, nothing skipped)."""
    cell = cell_of(TWO_ARM)
    scene = Scene(cell)
    ticks = _ticks(24)
    other = {r.id: math.inf for r in cell.robots}
    own = {r.id: math.inf for r in cell.robots}
    for _, joints, _ in ticks:
        for rid, q in joints.items():
            scene.set_robot(rid, q)
        for rid in joints:
            ref = scene.exhaustive(rid)
            other[rid] = min(other[rid], ref.distance)
            own[rid] = min(own[rid], ref.self_pair[1].distance)
    return ticks, other, own, scene.self_horizon


def test_the_true_minimum_equals_every_tick_computed(brute):
    ticks, other, own, horizon = brute
    best, computed, best_self = truth.true_min_distances(cell_of(TWO_ARM), ticks)
    assert 0 < computed <= 2 * len(ticks)
    for rid in other:
        assert abs(best[rid] - other[rid]) <= 1e-9, (rid, best, other)
        assert own[rid] < horizon / 2 and abs(best_self[rid] - own[rid]) <= 1e-9, (rid, best_self, own)


def test_the_run_in_pieces_on_two_processes_gives_the_same_minimum(brute, monkeypatch):
    ticks, other, own, _ = brute
    monkeypatch.setattr(truth, "MIN_PIECE", 6)  # four pieces of 6 ticks, each begun afresh in a process of the pool
    best, computed, best_self = truth.true_min_in_parallel(cell_of(TWO_ARM), ticks, processes=2)
    assert computed <= 2 * len(ticks)
    for rid in other:
        assert abs(best[rid] - other[rid]) <= 1e-9 and abs(best_self[rid] - own[rid]) <= 1e-9, (rid, best, best_self)
    # one process, or too few ticks to cut: worked out here, the same
    assert truth.true_min_in_parallel(cell_of(TWO_ARM), ticks, processes=1)[0] == pytest.approx(best, abs=1e-9)
