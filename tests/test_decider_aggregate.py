"""Integration: `cellguard decider --aggregate`, the aggregator's step in the decider's process, over real Zenoh.

Fed the real worker step's reports, it publishes the Closest a separate aggregator would (judged against the pure
step fed the same reports), decides each one there, refuses what is bad on the reports' keys by name, and holds a
robot whose reports stop (its cycle incomplete at the aggregator's deadline)."""

from __future__ import annotations

import threading
import time

from msgspec.structs import replace

from conftest import TWO_ARM, keeping, wait_for
from protocol import keys
from protocol.messages import Closest, Override, encode
from services.aggregator.core import Aggregator
from services.aggregator.main import default_deadline_s
from services.common.cell import load_cell
from services.worker.core import Worker
from test_worker_aggregator import Q5, Q10, js


def test_the_decider_aggregates_decides_refuses_and_holds_a_robot_whose_reports_stop(spawn, router, zsession):
    cell = load_cell(str(TWO_ARM))
    got: dict[type, list] = {Closest: [], Override: []}
    lock = threading.Lock()

    subs = [zsession.declare_subscriber(keys.all_closest(cell.name), keeping(Closest, got[Closest], lock)),
            zsession.declare_subscriber(keys.all_overrides(cell.name), keeping(Override, got[Override], lock))]
    dec = spawn(["decider", TWO_ARM, "--aggregate", "--connect", router], name="decider", ready=True)
    dec.wait_output("aggregating the workers' reports here")
    # the test's reports go straight to the decider (not by way of the router, which could put them out of order)
    wait_for(lambda: list(zsession.info.peers_zid()), "a direct link between the test's session and the decider")
    wait_for(lambda: [r for r in zsession.liveliness().get(keys.all_alive(cell.name)) if "/alive/aggregator/" in str(r.ok.key_expr)],
             "the aggregator's liveliness token")
    workers = {r: Worker(cell, r) for r in ("ur5", "ur10")}
    pure = Aggregator(cell, int(default_deadline_s(cell) * 1e9))
    expected = {}

    def report(rid: str, c: int):
        for s in (js(cell, "ur5", c, Q5), js(cell, "ur10", c, Q10)):
            workers[rid].on_joints(s)
        return workers[rid].compute()

    # made beforehand, so that they go out a cycle apart (a robot silent for the aggregator's deadline is incomplete)
    reports = {c: [report(rid, c) for rid in ("ur5", "ur10")] for c in range(1, 6)}
    reports |= {c: [report("ur10", c)] for c in range(7, 12)}

    def cycle(c: int):
        now = time.time_ns()  # fresh stamps: the decider holds on joints older than the cell's max_pose_age_s
        for rep in reports[c]:
            rep = replace(rep, stamp_ns=now)
            zsession.put(keys.distance(cell.name, rep.robot, rep.shard), encode(rep))
            for cl in pure.on_report(rep, now)[0]:
                expected[(cl.robot, cl.cycle)] = cl

    try:
        for c in range(1, 6):
            cycle(c)
            time.sleep(1.0 / cell.rate_hz)

        def have(cls, n):
            with lock:
                return len(got[cls]) >= n

        wait_for(lambda: have(Closest, 10) and have(Override, 10), "a Closest and an Override per robot and cycle")
        with lock:
            closest = {(m.robot, m.cycle): m for m in got[Closest]}
            overrides = {k: [o for o in got[Override] if (o.robot, o.cycle) == k] for k in expected}
        assert set(closest) == set(expected) == {(r, c) for r in ("ur5", "ur10") for c in range(1, 6)}
        for k, m in expected.items():  # what the pure aggregator makes of the same reports, field for field
            assert encode(closest[k]) == encode(m), k
            assert closest[k].complete and closest[k].distance > cell.policy.d_min
            # decided there on that Closest (a deadline HOLD of the same cycle may follow on a loaded machine)
            assert any(o.distance == m.distance and not o.hold and o.value > 0 for o in overrides[k]), (k, overrides[k])
        # bad input on the reports' keys: refused by name, the loop goes on
        zsession.put(keys.distance(cell.name, "ur5", "0of1"), b"\x00not a report")
        zsession.put(keys.distance(cell.name, "ur10", "0of1"), encode(report("ur5", 6)))  # ur5's, on ur10's key
        dec.wait_output("malformed")
        dec.wait_output("report of ur5/0of1 on the key of ur10/0of1")
        # the UR5's reports stop: its cycle goes out incomplete at the deadline, and the robot is held on it
        for c in range(7, 12):
            cycle(c)
            time.sleep(1.0 / cell.rate_hz)

        def ur5_held():
            with lock:
                return [o for o in got[Override] if o.robot == "ur5" and o.hold and o.reason == "incomplete"]

        wait_for(ur5_held, "the UR5 held for its incomplete cycle")
        with lock:
            inc = [m for m in got[Closest] if m.robot == "ur5" and not m.complete]
            ur10 = [o for o in got[Override] if o.robot == "ur10" and o.cycle >= 7]
        assert inc and all(m.distance == 0.0 and "0of1" in m.missing for m in inc), inc
        assert ur10 and any(not o.hold for o in ur10), ur10  # the other robot goes on
        assert dec.alive()
    finally:
        for s in subs:
            s.undeclare()
    assert dec.stop() == 0
