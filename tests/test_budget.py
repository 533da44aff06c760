"""The anytime engine: a query whose time budget runs out reports a proven lower bound, marked inexact, and
everything downstream (worker, aggregator, decider, replay --check) acts on it safely.

Time is an input: every budget here runs on a fake clock that advances one step per look at it, so
"the budget runs out after N steps" is exact and repeatable; nothing here measures time.
"""

from __future__ import annotations

import dataclasses
import itertools

import msgspec
import numpy as np
import pytest

import factories
from conftest import PANEL, ROOT, TWO_ARM
from protocol.messages import Closest, DistanceReport, SelfPair, decode, encode
from services.aggregator.core import Aggregator
from services.common.cell import CellError, load_cell, parse_cell, query_budget_ns
from services.common.engine import Budget, Scene
from services.common.program import trajectory
from services.decider.core import Decider
from services.replay.check import Mismatch, _bound_report
from services.worker.core import Worker

TOL = 1e-9
MS = 1_000_000


def steps(n: int) -> Budget:
    """A budget that runs out at the n-th look at its clock (n = 0: spent before the query starts)."""
    c = itertools.count()
    return Budget(lambda: next(c), n)


def stepper():
    """A clock (ns) for Worker.compute: one ns per look."""
    c = itertools.count()
    return lambda: next(c)


@pytest.fixture(scope="module")
def cycles(two_arm):
    """Consecutive 100 Hz cycles of both programs through the approach, the contact and the parting of the arms."""
    trajs = {r.id: trajectory(r) for r in two_arm.robots}
    return [{r.id: trajs[r.id].position(t) for r in two_arm.robots} for t in np.arange(3.4, 4.8, 0.01)]


def assert_bound(res, ref, fresh):
    """``res`` never above the exhaustive minima (``ref``) nor a fresh scene's exact answer; exact parts equal them."""
    for ln, r in ref.links.items():
        g = res.links[ln]
        assert 0.0 <= g.distance <= r.distance + TOL and g.distance <= fresh.links[ln].distance + TOL, (ln, g, r)
        assert g.gap >= 0.0
        assert g.distance + g.gap >= r.distance - TOL, (ln, g, r)  # the gap reaches the true value
        if g.exact:
            assert abs(g.distance - r.distance) <= TOL and g.gap == 0.0, (ln, g, r)
    assert res.distance <= ref.distance + TOL and res.distance + res.gap >= ref.distance - TOL
    assert res.exact == (all(g.exact for g in res.links.values()) and (res.self_pair is None or res.self_pair[1].exact))
    if res.exact:
        assert res.gap == 0.0 and abs(res.distance - ref.distance) <= TOL
    if res.self_pair is not None and fresh.self_pair is not None:
        assert res.self_pair[1].distance <= fresh.self_pair[1].distance + TOL


def test_an_exhausted_budget_reports_a_bound_never_above_the_exact_distance(two_arm, cycles):
    scene = Scene(two_arm)  # carries its bounds from cycle to cycle, as a worker's does
    exact_scene = Scene(two_arm)  # the same cycles, never cut
    inexact = exact = 0
    for k, q in enumerate(cycles):
        for rid, qq in q.items():
            scene.set_robot(rid, qq)
            exact_scene.set_robot(rid, qq)
        for r in two_arm.robots:
            res = scene.query(r.id, budget=steps((k * 7) % 160))
            fresh = exact_scene.query(r.id)
            ref = scene.exhaustive(r.id) if k % 10 == 0 else fresh
            assert_bound(res, ref, fresh)
            inexact += not res.exact
            exact += res.exact
    assert inexact > 50 and exact > 5  # both kinds came up


def test_every_cut_of_one_query_is_a_bound(two_arm, cycles):
    """One near-miss query, cut after 0, 1, 2, ... steps until it completes: each answer is a proven lower bound
    naming the pair it comes from, and the last is the exact one."""
    q = cycles[len(cycles) // 2]
    ref_scene = Scene(two_arm)
    for rid, qq in q.items():
        ref_scene.set_robot(rid, qq)
    for r in two_arm.robots:
        ref = ref_scene.exhaustive(r.id)
        fresh = ref_scene.query(r.id)
        scene = Scene(two_arm)
        for rid, qq in q.items():
            scene.set_robot(rid, qq)
        n = 0
        while True:
            scene.forget()  # cold, every time: the cut alone decides the answer
            res = scene.query(r.id, budget=steps(n))
            assert_bound(res, ref, fresh)
            if res.exact:
                break
            link = res.links[res.link]
            assert link.other == res.other and res.other in scene.whole  # the other body the bound came from
            n += 1
            assert n < 2000
        assert n > 3 and res.as_json() == fresh.as_json()


def test_a_spent_budget_still_answers_from_the_first_bounds(two_arm, cycles):
    scene = Scene(two_arm)
    for rid, qq in cycles[0].items():
        scene.set_robot(rid, qq)
    res = scene.query("ur10", budget=steps(0))
    ref = scene.exhaustive("ur10")
    assert not res.exact and res.stats["hull"] == 0 and res.stats["exact"] == 0  # nothing was computed
    assert all(not g.exact for g in res.links.values())
    fresh = Scene(two_arm)
    for rid, qq in cycles[0].items():
        fresh.set_robot(rid, qq)
    assert_bound(res, ref, fresh.query("ur10"))


def test_an_inexact_answer_is_not_kept_and_the_next_query_carries_on(two_arm, cycles):
    scene = Scene(two_arm)
    for rid, qq in cycles[40].items():
        scene.set_robot(rid, qq)
    cut = scene.query("ur5", budget=steps(5))
    assert not cut.exact
    again = scene.query("ur5")  # nothing moved: an exact answer is still computed, from the bounds kept
    assert again.exact and again is not cut
    assert scene.query("ur5") is again  # an exact one is kept


def test_containment_not_decided_in_time_is_contact(two_arm):
    """A link whose anchor sits inside a solid obstacle: an untested containment can only be bound by 0."""
    scene = Scene(two_arm)
    r = two_arm.robot("ur5")
    scene.set_robot("ur5", r.program.waypoints[0].q)
    T = np.eye(4)
    T[:3, 3] = scene.robot_poses("ur5")["forearm_link"][:3, 3]
    scene.set_obstacle("block", T)  # the block swallows the forearm's origin
    exact = scene.query("ur5")
    assert exact.distance == 0.0 and exact.exact
    scene.forget()
    cut = scene.query("ur5", budget=steps(0))
    assert cut.distance == 0.0 and not cut.exact and cut.stats["inside"] == 0
    assert all(g.distance <= exact.links[ln].distance + TOL for ln, g in cut.links.items())


def test_the_self_search_can_end_on_a_bound():
    """tests/data/fold.yaml brings a UR10's torch to its own upper arm: cut anywhere, the self pair reported is a
    bound of the exact one, and some cuts fall in the self search (the world search done, the own pairs not)."""
    cell = load_cell(ROOT / "tests" / "data" / "fold.yaml")
    rid = cell.robots[0].id
    traj = trajectory(cell.robots[0])
    scene = Scene(cell)
    seen = checked = 0
    for tau in np.linspace(0.0, traj.duration, 16):
        scene.set_robot(rid, traj.position(tau))
        scene.forget()
        fresh = scene.query(rid)
        if fresh.self_pair is None:
            continue
        ex = scene.exhaustive(rid).self_pair[1].distance
        checked += 1
        for n in range(0, 300, 3):
            scene.forget()
            res = scene.query(rid, budget=steps(n))
            if res.self_pair is not None:
                s = res.self_pair[1]
                assert s.distance <= ex + TOL and s.distance + s.gap >= ex - TOL
                if not s.exact:
                    assert not res.exact
                    seen += all(g.exact for g in res.links.values())
            if res.exact:
                assert res.self_pair is not None and abs(res.self_pair[1].distance - ex) <= TOL
                break
    assert checked > 2 and seen > 0


# ----------------------------------------------------------------------------- the cell's budget


def test_the_budget_defaults_to_a_share_of_the_period_and_can_be_set(two_arm):
    assert query_budget_ns(two_arm) == 4 * MS  # 40 % of 10 ms
    assert query_budget_ns(dataclasses.replace(two_arm, rate_hz=250.0)) == 1_600_000
    text = open(TWO_ARM).read().replace("policy:\n", "policy:\n  budget_ms: 2.5\n", 1)
    assert "budget_ms" in text
    cell = parse_cell(text, TWO_ARM, ROOT / "cells")
    assert query_budget_ns(cell) == 2_500_000


@pytest.mark.parametrize("value, problem", [("0", "must be > 0"), ("-1", "must be > 0"), ("fast", "expected a number"),
                                            ("12", "more than the cycle period (10 ms at rate_hz 100)")])
def test_a_bad_budget_is_an_error_naming_it(value, problem):
    text = open(TWO_ARM).read().replace("policy:\n", f"policy:\n  budget_ms: {value}\n", 1)
    with pytest.raises(CellError, match=r"policy\.budget_ms") as e:
        parse_cell(text, TWO_ARM, ROOT / "cells")
    assert problem in str(e.value)


# ----------------------------------------------------------------------------- downstream


def _js(cell, robot, cycle, q, qd):
    from protocol.messages import JointState

    return JointState(cell=cell.name, robot=robot, cycle=cycle, stamp_ns=10**12 + cycle * 10 * MS, received_ns=10**12 + cycle * 10 * MS,
                      positions=tuple(map(float, q)), velocities=tuple(map(float, qd)), override=1.0, state="RUN")


def _reports(cell, q, clock_steps: int | None):
    """The worker's report of each robot at joints ``q`` (ur5 moving toward the ur10), on a budget of ``clock_steps`` ns
    of a clock one ns per look (less than the worker's reserves: spent from the start; None: no budget)."""
    out = {}
    for r in cell.robots:
        w = Worker(cell, r.id, scene=Scene(cell))
        w.budget_ns = clock_steps if clock_steps is not None else w.budget_ns
        for rr in cell.robots:
            qd = [0.3] + [0.0] * (len(q[rr.id]) - 1) if rr.id == "ur5" else [0.0] * len(q[rr.id])
            w.on_joints(_js(cell, rr.id, 7, q[rr.id], qd))
        out[r.id] = w.compute(stepper()) if clock_steps is not None else w.compute()
    return out


def test_the_worker_reports_the_bound_and_the_wire_carries_it(two_arm, cycles):
    q = cycles[len(cycles) // 2]
    exact = _reports(two_arm, q, None)
    cut = _reports(two_arm, q, 4)
    for rid, rep in cut.items():
        assert not rep.exact and rep.gap >= 0.0
        assert rep.distance <= exact[rid].distance + TOL <= rep.distance + rep.gap + 2 * TOL
        for ln, v in rep.links.items():
            assert v.distance <= exact[rid].links[ln].distance + TOL
        back = decode(encode(rep), DistanceReport)
        assert back == rep and back.exact is False
        # replay --check takes it as a bound of the exact report it recomputes ...
        _bound_report("k", rep, exact[rid])
        # ... and refuses a "bound" above the exact value
        with pytest.raises(Mismatch, match="above the exact"):
            _bound_report("k", msgspec.structs.replace(rep, distance=exact[rid].distance + 1e-3), exact[rid])
    # a report of the previous version, without the fields, decodes as exact
    raw = msgspec.json.decode(encode(exact["ur5"]))
    del raw["exact"], raw["gap"]
    assert decode(msgspec.json.encode(raw), DistanceReport).exact is True


def test_the_aggregator_passes_the_bound_on_with_a_conservative_approach(two_arm, cycles):
    q = cycles[len(cycles) // 2]
    rep = _reports(two_arm, q, 4)["ur5"]
    agg = Aggregator(two_arm, deadline_ns=10 * MS)
    (c,), _ = agg.on_report(rep, 10**12)
    assert isinstance(c, Closest) and c.complete and not c.exact and c.gap == rep.gap and c.distance == rep.distance
    rel = np.linalg.norm(np.array(rep.point_velocity) - np.array(rep.other_velocity))
    assert c.approach_speed == pytest.approx(rel)  # no separation direction from a bound: all of it counts as closing
    exact = _reports(two_arm, q, None)["ur5"]
    (e,), _ = Aggregator(two_arm, deadline_ns=10 * MS).on_report(exact, 10**12)
    assert e.exact and e.gap == 0.0


def _fold_cut_in_the_self_search():
    """tests/data/fold.yaml's UR10 folding in, 2.4 s along (torch ~2 cm from its upper arm, the post ~2 m off), on
    the worker's budget: its exact report, and a report whose budget ran out in the own pairs' search only."""
    cell = load_cell(ROOT / "tests" / "data" / "fold.yaml")
    r = cell.robots[0]
    traj = trajectory(r)
    js = _js(cell, r.id, 7, traj.position(2.4), traj.velocity(2.4))

    def report(budget_ns):
        w = Worker(cell, r.id, scene=Scene(cell))
        w.on_joints(js)
        if budget_ns is None:
            return w.compute()
        w.budget_ns = budget_ns
        clock = itertools.count(0, 1000)  # one us per look
        return w.compute(lambda: next(clock))

    for budget_ns in range(60_000, 400_000, 4_000):
        cut = report(budget_ns)
        if cut.exact and cut.self_pair is not None and not cut.self_pair.exact:
            return cell, report(None), cut
    raise AssertionError("no budget cut the fold's own-pair search alone")


def test_a_cut_in_the_own_pairs_search_leaves_the_world_answer_exact_and_its_direction():
    """The own pairs' search ran out, the world search did not: the report's distance, witness points and velocities
    are the exact ones (exact true), only self_pair is a bound (its own exact false); the aggregator keeps the world
    pair's separation direction, so its approach speed is the signed one of the exact report (receding: negative),
    not the full relative speed a bound gets."""
    cell, exact, cut = _fold_cut_in_the_self_search()
    assert exact.all_exact and not cut.all_exact and cut.gap == 0.0
    assert abs(cut.distance - exact.distance) <= TOL and (cut.link, cut.other) == (exact.link, exact.other)
    assert cut.point_velocity == exact.point_velocity and cut.other_velocity == exact.other_velocity
    assert cut.self_pair.distance <= exact.self_pair.distance + TOL and exact.self_pair.exact
    assert decode(encode(cut), DistanceReport).self_pair.exact is False
    (c,), _ = Aggregator(cell, deadline_ns=10 * MS).on_report(cut, 10**12)
    (e,), _ = Aggregator(cell, deadline_ns=10 * MS).on_report(exact, 10**12)
    assert c.exact and c.gap == 0.0 and not c.self_pair.exact and e.self_pair.exact
    assert c.approach_speed == pytest.approx(e.approach_speed, abs=1e-12)
    # the link moving straight away from the post at 0.2 m/s: receding on the cut report as on an exact one; a
    # world bound (exact false) would count all of it as closing
    n = np.array(cut.other_point) - np.array(cut.point)
    away = tuple(map(float, -0.2 * n / np.linalg.norm(n)))
    for rep, want in ((cut, -0.2), (msgspec.structs.replace(cut, exact=False), 0.2)):
        (c,), _ = Aggregator(cell, deadline_ns=10 * MS).on_report(msgspec.structs.replace(rep, point_velocity=away), 10**12)
        assert c.approach_speed == pytest.approx(want, abs=1e-9), (rep.exact, c.approach_speed)
    # replay --check: the world part recomputed the same, the own pair taken as a bound of the exact one
    from services.replay.check import _same_report, _self_pair_report

    _same_report("k", cut, exact)
    _self_pair_report("k", cut, exact)
    with pytest.raises(Mismatch, match="self pair bound recorded"):
        _self_pair_report("k", msgspec.structs.replace(cut, self_pair=msgspec.structs.replace(
            cut.self_pair, distance=exact.self_pair.distance + 1e-3)), exact)
    # an exact own pair must be recomputed the same
    with pytest.raises(Mismatch, match="self pair recorded"):
        _self_pair_report("k", msgspec.structs.replace(exact, self_pair=msgspec.structs.replace(
            exact.self_pair, distance=exact.self_pair.distance + 1e-3)), exact)


def test_an_own_pair_hold_latches_only_on_an_exact_own_pair(two_arm):
    """Held for its own links at s_d_min: latched when the own pair is exact, whatever the world pair; on an own-pair
    bound (its search cut) the HOLD ends with the next exact own pair above s_d_min, as a HOLD on any bound does;
    and a world distance below d_min latches though the own pair beside it is a bound."""
    p = two_arm.policy
    s_in = p.self_d_min + min(p.hysteresis, 0.005) / 4  # above s_d_min, inside its hysteresis

    def msg(cycle, d, own, own_exact=True):
        z = (0.0, 0.0, 0.0)
        sp = SelfPair(distance=own, link="forearm_link", other="ur5:tool", point=z, other_point=(0.0, own, 0.0), point_velocity=z,
                      other_velocity=z, exact=own_exact)
        return msgspec.structs.replace(_closest(two_arm, d, cycle, speed=0.0), self_pair=sp)

    for own_exact, released in ((False, True), (True, False)):
        dec = Decider(two_arm, start_ns=10**12)
        dec.on_closest(msg(0, 0.8, 0.2), 10**12 + 3 * MS)
        (h,) = dec.on_closest(msg(1, 0.8, p.self_d_min - 0.001, own_exact), 10**12 + 13 * MS)
        assert h.hold and h.reason == "hold" and h.cause == "ur5:tool", h
        (o,) = dec.on_closest(msg(2, 0.8, s_in), 10**12 + 23 * MS)
        assert o.hold != released, (own_exact, o)
    dec = Decider(two_arm, start_ns=10**12)
    dec.on_closest(msg(0, 0.8, 0.2), 10**12 + 3 * MS)
    (h,) = dec.on_closest(msg(1, p.d_min - 0.002, 0.1, own_exact=False), 10**12 + 13 * MS)
    assert h.hold
    (o,) = dec.on_closest(msg(2, p.d_min + p.hysteresis / 4, 0.1, own_exact=False), 10**12 + 23 * MS)
    assert o.hold and o.reason == "hold", o  # latched: the world distance was exact


def _closest(cell, d, cycle, exact=True, gap=0.0, speed=0.2):
    return factories.closest(d, speed, cycle=cycle, stamp_ns=10**12 + cycle * 10 * MS, cell=cell.name, exact=exact, gap=gap)


def test_the_decider_acts_on_a_bound_as_on_a_distance(two_arm):
    """A bound is decided on unchanged: the same override as an exact distance of that value, a HOLD at d_min."""
    p = two_arm.policy
    for d in (p.d_max + 0.1, (p.d_min + p.d_max) / 2, p.d_min + 0.01, p.d_min):
        got = []
        for exact in (True, False):
            dec = Decider(two_arm, start_ns=10**12)
            dec.on_closest(_closest(two_arm, p.d_max + 0.2, 0), 10**12 + 3 * MS)
            (o,) = dec.on_closest(_closest(two_arm, d, 1, exact=exact, gap=0.0 if exact else 0.05), 10**12 + 13 * MS)
            got.append(o)
        assert encode(got[0]) == encode(got[1]), (d, got)
        if d <= p.d_min:
            assert got[1].hold and got[1].value == 0.0
        elif d < p.d_max:
            assert got[1].value < 1.0 and got[1].reason == "warning"


def test_a_hold_begun_on_a_bound_ends_with_the_next_distance_above_d_min(two_arm):
    """Two robots a few cm apart, each held once on a cut query's bound below d_min: the next exact distances (2.5 cm,
    inside the hysteresis) release both, low and never faster than before; a HOLD begun on an exact distance at
    d_min stays latched there. (Latched on the bounds, the two waited for each other for good: seen in a loaded
    closed loop, both held 100 s at 2.5 cm.)"""
    p = two_arm.policy
    inside = p.d_min + p.hysteresis / 4  # above d_min, within its hysteresis
    for exact, released in ((False, True), (True, False)):
        dec = Decider(two_arm, start_ns=10**12)
        before = {}
        for rid, other in (("ur5", "ur10:tool"), ("ur10", "ur5:tool")):
            def c(d, cycle, ex=True):
                msg = _closest(two_arm, d, cycle, exact=ex, gap=0.0 if ex else 0.03, speed=0.01)
                return msgspec.structs.replace(msg, robot=rid, other=other)
            dec.on_closest(c(0.06, 0), 10**12 + 3 * MS)
            (w,) = dec.on_closest(c(0.05, 1), 10**12 + 13 * MS)
            before[rid] = w.value
            (h,) = dec.on_closest(c(p.d_min - 0.002 if exact else 0.0, 2, exact), 10**12 + 23 * MS)
            assert h.hold and h.reason == "hold" and h.value == 0.0
            if not exact:  # more bounds below d_min keep it held, whatever they say of the approach
                for k, speed in ((3, 0.0), (4, -0.01)):
                    msg = msgspec.structs.replace(_closest(two_arm, p.d_min - 0.001, k, exact=False, gap=0.03, speed=speed),
                                                  robot=rid, other=other)
                    (h,) = dec.on_closest(msg, 10**12 + (3 + 10 * k) * MS)
                    assert h.hold and h.value == 0.0, h
        for rid, other in (("ur5", "ur10:tool"), ("ur10", "ur5:tool")):
            outs = []
            for k in range(5, 10):  # standing: not approaching, the exact distance inside the hysteresis
                msg = msgspec.structs.replace(_closest(two_arm, inside, k, speed=0.0), robot=rid, other=other)
                outs += dec.on_closest(msg, 10**12 + (3 + 10 * k) * MS)
                assert outs[-1].hold != released, (exact, rid, k, outs[-1])
            o = outs[0]
            if released:  # at once, at no more than the restart value or what it ran at before the hold
                assert 0.0 < o.value <= min(before[rid], 0.1) + 1e-12 and o.reason == "receding", o
            else:
                assert o.reason == "hold" and o.cause == other


def test_the_panel_cell_cut_is_a_bound_too():
    cell = load_cell(PANEL)
    scene = Scene(cell)
    r = cell.robots[0]
    traj = trajectory(r)
    for k, tau in enumerate(np.linspace(0.0, traj.duration, 12)):
        scene.set_robot(r.id, traj.position(tau))
        res = scene.query(r.id, budget=steps(3 + k))
        ref = scene.exhaustive(r.id)
        assert_bound(res, ref, scene.query(r.id))


# ----------------------------------------------------------------------------- a real run on a tight budget


def test_a_run_on_a_tight_budget_replays_bit_for_bit_with_its_bounds_taken_as_given(tmp_path):
    """Every service as a process, the workers' budget far below what any query takes (the reports end on a
    bound): the trace re-decides bit for bit, each recorded bound no larger than the exact value recomputed."""

    import yaml

    from conftest import cellguard, free_port

    for item in (ROOT / "cells").iterdir():
        (tmp_path / item.name).symlink_to(item)
    doc = yaml.safe_load((ROOT / "cells" / "two_arm.yaml").read_text())
    doc["policy"]["budget_ms"] = 0.01  # 10 us: less than any query takes (FK alone takes more), on any machine
    cell = tmp_path / "tight.yaml"
    cell.write_text(yaml.safe_dump(doc, sort_keys=False))
    trace = tmp_path / "tight.mcap"
    run = cellguard("run", cell, "--duration", "4", "--record", trace, "--json", "--listen", f"tcp/127.0.0.1:{free_port()}")
    assert run.returncode == 0, run.stderr[-3000:]
    from services.replay.check import _load

    reports = [m for _, k, _, m in _load(str(trace)) if k.kind == "distance"]
    assert len(reports) > 100 and sum(not r.exact for r in reports) > 20
    out = cellguard("replay", trace, "--check")
    assert out.returncode == 0, out.stderr[-3000:]
    assert "recomputed and equal" in out.stdout and "ended on a bound" in out.stdout, out.stdout
