"""Robots that share space never lock each other up: closed loops of timings made to meet, judged by the oracle."""

from pathlib import Path

import numpy as np
import pytest

from closedloop import TOL, exact_cycles, judge, last_joints_ns, overrides, run
from conftest import CELLS, TWO_ARM
from services.common.cell import load_cell
from services.decider.coordination import Coordinator
from services.common.program import trajectory


def two_arm_variant(tmp_path: Path, name: str, ur5_times=None, ur10_waypoints=None, extra: str = "") -> Path:
    """cells/two_arm.yaml with the UR5's waypoint times or the UR10's waypoints replaced (and ``extra`` appended
    to the obstacles), written to tmp_path."""
    text = Path(TWO_ARM).read_text().replace("mesh: meshes/", f"mesh: {CELLS}/meshes/")
    ur5, ur10 = text.split("  - id: ur10")
    if ur5_times:
        for old, new in zip((3.0, 4.0, 4.4, 6.6), ur5_times):
            assert f"t: {old}}}" in ur5
            ur5 = ur5.replace(f"t: {old}}}", f"t: {new}}}")
    if ur10_waypoints:
        head, _, rest = ur10.partition("      waypoints:\n")
        _, _, tail = rest.partition("obstacles:")
        ur10 = head + "      waypoints:\n" + "".join(f"        - {w}\n" for w in ur10_waypoints) + "obstacles:" + tail
    out = tmp_path / f"{name}.yaml"
    out.write_text((ur5 + "  - id: ur10" + ur10).replace("policy:", extra + "policy:"))
    return out


HEAD_ON = (0.5, 2.0, 2.4, 4.6)  # the UR5 arrives at the shared spot together with the UR10
UR10_LATE = ["{q: [2.2, -1.6, 1.4, -1.37, -1.57, 0.0]}", "{q: [2.2, -1.6, 1.4, -1.37, -1.57, 0.0], t: 3.5}",
             "{q: [0.416, -1.555, 2.085, -2.101, -1.57, 0.0], t: 5.5}", "{q: [0.416, -1.555, 2.085, -2.101, -1.57, 0.0], t: 7.5}",
             "{q: [2.2, -1.6, 1.4, -1.37, -1.57, 0.0], t: 9.5}"]


@pytest.mark.parametrize("kind", ["head_on", "ur10_late"])
def test_robots_that_meet_take_turns_finish_and_never_touch(tmp_path, kind):
    cell = two_arm_variant(tmp_path, kind, ur5_times=HEAD_ON) if kind == "head_on" else \
        two_arm_variant(tmp_path, kind, ur10_waypoints=UR10_LATE)
    c = load_cell(cell)
    # judged by the oracle from the trace: the run's own true minimum (--no-truth) is not needed
    s, err = run(cell, "--no-truth", record=tmp_path / "t.mcap", timeout=400)
    verdict = judge(cell, tmp_path / "t.mcap", c.policy.d_min - TOL, self_threshold=0.0)
    for rid, r in s["robots"].items():
        assert r["finished"], (rid, r)
        assert verdict[rid]["proven_above"], (rid, verdict[rid])
        # the cost of taking turns, reported beside the time alone at full speed
        assert r["nominal_time_s"] == pytest.approx(trajectory(c.robot(rid)).duration)
        assert r["program_time_s"] >= r["nominal_time_s"] - 0.05
    # one of them waited for the other, and said so; the first in cell order (the UR5) never waits
    yields = {rid: [o for o in overrides(tmp_path / "t.mcap", rid) if o["reason"] == "yield"] for rid in s["robots"]}
    assert yields["ur10"] and all(o["cause"] == "ur5" and o["hold"] for o in yields["ur10"])
    assert not yields["ur5"]
    assert s["robots"]["ur10"]["holds_why"].get("yielding to ur5", 0) > 0
    assert s["robots"]["ur10"]["held_s"] > 0.5


def test_priority_says_who_goes_first(tmp_path):
    cell = two_arm_variant(tmp_path, "ur10_first", ur5_times=HEAD_ON)
    cell.write_text(cell.read_text().replace("  - id: ur5\n", "  - id: ur5\n    priority: 1\n")
                    .replace("  - id: ur10\n", "  - id: ur10\n    priority: 0\n"))
    c = load_cell(cell)
    s, _ = run(cell, "--no-truth", record=tmp_path / "t.mcap", timeout=400)
    assert all(r["finished"] for r in s["robots"].values()), s
    assert not [o for o in overrides(tmp_path / "t.mcap", "ur10") if o["reason"] == "yield"]
    assert [o for o in overrides(tmp_path / "t.mcap", "ur5") if o["reason"] == "yield"]
    verdict = judge(cell, tmp_path / "t.mcap", c.policy.d_min - TOL, self_threshold=0.0)
    assert all(v["proven_above"] for v in verdict.values()), verdict


def test_a_path_blocked_by_a_static_obstacle_holds_at_d_min_and_says_so(tmp_path):
    # a post in the UR10's way to the shared spot: it stops at d_min and stays there, without creeping
    post = "  - {id: post, shape: cylinder, size: [0.05, 0.8], pose: {xyz: [0.98, -0.7, 0.4]}, dynamic: false}\n"
    cell = two_arm_variant(tmp_path, "blocked", extra=post)
    c = load_cell(cell)
    s, _ = run(cell, "--duration", "24", record=tmp_path / "t.mcap", timeout=400)
    r = s["robots"]["ur10"]
    assert not r["finished"] and r["waiting"] == "blocked by obstacle:post", r
    assert r["min_true_distance"] >= c.policy.d_min - TOL
    end = last_joints_ns(tmp_path / "t.mcap")  # the shutdown's overrides, with no data coming any more, are not judged here
    held = [o for o in overrides(tmp_path / "t.mcap", "ur10") if o["stamp_ns"] <= end]
    exact = exact_cycles(tmp_path / "t.mcap", "ur10")
    # The hold at d_min: an exact distance within the hysteresis of d_min, from where only a distance that grows
    # releases it. Before it, on a loaded machine, a hold may come and go on the late-data motion bound, or on a
    # query's proven lower bound (its budget ran out): both are below the true distance, so they hold early, never
    # late, and such a hold stays on (reason "hold", on exact distances far above d_min) while the robot brakes, to
    # be released when it stands still, clear of d_min by the hysteresis.
    band = c.policy.d_min + c.policy.hysteresis
    first = next(k for k, o in enumerate(held) if o["hold"] and o["reason"] == "hold" and o["cause"] == "obstacle:post"
                 and o["cycle"] in exact and o["distance"] <= band)
    after = held[first:]
    # held for good from there: no release, no creeping closer
    assert all(o["hold"] for o in after), [(o["reason"], o["cycle"]) for o in after if not o["hold"]][:5] + \
        [(o["reason"], o["cycle"], o["distance"], o["hold"], o["cycle"] in exact) for o in held[max(first - 8, 0):first + 12]]
    d = np.array([o["distance"] for o in after if o["cause"] == "obstacle:post" and o["cycle"] in exact])
    assert d.min() >= c.policy.d_min - TOL and d.max() - d.min() < 0.005
    verdict = judge(cell, tmp_path / "t.mcap", c.policy.d_min - TOL, self_threshold=0.0)
    assert all(v["proven_above"] for v in verdict.values()), verdict


def test_the_rule_never_has_two_robots_wait_for_each_other():
    """At every pair of progress values along the two programs, at most one of the two robots yields."""
    co = Coordinator(load_cell(TWO_ARM)).fresh()
    n5, n10 = len(co.paths["ur5"].q), len(co.paths["ur10"].q)
    both = []
    for i in range(0, n5, 3):
        for j in range(0, n10, 3):
            co.progress = {"ur5": i, "ur10": j}
            if co.yield_to("ur5") and co.yield_to("ur10"):
                both.append((i, j))
    assert not both


def _first_holding_segment(q_path: np.ndarray, moving, q, last: int, tol: float, loop: bool) -> int:
    """The progress rule stated plainly, one segment at a time from the one that led to ``last``: the first segment whose
    nearest point to q is within tol (counted from its end past its middle when it moves), never back; else a looping
    program back at its start, else unchanged."""
    n = len(q_path)
    if n == 1:
        return 0
    for k in range(max(last - 1, 0), n - 1):
        a, b = q_path[k], q_path[k + 1]
        d = b - a
        t = float(np.dot(q - a, d) / np.dot(d, d)) if np.dot(d, d) > 0 else 0.0
        t = min(max(t, 0.0), 1.0)
        if np.linalg.norm(a + t * d - q) <= tol:
            j = k + 1 if moving[k] and t > 0.5 else k
            return max(min(j, n - 1), last)
    if loop and np.linalg.norm(q_path[0] - q) <= tol:
        return 0
    return last


@pytest.mark.parametrize("cell_file", ["two_arm.yaml", "panel.yaml"])
def test_progress_along_the_path_follows_the_rule_step_by_step(cell_file):
    """The decider's progress tracking (a scalar look at the segments at the last progress, then a vectorised scan of the
    rest) against the rule computed segment by segment: along each program, with noise, jumps ahead and poses off it."""
    from services.decider.coordination import MATCH_TOL

    cell = load_cell(str(CELLS / cell_file))
    co = Coordinator(cell)
    rng = np.random.default_rng(5)
    checked = 0
    for rid, p in co.paths.items():
        last = 0
        for step in range(600):
            pick = rng.random()
            if pick < 0.7:  # along the path near the progress, within and beyond the tolerance
                i = min(last + int(rng.integers(0, 3)), len(p.q) - 1)
                q = p.q[i] + rng.normal(0.0, MATCH_TOL / 2, p.q.shape[1])
            elif pick < 0.85:  # far ahead on the path
                q = p.q[int(rng.integers(0, len(p.q)))] + rng.normal(0.0, MATCH_TOL / 4, p.q.shape[1])
            else:  # nowhere on it
                q = p.q[0] + rng.uniform(-1.0, 1.0, p.q.shape[1])
            want = _first_holding_segment(p.q, p.moving, q, last, MATCH_TOL, p.loop)
            got = co.observe(rid, q.tolist())
            assert got == want, (rid, step, last, got, want)
            last = got
            checked += 1
    assert checked == 600 * len(co.paths)
