"""Fuzz: bad payloads on every key a running cell's services listen to; reports crashes and refusals.

Every input is bad by the contract: not JSON, wrong types or values out of range, an unknown
schema_version, another cell or robot (or a key no robot has), NaN and infinities (1e999
literals too), oversized, or a well-formed message of a cycle long past or far ahead (stamps
for poses and resume requests). Each targets the keys one service listens to: the gateway's
overrides, the workers' joints and obstacle poses, the aggregator's distance reports, the
decider's closest and resume keys; the recorder hears them all. A joints input is a CellJoints
holding one spoilt JointState (or a good one, and the message's own cell or version spoilt; or
another robot named twice; or the whole cycle long past or far ahead).

    python bench/fuzz_services.py [CELL] [--count N] [--rate HZ] [--seed S] [--json]
        starts a cell (router, sim, gateway, workers, aggregator, decider, recorder) in which the
        first robot is held (its tool starts inside an obstacle), fuzzes it, stops it, and reports
        per service the refusals it counted, and crashes: a service that died, exited non-zero or
        printed a traceback, and any command that let the held robot move.
    python bench/fuzz_services.py CELL --connect ENDPOINT [--count N] ...
        fuzzes a cell that is already running; crashes are services whose liveliness token went away.

It prints what it sent (by service and kind) and, with --json, one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import msgspec  # noqa: E402

from protocol import keys  # noqa: E402
from protocol.messages import MAX_PAYLOAD, SCHEMA_VERSION, TYPE_OF_KIND, JointState  # noqa: E402

MUTATIONS = ("not_json", "wrong_type", "range", "schema", "cell", "robot", "nonfinite", "oversized", "old", "future")
# oversized payloads cost every subscriber (and the trace) their size: fewer of them
WEIGHTS = {m: 1.0 for m in MUTATIONS} | {"oversized": 0.25}
NONFINITE = ("NaN", "Infinity", "-Infinity", "1e999", "-1e999", "1e400")
GHOST = "ghost"
SERVICES = ("gateway", "worker", "aggregator", "decider")
# The line every service prints when it stops (services.common.loglimit.Refusals.summary).
REFUSED = re.compile(r"^(.+?): rejected (\d+) inputs(?: \(([^)]*)\))?", re.M)


# ----------------------------------------------------------------------------- the cell


def held_cell(src: str, out: Path) -> Path:
    """A copy of ``src`` whose first robot starts with its tool inside a small static sphere (held for good, contact)
    and whose other robots loop their programs; file paths made absolute so the copy can live anywhere."""
    import yaml

    from services.common.cell import load_cell
    from services.common.robot import RobotModel

    cell = load_cell(src)
    d = yaml.safe_load(Path(src).read_text())
    base = Path(src).resolve().parent
    for r in d["robots"]:
        if r.get("tool") and not os.path.isabs(r["tool"]["mesh"]):
            r["tool"]["mesh"] = str(base / r["tool"]["mesh"])
        if not str(r["urdf"]).startswith("package://") and not os.path.isabs(r["urdf"]):
            r["urdf"] = str(base / r["urdf"])
        r["program"]["loop"] = True
    first = cell.robots[0]
    T = RobotModel(first).fk(first.program.waypoints[0].q)
    flange = T["tool"] if "tool" in T else T[first.all_links[-1]]
    centre = [float(x) for x in flange[:3, 3]]
    d.setdefault("obstacles", []).append({"id": "cage", "shape": "sphere", "size": [0.03], "pose": {"xyz": centre}, "dynamic": False})
    out.write_text(yaml.safe_dump(d, sort_keys=False))
    return out


# ----------------------------------------------------------------------------- inputs


class Inputs:
    """Generated bad inputs for one cell: (service, mutation, key, payload), from a seeded generator."""

    def __init__(self, cell, seed: int, newest=lambda robot: 0):
        self.cell = cell
        self.rng = random.Random(seed)
        self.newest = newest  # robot -> newest joint cycle seen on the wire (0 before any)
        self.robots = [r.id for r in cell.robots]
        self.joints = {r.id: len(r.joints) for r in cell.robots}
        self.links = {r.id: list(r.all_links) for r in cell.robots}
        self.shards = {r.id: [keys.shard_name(k, cell.shards(r.id).count) for k in range(cell.shards(r.id).count)] for r in cell.robots}
        self.obstacles = [o.id for o in cell.obstacles]
        self.targets = (
            [("gateway", "override", r) for r in self.robots]
            + [("worker", "joints", r) for r in self.robots]
            + [("worker", "obstacle_pose", o) for o in self.obstacles]
            + [("aggregator", "distance", (r, s)) for r in self.robots for s in self.shards[r]]
            + [("decider", "closest", r) for r in self.robots]
            + [("decider", "resume", r) for r in self.robots]
        )
        self._mutations = list(WEIGHTS)
        self._weights = [WEIGHTS[m] for m in self._mutations]

    def next(self) -> tuple[str, str, str, bytes]:
        service, kind, who = self.rng.choice(self.targets)
        mutation = self.rng.choices(self._mutations, self._weights)[0]
        key, msg = self._template(kind, who)
        if mutation == "robot":
            key, msg = self._other_robot(kind, who, key, msg)
            payload = _dumps(msg)
        elif kind == "joints" and mutation in ("schema", "cell") and self.rng.random() < 0.5:
            return service, mutation, key, self._cell_joints(who, _dumps(msg), mutation, outer=True)  # the message's own field
        else:
            payload = getattr(self, "_" + mutation)(kind, msg)
        if kind == "joints":
            payload = self._cell_joints(who, payload, mutation)
        return service, mutation, key, payload

    def _cell_joints(self, who: str, element: bytes, mutation: str, outer: bool = False) -> bytes:
        """The CellJoints that carries ``element``, the spoilt JointState of ``who``, alone: a good element beside it
        would be taken (the storm would move the robots); with ``outer``, ``element`` is good and the message's own cell
        or schema_version is spoilt instead. Another robot's joints (mutation "robot") come twice: a robot named twice."""
        c, cycle, version = self.cell.name, self.newest(who), SCHEMA_VERSION
        if mutation in ("old", "future"):
            # the whole cycle long past or far ahead: the services' cycle checks see it, not the message's own check
            cycle = json.loads(element)["cycle"]
        parts = [element]
        if mutation == "robot" and json.loads(element)["robot"] != GHOST:
            parts.append(element)
        if outer and mutation == "cell":
            c = json.loads(self._cell("joints", {"cell": c}))["cell"]
        elif outer:
            version = json.loads(self._schema("joints", {}))["schema_version"]
        return b'{"schema_version":%s,"cell":%s,"cycle":%d,"robots":[%s]}' % (_dumps(version), _dumps(c), cycle, b",".join(parts))

    # valid messages of the current cycle, to be spoilt --------------------------------------
    def _template(self, kind: str, who) -> tuple[str, dict]:
        c, now = self.cell.name, time.time_ns()
        r = who if isinstance(who, str) else who[0]
        cycle = self.newest(r if r in self.joints else self.robots[0])
        zero = [0.0, 0.0, 0.0]
        if kind == "override":
            return keys.override(c, r), dict(cell=c, robot=r, cycle=cycle, stamp_ns=now, value=1.0, hold=False, policy="fuzz", law="linear",
                                             distance=1.0, d_min=0.02, d_max=0.45, approaching=False, reason="clear")
        if kind == "joints":  # the robot's JointState in the cycle's CellJoints (see _cell_joints)
            n = self.joints[r]
            return keys.joints(c), dict(schema_version=SCHEMA_VERSION, cell=c, robot=r, cycle=cycle, stamp_ns=now, received_ns=now,
                                        positions=[0.1] * n, velocities=[0.0] * n, override=1.0, state="RUN")
        if kind == "obstacle_pose":
            return keys.obstacle_pose(c, who), dict(cell=c, obstacle=who, stamp_ns=now, position=[0.5, 0.5, 0.5], orientation=[0.0, 0.0, 0.0, 1.0],
                                                    velocity=zero)
        if kind == "distance":
            r, shard = who
            link = self.links[r][-1]
            return keys.distance(c, r, shard), dict(
                cell=c, robot=r, shard=shard, cycle=cycle, stamp_ns=now, distance=1.0, link=link, other="obstacle:fuzz", point=zero,
                other_point=[1.0, 0.0, 0.0], point_velocity=zero, other_velocity=zero, links={link: {"distance": 1.0, "other": "obstacle:fuzz"}},
                compute_ns=1000, inputs={x: cycle for x in self.robots})
        if kind == "closest":
            return keys.closest(c, r), dict(
                cell=c, robot=r, cycle=cycle, stamp_ns=now, distance=1.0, link=self.links[r][-1], other="obstacle:fuzz", point=zero,
                other_point=[1.0, 0.0, 0.0], point_velocity=zero, other_velocity=zero, approach_speed=0.0, link_speed=0.0, link_accel=0.0,
                link_jerk=0.0, complete=True)
        if kind == "resume":
            return keys.resume(c, r), dict(cell=c, robot=r, stamp_ns=now, source="fuzz")
        raise ValueError(kind)

    # the mutations ----------------------------------------------------------------------------
    def _not_json(self, kind, msg) -> bytes:
        rng = self.rng
        text = _dumps(msg)
        pick = rng.randrange(8)
        if pick == 0:
            return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200)))
        if pick == 1:
            return text[: rng.randrange(1, len(text))]
        if pick == 2:
            return rng.choice((b"", b" ", b"null", b"[", b"{", b'{"cell":', b"\xff\xfe\x00", b"true", b"hello"))
        if pick == 3:
            return b"[" * rng.randrange(100, 20000)  # a nesting bomb, never closed
        if pick == 4:
            return text + b"}" + text  # trailing garbage
        if pick == 5:
            return text.replace(b'"', b"'")
        if pick == 6:
            return text.replace(b":", b"=", 1)
        return b"\x00" + text

    def _wrong_type(self, kind, msg) -> bytes:
        rng = self.rng
        pick = rng.randrange(5)
        if pick == 0:
            return _dumps(rng.choice(([msg], 3, "message", None, [1, 2, 3], True)))
        m = dict(msg)
        field = rng.choice([f for f in m if f != "schema_version"])
        if pick == 1:
            field = rng.choice(_REQUIRED[kind])
            del m[field]
        elif pick == 2:
            m["extra_" + field] = m[field]
        else:
            m[field] = _other_type(m[field], rng)
        return _dumps(m)

    def _range(self, kind, msg) -> bytes:
        m = dict(msg)
        rng = self.rng
        n = len(m.get("positions", ()))
        spoilers = {
            "override": lambda: [("value", 1.5), ("value", -0.1), ("d_min", -1.0), ("distance", -0.5), ("stamp_ns", -1)],
            "joints": lambda: [("override", 2.0), ("cycle", -1), ("stamp_ns", -5), ("positions", [0.1] * (n + 1)),
                               ("positions", [rng.choice((1e300, -1e15, 40.0))] * n),
                               ("velocities", [0.0] * (n - 1) + [rng.choice((1e308, -1e200, 1e6))])],
            "obstacle_pose": lambda: [("position", [0.0, 0.0]), ("orientation", [0.0, 0.0, 0.0]), ("orientation", [0.0, 0.0, 0.0, 0.0]),
                                      ("stamp_ns", -1), ("position", [1e300, 0.0, 0.0]), ("velocity", [0.0, -1e308, 0.0])],
            "distance": lambda: [("distance", -0.01), ("skipped", -1), ("compute_ns", -3), ("point", [0.0])],
            "closest": lambda: [("distance", -1.0), ("link_speed", -2.0), ("cycle", -7), ("point_velocity", [1.0, 2.0])],
            "resume": lambda: [("stamp_ns", -1)],
        }[kind]()
        field, value = rng.choice(spoilers)
        m[field] = value
        return _dumps(m)

    def _schema(self, kind, msg) -> bytes:
        m = dict(msg)
        m["schema_version"] = self.rng.choice((0, 1, SCHEMA_VERSION - 1, SCHEMA_VERSION + 1, 99, -1, 2**64, str(SCHEMA_VERSION), float(SCHEMA_VERSION) + 0.5, None))
        return _dumps(m)

    def _cell(self, kind, msg) -> bytes:
        m = dict(msg)
        m["cell"] = self.rng.choice(("elsewhere", "", self.cell.name + "x", "x" * 200, self.cell.name.upper() + "_2"))
        return _dumps(m)

    def _other_robot(self, kind, who, key, msg) -> tuple[str, dict]:
        """A well-formed message for a robot the cell does not have, on its key, or another robot's on this robot's key
        (joints: a robot the cell does not have, or another robot named twice, in the cycle's CellJoints)."""
        m = dict(msg)
        c = self.cell.name
        r = who if isinstance(who, str) else who[0]
        if kind == "resume" or self.rng.random() < 0.5 or len(self.robots) < 2:
            m["robot" if kind != "obstacle_pose" else "obstacle"] = GHOST
            key = {"override": keys.override(c, GHOST), "joints": keys.joints(c), "obstacle_pose": keys.obstacle_pose(c, GHOST),
                   "distance": keys.distance(c, r, "7of9"), "closest": keys.closest(c, GHOST), "resume": keys.resume(c, GHOST)}[kind]
            if kind == "distance":
                m["robot"], m["shard"] = r, "7of9"
        elif kind != "obstacle_pose":
            m["robot"] = next(x for x in self.robots if x != r)  # the other robot's message on this one's key
        else:
            m["obstacle"] = GHOST
        return key, m

    def _nonfinite(self, kind, msg) -> bytes:
        paths = list(_numbers(msg))
        path = self.rng.choice(paths)
        m = _set(msg, path, "__NONFINITE__")
        return _dumps(m).replace(b'"__NONFINITE__"', self.rng.choice(NONFINITE).encode())

    def _oversized(self, kind, msg) -> bytes:
        rng = self.rng
        size = MAX_PAYLOAD + rng.randrange(1, MAX_PAYLOAD) if rng.random() < 0.95 else rng.randrange(1, 4) * 1024 * 1024
        m = dict(msg)
        pick = rng.randrange(3)
        if pick == 0 and "positions" in m:
            n = size // 4
            m["positions"] = m["velocities"] = [0.1] * n
        elif pick == 1 and kind == "distance":
            link = next(iter(m["links"]))
            m["links"] = {f"{link}{i}": {"distance": 1.0, "other": "obstacle:fuzz"} for i in range(size // 40)}
        else:
            text_field = {"override": "reason", "joints": "state", "obstacle_pose": "obstacle", "distance": "other", "closest": "link",
                          "resume": "source"}[kind]
            m[text_field] = "x" * size
        return _dumps(m)

    def _old(self, kind, msg) -> bytes:
        m = dict(msg)
        if "cycle" in m:
            m["cycle"] = max(m["cycle"] - self.rng.randrange(50, 100_000), 0) if self.rng.random() < 0.9 else 0
            if kind == "distance":
                m["inputs"] = {x: m["cycle"] for x in m["inputs"]}
        else:
            m["stamp_ns"] = max(m["stamp_ns"] - self.rng.randrange(120, 10**6) * 10**9, 0)
        return _dumps(m)

    def _future(self, kind, msg) -> bytes:
        m = dict(msg)
        ahead = self.rng.choice((10_000 + self.rng.randrange(10**6), 10**9, 2**53, 2**62, 2**63 - 1))
        if "cycle" in m:
            if kind == "distance" and self.rng.random() < 0.5 and len(m["inputs"]) > 1:
                other = next(x for x in m["inputs"] if x != m["robot"])
                m["inputs"] = dict(m["inputs"], **{other: m["cycle"] + ahead})  # a cycle of another robot, far ahead
            else:
                m["cycle"] = m["cycle"] + ahead
                if kind == "distance":
                    m["inputs"] = {x: m["cycle"] for x in m["inputs"]}
        else:
            m["stamp_ns"] = m["stamp_ns"] + self.rng.choice((600, 86_400, 10**7)) * 10**9
        return _dumps(m)


def _required(cls) -> list[str]:
    return [f.encode_name for f in msgspec.structs.fields(cls) if f.required]


_REQUIRED = {kind: _required(cls) for kind, cls in TYPE_OF_KIND.items()} | {"joints": _required(JointState)}  # a joints input spoils an element


def _dumps(obj) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode()


def _other_type(v, rng):
    if isinstance(v, bool):
        return rng.choice(("yes", 1.5, [], None))
    if isinstance(v, (int, float)):
        return rng.choice((str(v), [v], {"v": v}, None, True))
    if isinstance(v, str):
        return rng.choice((1, 2.5, [v], {"s": v}, None, False))
    if isinstance(v, list):
        return rng.choice(("list", 3, {"0": v}, [str(x) for x in v], [[x] for x in v]))
    if isinstance(v, dict):
        return rng.choice(([], "dict", 7, [v]))
    return rng.choice((1, "x", []))


def _numbers(obj, path=()):
    if isinstance(obj, bool):
        return
    if isinstance(obj, (int, float)):
        yield path
    elif isinstance(obj, dict):
        for k, v in obj.items():
            if k != "schema_version":
                yield from _numbers(v, path + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _numbers(v, path + (i,))


def _set(obj, path, value):
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(obj, dict):
        return {**obj, head: _set(obj[head], rest, value)}
    out = list(obj)
    out[head] = _set(obj[head], rest, value)
    return out


# ----------------------------------------------------------------------------- sending


def fuzz(cell, endpoint: str, count: int, rate: float, seed: int, settle_s: float = 1.0) -> dict:
    """Send ``count`` bad inputs to the running cell at ``endpoint``; what was sent, and which services went away."""
    import zenoh

    from protocol.messages import CellJoints, decode
    from services.common.zenoh_io import make_config

    z = zenoh.open(make_config(None, [endpoint], [], "peer"))
    newest: dict[str, int] = defaultdict(int)

    def on_joints(s):
        try:
            m = decode(s.payload.to_bytes(), CellJoints)
        except Exception:
            return
        for js in m.robots:
            newest[js.robot] = max(newest[js.robot], js.cycle)

    # our own puts never count as the cell's newest cycle
    sub = z.declare_subscriber(keys.joints(cell.name), on_joints, allowed_origin=zenoh.Locality.REMOTE)
    alive: dict[str, bool] = {}
    lock = threading.Lock()

    def on_alive(s):
        with lock:
            alive[str(s.key_expr)] = s.kind == zenoh.SampleKind.PUT

    live = z.liveliness().declare_subscriber(keys.all_alive(cell.name), on_alive, history=True)
    end = time.monotonic() + 30
    while not newest and time.monotonic() < end:
        time.sleep(0.05)
    time.sleep(settle_s)  # the peers' subscriptions reach this session (gossip)
    with lock:
        before = sorted(k for k, up in alive.items() if up)
    gen = Inputs(cell, seed, lambda r: newest[r])
    pubs: dict[str, object] = {}
    sent = Counter()
    by_service = defaultdict(Counter)
    t0 = time.monotonic()
    for i in range(count):
        service, mutation, key, payload = gen.next()
        pub = pubs.get(key)
        if pub is None:
            # BLOCK: every input reaches every subscriber, none is dropped on the way
            pub = pubs[key] = z.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        pub.put(payload)
        sent[mutation] += 1
        by_service[service][mutation] += 1
        if rate > 0:
            lag = t0 + (i + 1) / rate - time.monotonic()
            if lag > 0:
                time.sleep(lag)
    took = time.monotonic() - t0
    time.sleep(settle_s)
    with lock:
        after = sorted(k for k, up in alive.items() if up)
    for p in pubs.values():
        p.undeclare()
    sub.undeclare()
    live.undeclare()
    z.close()
    gone = sorted(set(before) - set(after))
    return {"sent": sum(sent.values()), "seconds": round(took, 2), "by_kind": dict(sent),
            "by_service": {s: dict(c) for s, c in sorted(by_service.items())}, "services_alive": before, "services_gone": gone}


# ----------------------------------------------------------------------------- self-started cell


def refusals(log: str) -> dict[str, dict]:
    """The refusal summary lines of one service's output: {name: {"total": n, "kinds": {kind: n}}}."""
    out = {}
    for m in REFUSED.finditer(log):
        kinds = {}
        for part in (m.group(3) or "").split(", "):
            if part:
                k, _, n = part.rpartition(" ")
                kinds[k] = int(n)
        out[m.group(1).strip()] = {"total": int(m.group(2)), "kinds": kinds}
    return out


def run_cell(cell_path: str, count: int, rate: float, seed: int, record: str | None) -> dict:
    from protocol.messages import ControllerCommand, SimTruth, decode
    from services.common.cell import load_cell
    from services.common.zenoh_io import make_config
    from services.launcher.main import Child, free_port

    import zenoh

    logs = Path(tempfile.mkdtemp(prefix="cellguard-fuzz-"))
    cell_file = held_cell(cell_path, logs / "cell.yaml")
    cell = load_cell(str(cell_file))
    held = cell.robots[0].id
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    z = ["--connect", endpoint]
    children: list[Child] = []

    def start(name, args, ready):
        ch = Child(name, args, logs, ready)
        children.append(ch)
        end = time.monotonic() + 90
        while not ch.is_ready():
            if ch.failed() is not None or time.monotonic() > end:
                raise SystemExit(f"error: {name} did not start: {ch.output()[-2000:]}")
            time.sleep(0.05)
        return ch

    start("router", ["router", "--listen", endpoint], "router listening")
    watch = zenoh.open(make_config(None, [endpoint], [], "peer"))
    commands: list = []
    truth: list = []
    subs = [watch.declare_subscriber(keys.command(cell.name, held), lambda s: commands.append(s.payload.to_bytes())),
            watch.declare_subscriber(keys.sim_truth(cell.name), lambda s: truth.append(s.payload.to_bytes()))]
    report: dict = {"cell": str(cell_file), "held_robot": held, "logs": str(logs)}
    try:
        trace = record or str(logs / "trace.mcap")
        start("recorder", ["record", str(cell_file), "-o", trace, "--force", *z], "recorder ready")
        for r in cell.robots:
            n = cell.shards(r.id).count
            for k in range(n):
                start(f"worker-{r.id}-{keys.shard_name(k, n)}", ["worker", str(cell_file), "--robot", r.id, "--shard", f"{k}/{n}", *z], "ready")
        start("aggregator", ["aggregator", str(cell_file), *z], "aggregator ready")
        start("decider", ["decider", str(cell_file), *z], "decider ready")
        port = free_port()
        start("sim", ["sim", str(cell_file), "--port", str(port), "--truth", "--start", "hold", *z], "sim listening")
        start("gateway", ["gateway", str(cell_file), "--controller", f"127.0.0.1:{port}", *z], "gateway connected")
        report |= fuzz(cell, endpoint, count, rate, seed)
    finally:
        for s in subs:
            s.undeclare()
        watch.close()
        for ch in reversed(children[1:]):
            ch.stop()
        deadline = time.monotonic() + 15
        for ch in reversed(children[1:]):
            ch.reap(deadline)
        children[0].stop()
        children[0].reap(time.monotonic() + 10)
    crashes = []
    counted = {}
    for ch in children:
        out = ch.log_path.read_text(errors="replace")
        if ch.p.returncode not in (0, None):
            crashes.append(f"{ch.name} exited with status {ch.p.returncode}")
        if "Traceback" in out:
            crashes.append(f"{ch.name} printed a traceback: {out[out.index('Traceback'):][:400]}")
        counted |= refusals(out)
    # the held robot: every command to it holds, and the simulator never saw it move
    cmds = [decode(b, ControllerCommand) for b in commands]
    moved = [c for c in cmds if not c.hold]
    if moved:
        crashes.append(f"{held} was sent {len(moved)} commands that were not HOLD, e.g. {moved[0]}")
    q = [t.robots[held] for b in truth for t in decode(b, SimTruth).ticks]
    drift = max((max(abs(a - b) for a, b in zip(x, q[0])) for x in q), default=0.0)
    if drift > 1e-9:
        crashes.append(f"{held} moved by {drift:.3g} rad while held")
    from services.common.trace import read_info

    info = read_info(trace)
    if not info.complete:
        crashes.append(f"the trace {trace} is not complete")
    report["trace_messages"] = info.message_count
    if not record:
        os.unlink(trace)
    report |= {"refused": counted, "held_commands": len(cmds), "held_drift_rad": drift, "crashes": crashes + [f"{s} went away" for s in report.get("services_gone", [])]}
    return report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cell", nargs="?", default=str(ROOT / "cells" / "two_arm.yaml"), metavar="CELL")
    ap.add_argument("--connect", metavar="ENDPOINT", help="fuzz a cell already running behind this router (default: start one)")
    ap.add_argument("--count", type=int, default=100_000, metavar="N", help="bad inputs to send (default 100000)")
    ap.add_argument("--rate", type=float, default=2000.0, metavar="HZ", help="inputs per second (default 2000; 0: as fast as they go)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--record", metavar="FILE.mcap", help="with a started cell: keep its trace here (it holds every bad input too)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    from services.common.cell import load_cell

    if args.connect:
        rep = fuzz(load_cell(args.cell), args.connect, args.count, args.rate, args.seed)
        rep["crashes"] = [f"{s} went away" for s in rep["services_gone"]]
    else:
        rep = run_cell(args.cell, args.count, args.rate, args.seed, args.record)
    if args.json:
        print(json.dumps(rep))
    else:
        print(f"sent {rep['sent']} bad inputs in {rep['seconds']} s: " + ", ".join(f"{k} {n}" for k, n in sorted(rep["by_kind"].items())))
        for s, c in rep["by_service"].items():
            print(f"  to the {s}: {sum(c.values())}")
        for name, r in sorted(rep.get("refused", {}).items()):
            print(f"  {name} refused {r['total']}: " + ", ".join(f"{k} {n}" for k, n in sorted(r["kinds"].items())))
        if "held_robot" in rep:
            print(f"  {rep['held_robot']} (held): {rep['held_commands']} commands, all HOLD unless listed below, moved {rep['held_drift_rad']:.3g} rad; "
                  f"trace: {rep['trace_messages']} messages")
        print(f"crashes: {len(rep['crashes'])}")
        for c in rep["crashes"]:
            print(f"  {c}")
    return 1 if rep["crashes"] else 0


if __name__ == "__main__":
    sys.exit(main())
