"""Integration: real sim, gateway, workers and aggregator processes over loopback Zenoh."""

from __future__ import annotations

import time
from collections import defaultdict
from pathlib import Path

import msgspec
import numpy as np
import pytest
import yaml
import zenoh

from conftest import PANEL, TWO_ARM, WAIT, free_port, wait_for
from factories import override
from protocol import keys
from protocol.messages import CellJoints, Closest, DistanceReport, JointState, ObstaclePose, decode, encode
from services.common.cell import load_cell
from services.common.engine import Scene


class Watch:
    """Collects joints, reports and closest of a cell; optionally answers each cycle with override 1.0."""

    def __init__(self, zs, cell, passthrough=True):
        self.zs, self.cell = zs, cell
        self.joints = defaultdict(dict)  # cycle -> robot -> JointState
        self.reports = defaultdict(dict)  # (robot, cycle) -> shard -> report
        self.closest = defaultdict(list)  # robot -> [Closest]
        self.arrived = defaultdict(list)  # robot -> the test's monotonic time each Closest arrived
        self.pubs = {r.id: zs.declare_publisher(keys.override(cell.name, r.id)) for r in cell.robots}
        self.passthrough = passthrough
        self.subs = [
            zs.declare_subscriber(keys.joints(cell.name), self._joints),
            zs.declare_subscriber(keys.all_distances(cell.name), self._report),
            zs.declare_subscriber(keys.all_closest(cell.name), self._closest),
        ]

    def _joints(self, s):
        for m in decode(s.payload.to_bytes(), CellJoints).robots:
            self.joints[m.cycle][m.robot] = m
            if self.passthrough:
                self.pubs[m.robot].put(encode(override(m.robot, m.cycle, cell=m.cell, stamp_ns=time.time_ns(), distance=1.0)))

    def _report(self, s):
        m = decode(s.payload.to_bytes(), DistanceReport)
        self.reports[(m.robot, m.cycle)][m.shard] = m

    def _closest(self, s):
        m = decode(s.payload.to_bytes(), Closest)
        self.closest[m.robot].append(m)
        self.arrived[m.robot].append(time.monotonic())

    def wait(self, cond, timeout=WAIT, what="condition"):
        wait_for(cond, what, timeout)

    def kill_until_incomplete(self, proc, robot, timeout=WAIT) -> tuple[int, float]:
        """SIGKILL ``proc``, wait for an incomplete Closest of ``robot``: (how many it had before, seconds it took)."""
        proc.kill9()
        t_kill = time.monotonic()
        n = len(self.closest[robot])
        self.wait(lambda: any(not c.complete for c in self.closest[robot][n:]), timeout=timeout, what="incomplete after kill")
        return n, time.monotonic() - t_kill

    def close(self):
        for s in self.subs:
            s.undeclare()


def cell_copy(tmp_path, src, policy=None, **changes) -> Path:
    """The cell file ``src`` written to ``tmp_path`` with top-level ``changes`` and ``policy`` entries changed."""
    d = yaml.safe_load(Path(src).read_text())
    for r in d["robots"]:
        if r.get("tool"):
            r["tool"]["mesh"] = str(Path(src).parent / r["tool"]["mesh"])
    d.update(changes)
    d["policy"].update(policy or {})
    p = tmp_path / Path(src).name
    p.write_text(yaml.safe_dump(d))
    return p


def start_controller(spawn, router, cell_path, *extra):
    port = free_port()
    spawn(["sim", cell_path, "--port", port, "--truth", "--connect", router, *extra], name="sim", ready=True)
    spawn(["gateway", cell_path, "--controller", f"127.0.0.1:{port}", "--connect", router], name="gateway", ready=True)


def start_pipeline(spawn, router, cell_path, robots, aggregator=(), controller=()) -> dict:
    """One worker per robot, the aggregator, then the simulated controller and its gateway; the workers by robot."""
    workers = {rid: spawn(["worker", cell_path, "--robot", rid, "--connect", router], name=f"worker-{rid}", ready=True)
               for rid in robots}
    spawn(["aggregator", cell_path, *aggregator, "--connect", router], name="agg", ready=True)
    start_controller(spawn, router, cell_path, *controller)
    return workers


def test_workers_and_shards_give_the_engine_answer(spawn, router, zsession, tmp_path):
    # four workers, the aggregator, the simulator and the gateway on two cores: at 50 Hz each query has 15 ms, so that
    # most end exact even on a loaded machine (a cut one is checked as the bound it is)
    path = cell_copy(tmp_path, TWO_ARM, sharding={"ur10": 2}, rate_hz=50, policy={"budget_ms": 15.0})
    cell = load_cell(path)
    w = Watch(zsession, cell)
    try:
        for args in (["--robot", "ur5"], ["--robot", "ur10", "--shard", "0/2"], ["--robot", "ur10", "--shard", "1/2"],
                     ["--robot", "ur10", "--shard", "0/1"]):
            spawn(["worker", path, *args, "--connect", router], name="worker-" + "-".join(args[1:]).replace("/", "of"), ready=True)
        # four workers on two cores: give the shards time to line up on the same cycles
        spawn(["aggregator", path, "--deadline-ms", "30", "--connect", router], name="aggregator", ready=True)
        start_controller(spawn, router, path)
        w.wait(lambda: len(w.closest["ur5"]) > 300 and len(w.closest["ur10"]) > 300, what="closest of both robots")
        scene = Scene(cell)
        checked = cut = 0
        lagged = 0
        for (rid, cycle), shards in sorted(w.reports.items())[50::20]:
            # each report names the cycle of every robot's joints it used
            used = next(iter(shards.values())).inputs
            lagged += any(c != cycle for c in used.values())
            if set(used) != {"ur5", "ur10"} or any(c not in w.joints or r not in w.joints[c] for r, c in used.items()):
                continue
            for r, c in used.items():
                scene.set_robot(r, w.joints[c][r].positions)
            if any(rep.inputs != used for rep in shards.values()):
                continue  # shards of this cycle that saw different joints are not comparable to each other
            ref = scene.exhaustive(rid)
            inexact = [rep for rep in shards.values() if not rep.exact]
            for rep in inexact:
                # its time budget ran out (four workers on two cores): proven lower bounds, never above the truth
                assert all(v.distance <= ref.links[ln].distance + 1e-9 for ln, v in rep.links.items())
                cut += 1
            if inexact:
                continue
            if rid == "ur10" and {"0of2", "1of2", "0of1"} <= set(shards):
                # equal up to rounding: each worker's engine reaches a minimum by its own path (a certified hull
                # value or the BVH distance, from what it carried over from its own last cycles)
                merged = {**shards["0of2"].links, **shards["1of2"].links}
                whole = shards["0of1"].links
                assert set(merged) == set(whole)
                assert all(abs(v.distance - whole[k].distance) <= 1e-12 for k, v in merged.items())
                assert abs(min(shards["0of2"].distance, shards["1of2"].distance) - shards["0of1"].distance) <= 1e-12
            for rep in shards.values():
                for ln, v in rep.links.items():
                    assert abs(v.distance - ref.links[ln].distance) <= 1e-9
                checked += 1
        assert checked >= 10, (checked, cut)
        # the robots moved: the distances seen are not one constant
        assert np.ptp([c.distance for c in w.closest["ur5"]]) > 0.05
        complete = [c for c in w.closest["ur10"] if c.complete]
        missing = defaultdict(int)
        for c in w.closest["ur10"]:
            missing[c.missing] += 1
        assert len(complete) > 0.5 * len(w.closest["ur10"]), dict(missing)
        # the 0of1 worker is not a shard of this cell's ur10: the aggregator refused it, never merged it
        cycles = [c.cycle for c in w.closest["ur5"]]
        assert cycles == sorted(cycles) and len(set(cycles)) == len(cycles)
    finally:
        w.close()


def test_killing_a_worker_makes_its_robot_incomplete(spawn, router, zsession, two_arm):
    cell = two_arm
    w = Watch(zsession, cell)
    try:
        w5 = start_pipeline(spawn, router, TWO_ARM, ("ur5", "ur10"))["ur5"]
        w.wait(lambda: sum(c.complete for c in w.closest["ur5"]) > 50, what="complete closest")
        n, took = w.kill_until_incomplete(w5, "ur5")
        late = [c for c in w.closest["ur5"][n:] if not c.complete]
        assert late[0].missing == ("0of1",) and late[0].distance == 0.0
        assert took < 2.0
        # ur10 is still served
        m = len(w.closest["ur10"])
        w.wait(lambda: sum(c.complete for c in w.closest["ur10"][m:]) > 20, what="ur10 still complete")
    finally:
        w.close()


def test_killing_the_only_worker_of_a_one_robot_cell_makes_it_incomplete(spawn, router, zsession, panel):
    """Nothing else reports in the panel cell: the aggregator notices the silence itself, within its deadline."""
    cell = panel
    w = Watch(zsession, cell)
    try:
        worker = start_pipeline(spawn, router, PANEL, ("xarm7",), aggregator=("--deadline-ms", "100"))["xarm7"]
        # the clamp's pose comes from the simulator: complete cycles
        w.wait(lambda: sum(c.complete for c in w.closest["xarm7"]) > 30, what="complete closest")
        n, took = w.kill_until_incomplete(worker, "xarm7")
        assert took < 1.0
        late = [c for c in w.closest["xarm7"][n:] if not c.complete]
        last = max(c.cycle for c in w.closest["xarm7"][:n])
        assert late[0].missing == ("0of1",) and late[0].distance == 0.0 and late[0].cycle > last
        # once a deadline, not once a cycle: ten take about 0.9 s at 100 ms (a cycle is 4 ms), on a loaded machine more
        w.wait(lambda: sum(not c.complete for c in w.closest["xarm7"][n:]) >= 10, what="ten incomplete closest")
        late = [(c, t) for c, t in zip(w.closest["xarm7"][n:], w.arrived["xarm7"][n:]) if not c.complete][:10]
        assert late[-1][1] - late[0][1] >= 0.45, [t for _, t in late]
        assert [c.cycle for c, _ in late] == sorted({c.cycle for c, _ in late})
    finally:
        w.close()


def test_dynamic_obstacle_moving_toward_the_robot(spawn, router, zsession, panel):
    cell = panel
    w = Watch(zsession, cell, passthrough=False)  # no overrides: the gateway holds the arm still
    pub = zsession.declare_publisher(keys.obstacle_pose(cell.name, "clamp"))
    try:
        start_pipeline(spawn, router, PANEL, ("xarm7",), controller=("--no-obstacles",))
        w.wait(lambda: len(w.closest["xarm7"]) > 20, what="closest")
        # without a pose the clamp is unknown: incomplete
        assert not w.closest["xarm7"][-1].complete and "unknown:obstacle:clamp" in w.closest["xarm7"][-1].missing

        def sweep(y0, y1, vy, seconds=1.0):
            t0 = time.monotonic()
            seen = len(w.closest["xarm7"])
            while (t := time.monotonic() - t0) < seconds:
                y = y0 + (y1 - y0) * t / seconds
                pub.put(encode(ObstaclePose(cell="panel", obstacle="clamp", stamp_ns=time.time_ns(), position=(0.1, y, 0.55),
                                            velocity=(0.0, vy, 0.0))))
                time.sleep(0.005)
            return [c for c in w.closest["xarm7"][seen:] if c.complete and c.other == "obstacle:clamp"]

        # the arm is held at home, its torch hanging at y = -0.17; the clamp comes in along +y and leaves again
        toward = sweep(-0.6, -0.4, +0.2)
        away = sweep(-0.4, -0.6, -0.2)
        assert len(toward) > 20 and len(away) > 20
        assert toward[-1].distance < toward[0].distance and away[-1].distance > away[0].distance
        # along the separation direction: closing, then receding (the clamp's 0.2 m/s, less its slant to the torch);
        # a query that ran out of its budget in the world search has no direction and counts the whole relative
        # speed as closing (a world bound; one cut in the own pairs' search only keeps the world pair's direction)
        for sweep_, sign in ((toward, 1), (away, -1)):
            exact = [c.approach_speed for c in sweep_ if c.exact]
            assert len(exact) > 5 and sign * np.median(exact) > 0.05, (sign, exact)
            for c in sweep_:
                if not c.exact:
                    rel = np.linalg.norm(np.subtract(c.point_velocity, c.other_velocity))
                    assert c.approach_speed == pytest.approx(rel), c
        assert all(c.other_velocity[1] == pytest.approx(0.2) for c in toward)
    finally:
        w.close()


def test_worker_fetches_the_cell_from_the_network(spawn, tmp_path, two_arm):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    spawn(["router", "--listen", endpoint, "--cell", TWO_ARM], name="router-cell").wait_output("serving cell two_arm")
    cell = two_arm
    # run from another folder: nothing of cells/ is at hand, everything comes over Zenoh
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    w = spawn(["worker", "two_arm", "--cell-from-network", "--robot", "ur5", "--connect", endpoint], name="networker", cwd=elsewhere,
              env={"CELLGUARD_CACHE": str(tmp_path / "cache")})
    w.wait_ready()
    z = zenoh.open(__import__("services.common.zenoh_io", fromlist=["make_config"]).make_config(None, [endpoint], [], "peer"))
    got = []
    sub = z.declare_subscriber(keys.distance("two_arm", "ur5", "0of1"), lambda s: got.append(decode(s.payload.to_bytes(), DistanceReport)))
    cycle = 0

    def send():
        # a new cycle each time, until the worker's answer arrives (the first may go out before the routes are up)
        nonlocal cycle
        cycle += 1
        z.put(keys.joints("two_arm"), encode(CellJoints(cell="two_arm", cycle=cycle, robots=tuple(
            JointState(cell="two_arm", robot=r.id, cycle=cycle, stamp_ns=cycle, received_ns=cycle, positions=tuple(r.program.waypoints[0].q),
                       velocities=(0.0,) * 6, override=1.0, state="RUN") for r in cell.robots))))
        return got

    try:
        wait_for(send, "the worker's report", every=0.2)  # the spawn fixture shows the worker's log on a failure
        scene = Scene(cell)
        assert abs(got[0].distance - scene.exhaustive("ur5").distance) <= 1e-9
        # the tool meshes came with the bundle into the cache
        assert sorted(p.name for p in (tmp_path / "cache").rglob("*.stl")) == ["gripper.stl", "welding_torch.stl"]
    finally:
        sub.undeclare()
        z.close()


def test_a_worker_takes_each_robot_of_one_cell_joints_and_refuses_a_malformed_one(spawn, router, zsession, two_arm):
    """One CellJoints a cycle: the worker's report is the step's fed that cycle's JointStates one by one (as they came
    before, a sample each); a malformed CellJoints is refused as a whole, counted, and the worker goes on; a robot the
    cell does not have is refused on its own, the others of its message taken."""
    import json
    import re

    from services.worker.core import Worker

    cell = two_arm
    worker = spawn(["worker", TWO_ARM, "--robot", "ur5", "--connect", router], name="worker-ur5", ready=True)
    got: dict[int, DistanceReport] = {}
    sub = zsession.declare_subscriber(keys.distance("two_arm", "ur5", "0of1"),
                                      lambda s: (lambda m: got.__setitem__(m.cycle, m))(decode(s.payload.to_bytes(), DistanceReport)))
    rng = np.random.default_rng(3)
    jk = keys.joints("two_arm")

    def states(cycle, robots=cell.robots):
        # each robot near its first waypoint, moving: a different pose every cycle
        return tuple(JointState(cell="two_arm", robot=r.id, cycle=cycle, stamp_ns=cycle, received_ns=cycle,
                                positions=tuple(float(q) for q in np.array(r.program.waypoints[0].q) + rng.uniform(-0.05, 0.05, 6)),
                                velocities=tuple(float(v) for v in rng.uniform(-0.2, 0.2, 6)), override=1.0, state="RUN")
                     for r in robots)

    sent: dict[int, tuple[JointState, ...]] = {}
    cycle = 0

    def send(robots=cell.robots, again=False):
        nonlocal cycle
        cycle += 1
        # again: the last poses, on this cycle (a query cut by its budget carries on from its bounds and finishes)
        sent[cycle] = tuple(msgspec.structs.replace(js, cycle=cycle, stamp_ns=cycle, received_ns=cycle) for js in sent[cycle - 1]) \
            if again else states(cycle, robots)
        zsession.put(jk, encode(CellJoints(cell="two_arm", cycle=cycle, robots=sent[cycle])))
        return cycle

    try:
        wait_for(lambda: send() and got, "the worker's first report", every=0.2)  # the first may go out before the routes are up
        good = json.loads(encode(CellJoints(cell="two_arm", cycle=cycle + 1, robots=states(cycle + 1))))
        bad = [b"{not json", b"[]",
               json.dumps(good | {"robots": [good["robots"][0], good["robots"][0]]}),  # ur5 named twice
               json.dumps(good | {"robots": [good["robots"][0], good["robots"][1] | {"cycle": cycle + 2}]}),
               json.dumps(good | {"robots": [good["robots"][0] | {"cell": "elsewhere"}, good["robots"][1]]}),
               json.dumps(good | {"robots": [good["robots"][0] | {"schema_version": 3}, good["robots"][1]]}),
               json.dumps(good).replace('"positions": [', '"positions": [1e999, ', 1)]
        for payload in bad:
            zsession.put(jk, payload if isinstance(payload, bytes) else payload.encode())
        # a robot the cell does not have beside the cell's own: refused alone, the others taken
        ghost = msgspec.structs.replace(states(cycle + 1, cell.robots[:1])[0], robot="ghost")
        cycle += 1
        with_ghost = cycle
        sent[cycle] = states(cycle)
        zsession.put(jk, encode(CellJoints(cell="two_arm", cycle=cycle, robots=(*sent[cycle], ghost))))
        wait_for(lambda: with_ghost in got, "the report of the cycle with a ghost")  # (a worker computes only the newest cycle)
        for k in range(40):  # three more cycles, and on a loaded machine the same poses again until one report is exact
            c = send(again=k >= 3)
            wait_for(lambda: c in got, f"the report of cycle {c}")
            if k >= 2 and any(r.exact for r in got.values()):
                break
        assert worker.alive()
    finally:
        sub.undeclare()
    # each report the step's, fed the same cycle's JointStates one at a time
    compared = 0
    for c, rep in sorted(got.items()):
        assert rep.inputs == {"ur5": c, "ur10": c} and not rep.unknown, rep
        ref = Worker(cell, "ur5")
        for js in sent[c]:
            assert ref.on_joints(js) is None
        want = ref.compute()
        if rep.exact:
            assert abs(rep.distance - want.distance) <= 1e-9 and (rep.link, rep.other) == (want.link, want.other), (c, rep, want)
            assert rep.point_velocity == pytest.approx(want.point_velocity, abs=1e-9)
            compared += 1
        else:  # its time budget ran out (a loaded machine): a proven lower bound
            assert rep.distance <= want.distance + 1e-9
    assert compared >= 1 and with_ghost in got  # the cycle with the ghost beside the cell's robots was reported
    assert worker.stop() == 0
    out = worker.output()
    summary = re.search(r"worker ur5/0of1: rejected (\d+) inputs \(([^)]*)\)", out)
    assert summary, out
    kinds = dict((k, int(n)) for k, n in (part.rsplit(" ", 1) for part in summary.group(2).split(", ")))
    assert kinds == {"malformed": len(bad), "robot": 1}, (kinds, out)
    # said once (the rest of the kind held back by the rate limit), naming the problem
    said = [ln for ln in out.splitlines() if ln.startswith(f"worker ur5/0of1 rejected a sample on {jk} (malformed): CellJoints: ")]
    assert len(said) == 1, out
    assert "worker ur5/0of1 rejected a sample on cellguard/two_arm/joints (robot): joints for unknown cell/robot two_arm/ghost" in out


def test_worker_without_a_cell_server_says_why(spawn, router):
    w = spawn(["worker", "nocell", "--cell-from-network", "--robot", "ur5", "--connect", router], name="nocell")
    assert w.p.wait(WAIT) == 2
    assert "no answer on cellguard/nocell/cell" in w.output()
