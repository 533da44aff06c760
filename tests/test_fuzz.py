"""Bad input at every service: a storm of generated bad payloads on every key a running cell listens to, and the pure
steps fed finite but absurd numbers; nothing crashes, everything bad is refused and counted, no robot goes faster."""

from __future__ import annotations

import importlib.util
import json
import random
import subprocess
import sys
import threading
import time

import msgspec

from conftest import ROOT, TWO_ARM, WAIT, free_port, wait_for
from protocol import keys
from protocol.errors import ProtocolError
from protocol.messages import (CellJoints, Closest, ControllerCommand, DistanceReport, JointState, ObstaclePose, Override, SimTruth, decode,
                               encode)
from services.common.cell import load_cell


def _fuzz_module():
    spec = importlib.util.spec_from_file_location("fuzz_services", ROOT / "bench" / "fuzz_services.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


fz = _fuzz_module()


class Watch:
    """The held robot's commands, the free robot's commands, the decider's overrides and the simulator's truth, decoded."""

    def __init__(self, zs, cell):
        self.cell = cell
        self.lock = threading.Lock()
        self.commands: list[ControllerCommand] = []
        self.overrides: list[Override] = []
        self.truth: list[SimTruth] = []
        self.subs = [zs.declare_subscriber(keys.all_commands(cell.name), self._on(ControllerCommand, self.commands)),
                     zs.declare_subscriber(keys.all_overrides(cell.name), self._on(Override, self.overrides)),
                     zs.declare_subscriber(keys.sim_truth(cell.name), self._on(SimTruth, self.truth))]

    def _on(self, cls, into):
        def cb(s):
            try:
                m = decode(s.payload.to_bytes(), cls)
            except ProtocolError:
                return  # the storm's own payloads
            with self.lock:
                into.append(m)
        return cb

    def wait(self, cond, what, timeout=WAIT):
        def locked():
            with self.lock:
                return cond()

        wait_for(locked, what, timeout)

    def close(self):
        for s in self.subs:
            s.undeclare()


def test_a_storm_of_bad_inputs_is_refused_counted_and_moves_nothing(spawn, router, zsession, tmp_path):
    cell_path = fz.held_cell(TWO_ARM, tmp_path / "held.yaml")
    cell = load_cell(str(cell_path))
    held, free = cell.robots[0].id, cell.robots[1].id
    w = Watch(zsession, cell)
    z = ["--connect", router]
    trace = tmp_path / "storm.mcap"
    procs = {"recorder": spawn(["record", cell_path, "-o", trace, *z], name="recorder")}
    procs["recorder"].wait_ready()
    for r in cell.robots:
        procs[f"worker {r.id}/0of1"] = spawn(["worker", cell_path, "--robot", r.id, *z], name=f"worker-{r.id}")
    for p in list(procs.values())[1:]:
        p.wait_ready()
    procs["aggregator"] = spawn(["aggregator", cell_path, *z], name="aggregator")
    procs["decider"] = spawn(["decider", cell_path, *z], name="decider")
    procs["aggregator"].wait_ready()
    procs["decider"].wait_ready()
    port = free_port()
    procs["sim"] = spawn(["sim", cell_path, "--port", port, "--truth", "--start", "hold", *z], name="sim")
    procs["sim"].wait_ready()
    procs["gateway"] = spawn(["gateway", cell_path, "--controller", f"127.0.0.1:{port}", *z], name="gateway")
    procs["gateway"].wait_ready()
    try:
        # a clean loop first: the held robot held at contact, the other one running its program
        w.wait(lambda: any(c.robot == held and c.hold for c in w.commands), "the held robot's HOLD")
        w.wait(lambda: any(c.robot == free and not c.hold for c in w.commands), "the free robot released")
        with w.lock:
            before = len([o for o in w.overrides if o.robot == free and o.policy != "fuzz"])
            # what the gateway refused before the storm (the decider's start-up holds, for cycles before its first)
            baseline = {"gateway": max(c.rejected for c in w.commands)}
        out = subprocess.run([sys.executable, "bench/fuzz_services.py", cell_path, "--connect", router, "--count", "4000", "--rate", "800",
                              "--seed", "7", "--json"], cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
        rep = json.loads(out.stdout.strip().splitlines()[-1])
        assert rep["sent"] == 4000 and not rep["services_gone"], rep
        assert set(rep["by_kind"]) == set(fz.MUTATIONS)
        # the loop kept deciding the free robot through the storm
        with w.lock:
            after = len([o for o in w.overrides if o.robot == free and o.policy != "fuzz"])
        assert after - before > 100, (before, after)
        assert all(p.alive() for p in procs.values()), {n: p.alive() for n, p in procs.items()}
    finally:
        w.close()
        codes = {name: p.stop() for name, p in procs.items()}
    assert set(codes.values()) == {0}, codes
    logs = {name: p.log_path.read_text(errors="replace") for name, p in procs.items()}
    for name, text in logs.items():
        assert "Traceback" not in text, f"{name}:\n{text[text.index('Traceback'):][:2000]}"
    # every bad input counted where it was sent, as one of the service's own kinds of refusal
    counted = {}
    for text in logs.values():
        counted |= fz.refusals(text)
    sent = {s: sum(n.values()) for s, n in rep["by_service"].items()}
    for name in ("gateway", "aggregator", "decider", f"worker {held}/0of1", f"worker {free}/0of1"):
        got, want = counted[name]["total"] - baseline.get(name, 0), sent[name.split()[0]]
        # a few more may be the cell's own (a report that came after its cycle went out incomplete); at the gateway,
        # the real decider's overrides refused while a forged decider also speaks (the more, the slower the machine)
        own = counted[name]["kinds"].get("decider", 0) if name == "gateway" else 0
        assert want <= got <= want + 20 + want // 50 + own, (name, got, want, counted[name])
    # the held robot: every command HOLD, and the simulator never saw it move
    cmds = [c for c in w.commands if c.robot == held]
    assert cmds and all(c.hold for c in cmds), [c for c in cmds if not c.hold][:3]
    ticks = [t for m in w.truth for t in m.ticks]
    q0 = ticks[0].robots[held]
    assert max(max(abs(a - b) for a, b in zip(t.robots[held], q0)) for t in ticks) == 0.0
    # the free robot: each command carried an override the decider published for that cycle, never one of the storm's
    decided = {(o.cycle, o.value) for o in w.overrides if o.robot == free and o.policy != "fuzz"}
    for c in w.commands:
        if c.robot == free and c.reason == "override" and not c.hold:
            assert any(cy == c.override_cycle and abs(v - c.value) <= 1e-9 for cy, v in decided), c
    # the trace is whole: every bad input is in it, as raw records beside the cell's
    from services.common.trace import read_info

    info = read_info(str(trace))
    assert info.complete and info.message_count > 4000


# --- the pure steps, with numbers that decode but are no robot's ------------------------------------------------------

ABSURD = (1e300, -1e300, 1e308, -1.7e308, 1e20, 5e-324, -0.0)


def _absurd(d: dict, rng: random.Random, skip=("schema_version", "cell", "robot", "shard", "cycle", "inputs", "links")) -> dict:
    d = dict(d)
    fields = [k for k, v in d.items() if k not in skip and isinstance(v, (float, list)) and not isinstance(v, bool)]
    for k in rng.sample(fields, min(len(fields), rng.randrange(1, 4))):
        v = d[k]
        d[k] = [rng.choice(ABSURD) if isinstance(x, float) else x for x in v] if isinstance(v, list) else rng.choice(ABSURD)
    return d


def _as(cls, d):
    try:
        return decode(msgspec.json.encode(d), cls)
    except ProtocolError:
        return None


def test_pure_steps_take_absurd_numbers_without_a_crash_and_never_emit_one():
    from services.aggregator.core import Aggregator
    from services.decider.core import Decider
    from services.worker.core import Worker

    cell = load_cell(TWO_ARM)
    rng = random.Random(11)
    worker = Worker(cell, "ur5")
    agg = Aggregator(cell, 40_000_000)
    dec = Decider(cell, "adaptive", None, start_ns=0)
    q = {r.id: list(r.program.waypoints[0].q) for r in cell.robots}
    refused = emitted = 0
    for i in range(1500):
        t = 10**18 + i * 10**7
        for rid in ("ur5", "ur10"):
            js = dict(cell="two_arm", robot=rid, cycle=i + 1, stamp_ns=t, received_ns=t, positions=q[rid], velocities=[0.1] * 6,
                      override=1.0, state="RUN")
            m = _as(JointState, _absurd(js, rng) if rng.random() < 0.5 else js)
            if m is not None:
                refused += worker.on_joints(m, i * 10**7) is not None
        pose = _as(ObstaclePose, _absurd(dict(cell="two_arm", obstacle="block", stamp_ns=t, position=[0.0, 0.0, 0.0],
                                              orientation=[0.0, 0.0, 0.0, 1.0], velocity=[0.0, 0.0, 0.0]), rng))
        if pose is not None:
            worker.on_obstacle(pose, t)
        rep = worker.compute()
        outs = [rep] if rep is not None else []
        for rid in ("ur5", "ur10"):
            d = dict(cell="two_arm", robot=rid, shard="0of1", cycle=i + 1, stamp_ns=t, distance=0.3, link="tool", other="obstacle:block",
                     point=[0.1, 0.2, 0.3], other_point=[0.3, 0.2, 0.1], point_velocity=[0.1, 0.0, 0.0], other_velocity=[0.0, 0.0, 0.0],
                     links={"tool": {"distance": 0.3, "other": "obstacle:block"}}, compute_ns=5, inputs={"ur5": i + 1, "ur10": i + 1})
            m = _as(DistanceReport, _absurd(d, rng) if rng.random() < 0.5 else d)
            if m is not None:
                outs += agg.on_report(m, i * 10**7)[0]
        outs += agg.tick(i * 10**7)
        c = dict(cell="two_arm", robot=rng.choice(("ur5", "ur10")), cycle=i + 1, stamp_ns=t, distance=0.3, link="tool",
                 other="obstacle:block", point=[0.1, 0.2, 0.3], other_point=[0.3, 0.2, 0.1], point_velocity=[0.1, 0.0, 0.0],
                 other_velocity=[0.0, 0.0, 0.0], approach_speed=0.1, link_speed=0.1, link_accel=0.0, link_jerk=0.0, complete=True,
                 self_pair=dict(distance=0.01, link="tool", other="ur5:upper_arm_link", point=[0.0, 0.0, 0.0], other_point=[0.01, 0.0, 0.0],
                                point_velocity=[0.0, 0.0, 0.0], other_velocity=[0.0, 0.0, 0.0], approach_speed=0.1))
        c = _absurd(c, rng) if rng.random() < 0.7 else c
        if rng.random() < 0.3:
            c["self_pair"] = _absurd(c["self_pair"], rng)
        m = _as(Closest, c)
        if m is not None:
            outs += dec.on_closest(m, t) + dec.tick(t)
        for o in outs:
            encode(o)  # raises on a non-finite number: a service would not publish it
            emitted += 1
    assert refused > 300 and emitted > 3000
    assert worker.state.refused.get("range", 0) == refused


def test_generated_inputs_are_bad_by_the_contract():
    """Every input the storm sends fails to decode, or is for another cell or robot, or a cycle (stamp) long past or far ahead."""
    cell = load_cell(TWO_ARM)
    # seed 7 is the storm's: its 4000 inputs had an empty JSON text as a CellJoints' one element ("robots":[]), which decoded
    gens = [fz.Inputs(cell, seed=seed, newest=lambda robot: 5000) for seed in (3, 7)]
    types = {"override": Override, "joints": CellJoints, "obstacle_pose": ObstaclePose, "distance": DistanceReport, "closest": Closest}
    seen = set()
    for gen, _ in ((gen, i) for gen in gens for i in range(4000)):
        service, mutation, key, payload = gen.next()
        seen.add(mutation)
        k = keys.parse(key)
        from protocol.messages import TYPE_OF_KIND

        try:
            m = decode(payload, TYPE_OF_KIND[k.kind])
        except ProtocolError:
            continue
        assert mutation in ("cell", "robot", "old", "future", "range"), (mutation, payload[:200])
        if mutation == "cell":
            assert m.cell != cell.name
        elif mutation == "robot" and k.kind == "joints":
            assert [js.robot for js in m.robots] == [fz.GHOST]  # (another robot named twice never decodes)
        elif mutation == "robot":
            assert getattr(m, "robot", None) != k.robot or k.robot == fz.GHOST or getattr(m, "shard", "") == "7of9" or k.kind == "obstacle_pose"
        elif mutation == "range":
            assert k.kind in ("joints", "obstacle_pose")
        elif k.kind in types and hasattr(m, "cycle"):
            assert m.cycle < 5000 - 10 or m.cycle > 5000 + 1000 or max(getattr(m, "inputs", {0: 0}).values()) > 5000 + 1000
        else:
            assert abs(m.stamp_ns - time.time_ns()) > 60 * 10**9
    assert seen == set(fz.MUTATIONS)
