"""`cellguard bench [--quick] [--json]`: the project's figures, measured side by side in one run.

Parts (``--only`` picks some):
- engine: per cell (two_arm, panel) and robot, consecutive cycles of the programs at 100 and 250 Hz,
  each query with the worker's time budget (FK of every robot included, on time.perf_counter_ns):
  median, p99 and max time, the budget, the share of queries that ended on a bound and their gaps,
  and the exhaustive python-fcl loop on the same meshes and configurations (every K-th cycle):
  its median, the speed-up, and ``equal`` (every exact per-link answer equals it to 1e-9 m, every
  inexact one is no larger than it).
- latency: CellJoints published -> Closest published, a router, one worker per robot and the
  aggregator as real processes, this process publishing the joints along the programs.
- loop: the whole cell under ``cellguard run`` (every service on this host, recorder on, the
  programs looping) at 100, 250 and 500 Hz: joints received -> override sent at the gateway
  (ControllerCommand.latency_ns) p50, p99, max, the cycles held for load (overrides holding for
  incomplete, stale or late data while the loop ran, and the gateway's own deadline holds), the
  share of inexact reports; ``max_rate_hz``: the highest rate run with none held for load.
- recorder: N publishers of CellJoints at 500 Hz each on the joints key into ``cellguard record``: messages per second, lost.
- scaling: generated cells of 2, 4, 6 and 8 UR5s in a row, one worker per robot, the latency
  harness at 100 Hz: p99 of a cycle's last Closest and CPU per worker (fraction of one core).

Numbers only, no verdicts: a benchmark prints figures, tests check behaviour. Progress goes to stderr,
the table (or with --json one JSON object) to stdout. ``--trace FILE.mcap`` prints only the per-hop
latency of a recorded run (joints -> distance -> override, distance -> closest, joints -> override, from the recorder's
receive times).
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent.parent
CELLS = ROOT / "cells"
PARTS = ("engine", "latency", "loop", "recorder", "scaling")
TOL = 1e-9
LOAD_REASONS = ("incomplete", "stale", "deadline", "late")  # an Override holding for one of these: data came late or not at all


def add_arguments(p) -> None:
    p.add_argument("--quick", action="store_true", help="shorter runs of every part (about 3 minutes in all)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--only", metavar="PARTS", help=f"comma-separated parts to run: {','.join(PARTS)} (default: all)")
    p.add_argument("--seconds", type=float, metavar="S", help="length of each loop run (default 60, --quick 6)")
    p.add_argument("--rates", default="100,250,500", metavar="HZ,..", help="loop rates (default 100,250,500)")
    p.add_argument("--tuned", action="store_true",
                   help="workers pinned to their own CPUs and idle CPUs polling (--pin-workers --cpu-latency-us 0; root)")
    p.add_argument("-o", "--output", metavar="FILE.json", help="also write the JSON object to FILE")
    p.add_argument("--trace", metavar="FILE.mcap", help="only print the per-hop latency of a recorded run")


def log(*a) -> None:
    print(*a, file=sys.stderr, flush=True)


def pct(v, q) -> float | None:
    v = np.asarray(v, dtype=float)
    return float(np.percentile(v, q)) if len(v) else None


# ----------------------------------------------------------------------------- machine


def machine() -> dict:
    model = ""
    try:
        for ln in open("/proc/cpuinfo"):
            if ln.startswith("model name"):
                model = ln.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"host": platform.node(), "cpu": model or platform.processor(), "cores": os.cpu_count(),
            "usable_cores": len(os.sched_getaffinity(0)), "kernel": platform.release(), "python": platform.python_version(),
            "load_avg": [round(x, 2) for x in os.getloadavg()]}


# ----------------------------------------------------------------------------- engine


def engine_cell(cell_path: str, rates: list[float], every: int, warm: int = 10) -> dict:
    """Per robot: the engine with the worker's budget on consecutive cycles at each rate, the exhaustive loop on every
    ``every``-th; see the module docstring."""
    from services.common.cell import load_cell, query_budget_ns
    from services.common.engine import Budget, Scene
    from services.common.program import motion_pose, trajectory

    base = load_cell(cell_path)
    trajs = {r.id: trajectory(r) for r in base.robots}
    span = max(t.duration for t in trajs.values())
    out: dict = {r.id: {"by_rate": {}} for r in base.robots}
    clock = time.perf_counter_ns
    for rate in rates:
        cell = dataclasses.replace(base, rate_hz=float(rate))
        budget_ns = query_budget_ns(cell)
        taus = np.arange(0.0, span, 1.0 / rate)
        scenes = {r.id: Scene(cell) for r in cell.robots}  # one per robot, as each worker has its own
        times = {r.id: [] for r in cell.robots}
        gaps = {r.id: [] for r in cell.robots}
        inexact = {r.id: 0 for r in cell.robots}
        self_cut = {r.id: 0 for r in cell.robots}  # of those, the self pair a bound
        world_cut = {r.id: 0 for r in cell.robots}  # of those, a link's minimum a bound
        counts = {r.id: defaultdict(int) for r in cell.robots}
        kept = {}
        for k, tau in enumerate(taus):
            for r in cell.robots:
                scene = scenes[r.id]
                for o in cell.obstacles:
                    if o.motion:  # a worker takes poses apart from the joints: not timed
                        scene.set_obstacle(o.id, motion_pose(o.motion, tau))
                t0 = clock()
                budget = Budget.for_cycle(clock, budget_ns, t0)
                for rr in cell.robots:
                    scene.set_robot(rr.id, trajs[rr.id].position(tau))
                res = scene.query(r.id, budget=budget)
                dt = clock() - t0
                if k >= warm:
                    times[r.id].append(dt / 1e6)
                    if not res.exact:
                        inexact[r.id] += 1
                        self_cut[r.id] += res.self_pair is not None and not res.self_pair[1].exact
                        if not all(pr.exact for pr in res.links.values()):
                            world_cut[r.id] += 1
                            gaps[r.id].append(res.gap * 1e3)
                    for key in ("hull", "exact", "certified"):
                        counts[r.id][key] += res.stats.get(key, 0)
                if k % every == 0:
                    kept[(r.id, k)] = {ln: (pr.distance, pr.exact) for ln, pr in res.links.items()}
        ref = Scene(cell)
        slow = {r.id: [] for r in cell.robots}
        equal = {r.id: True for r in cell.robots}
        worst = {r.id: 0.0 for r in cell.robots}
        for (rid, k), got in kept.items():
            for o in cell.obstacles:
                if o.motion:
                    ref.set_obstacle(o.id, motion_pose(o.motion, taus[k]))
            t0 = time.perf_counter()
            for rr in cell.robots:
                ref.set_robot(rr.id, trajs[rr.id].position(taus[k]))
            ex = ref.exhaustive(rid)
            slow[rid].append((time.perf_counter() - t0) * 1e3)
            for ln, pr in ex.links.items():
                d, exact = got[ln]
                if exact:
                    worst[rid] = max(worst[rid], abs(d - pr.distance))
                    equal[rid] &= abs(d - pr.distance) <= TOL
                else:
                    equal[rid] &= d <= pr.distance + TOL
        for r in cell.robots:
            t = times[r.id]
            n = max(len(t), 1)
            med = pct(t, 50)
            ex_med = pct(slow[r.id], 50)
            out[r.id]["by_rate"][f"{rate:g}"] = {
                "rate_hz": float(rate), "cycles": len(t), "median_ms": med, "p99_ms": pct(t, 99), "max_ms": max(t) if t else None,
                "budget_ms": budget_ns / 1e6, "inexact_share": inexact[r.id] / n,
                "world_inexact_share": world_cut[r.id] / n, "self_inexact_share": self_cut[r.id] / n,
                "gap_median_mm": pct(gaps[r.id], 50), "gap_p99_mm": pct(gaps[r.id], 99),
                "exhaustive_median_ms": ex_med, "exhaustive_cycles": len(slow[r.id]),
                "speedup": (ex_med / med) if med and ex_med else None, "equal": bool(equal[r.id]), "worst_exact_diff_m": worst[r.id],
                "per_query": {key: v / n for key, v in counts[r.id].items()},
            }
    top = f"{max(rates):g}"
    for rid, e in out.items():
        e.update({k: v for k, v in e["by_rate"][top].items()})
        e["equal"] = all(x["equal"] for x in e["by_rate"].values())
    return out


# ----------------------------------------------------------------------------- processes


class _Proc:
    """A cellguard service started by the bench, its output in a log file."""

    def __init__(self, args: list[str], logdir: Path, name: str):
        self.name = name
        self.path = logdir / f"{name}.log"
        self._f = open(self.path, "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT))
        self.p = subprocess.Popen([sys.executable, "-m", "services.cli", *map(str, args)], cwd=ROOT, stdout=self._f,
                                  stderr=subprocess.STDOUT, env=env, start_new_session=True)

    def text(self) -> str:
        return self.path.read_text(errors="replace")

    def wait_for(self, needle: str, timeout: float = 120.0) -> None:
        end = time.monotonic() + timeout
        while needle not in self.text():
            if self.p.poll() is not None or time.monotonic() > end:
                raise RuntimeError(f"{self.name}: no {needle!r} in its output: {self.text()[-1500:]}")
            time.sleep(0.05)

    def cpu_s(self) -> float:
        try:
            fields = open(f"/proc/{self.p.pid}/stat").read().rsplit(")", 1)[1].split()
        except OSError:
            return 0.0
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def stop(self) -> None:
        if self.p.poll() is None:
            try:
                os.killpg(self.p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        try:
            self.p.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(self.p.pid, signal.SIGKILL)
            self.p.wait(5)
        self._f.close()


def _free_port() -> int:
    from services.launcher.main import free_port

    return free_port()


# ----------------------------------------------------------------------------- joints -> Closest


def closest_latency(cell_path: str, rate: float, seconds: float, tuned: bool = False, warm_s: float = 1.0) -> dict:
    """A router, one worker per robot and the aggregator; this process publishes every robot's joints each cycle
    along the programs and times each robot's Closest (the Zenoh timestamps of the publishing sessions: both
    "published"). Per robot and for the cycle's last Closest: p50, p99, cycles answered; each worker's CPU."""
    import msgspec
    import zenoh

    from protocol import keys
    from protocol.messages import CellJoints, JointState, encode
    from services.common.cell import load_cell
    from services.common.program import trajectory
    from services.common.zenoh_io import make_config
    from services.launcher.main import worker_cpus

    class Head(msgspec.Struct):
        robot: str
        cycle: int
        complete: bool

    cell = load_cell(cell_path)
    logdir = Path(tempfile.mkdtemp(prefix="cellguard-bench-"))
    zconf = logdir / "zenoh.json5"
    zconf.write_text('{mode: "peer", timestamping: {enabled: true}}\n')
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    procs: list[_Proc] = []
    workers: dict[str, _Proc] = {}
    qos = ["--cpu-latency-us", "0"] if tuned else []
    try:
        procs.append(_Proc(["router", "--listen", endpoint], logdir, "router"))
        procs[-1].wait_for("router listening")
        cpus = worker_cpus(len(cell.robots), os.sched_getaffinity(0)) if tuned else [None] * len(cell.robots)
        for r, cpu in zip(cell.robots, cpus):
            pin = [] if cpu is None else ["--cpus", str(cpu)]
            workers[r.id] = _Proc(["worker", cell_path, "--robot", r.id, *pin, *qos, "-c", zconf, "--connect", endpoint], logdir,
                                  f"worker-{r.id}")
            procs.append(workers[r.id])
        procs.append(_Proc(["aggregator", cell_path, *qos, "-c", zconf, "--connect", endpoint], logdir, "aggregator"))
        for p in procs[1:]:
            p.wait_for("ready", timeout=300)
        z = zenoh.open(make_config(str(zconf), [endpoint], [], "peer"))
        sent: dict[int, int] = {}
        pub_at: dict[str, dict[int, int]] = {r.id: {} for r in cell.robots}
        dec = msgspec.json.Decoder(Head)

        def on_closest(s):
            c = dec.decode(s.payload.to_bytes())
            if c.robot in pub_at and c.complete:
                pub_at[c.robot][c.cycle] = s.timestamp.get_time_as_ntp64().as_nanos()

        sub = z.declare_subscriber(keys.all_closest(cell.name), on_closest)
        pub = z.declare_publisher(keys.joints(cell.name))
        trajs = {r.id: trajectory(r) for r in cell.robots}
        span = max(t.duration for t in trajs.values())
        period = 1.0 / rate
        n = int((seconds + warm_s) * rate)
        joints = [[(r.id, tuple(map(float, trajs[r.id].position(tau))), tuple(map(float, trajs[r.id].velocity(tau))))
                   for r in cell.robots] for tau in ((c * period) % span for c in range(n))]
        time.sleep(1.0)
        warm = int(warm_s * rate)
        cpu0 = {}
        t0 = time.perf_counter()
        for cycle in range(n):
            if cycle == warm:
                cpu0 = {rid: (w.cpu_s(), time.perf_counter()) for rid, w in workers.items()}
            stamp = time.time_ns()
            sent[cycle] = stamp
            pub.put(encode(CellJoints(cell=cell.name, cycle=cycle, robots=tuple(
                JointState(cell=cell.name, robot=rid, cycle=cycle, stamp_ns=stamp, received_ns=stamp, positions=q, velocities=qd,
                           override=1.0, state="RUN") for rid, q, qd in joints[cycle]))))
            next_t = t0 + (cycle + 1) * period
            while (d := next_t - time.perf_counter()) > 0:
                time.sleep(min(d, 0.001))
        cpu = {rid: (w.cpu_s() - cpu0[rid][0]) / (time.perf_counter() - cpu0[rid][1]) for rid, w in workers.items()}
        time.sleep(0.5)
        sub.undeclare()
        z.close()
    finally:
        for p in reversed(procs):
            p.stop()
    cycles = [c for c in sorted(sent) if c >= warm]
    per = {}
    for rid, got in pub_at.items():
        v = [(got[c] - sent[c]) / 1e6 for c in cycles if c in got]
        per[rid] = {"p50_ms": pct(v, 50), "p99_ms": pct(v, 99), "answered": len(v), "cpu": cpu[rid]}
    last = [max(pub_at[r][c] for r in pub_at) - sent[c] for c in cycles if all(c in pub_at[r] for r in pub_at)]
    last = [x / 1e6 for x in last]
    return {"cell": cell.name, "rate_hz": rate, "cycles": len(cycles), "tuned": tuned, "p50_ms": pct(last, 50), "p99_ms": pct(last, 99),
            "max_ms": max(last) if last else None, "answered": len(last), "robots": per}


# ----------------------------------------------------------------------------- the whole loop


def variant_cell(cell_path: str, folder: Path, *, rate: float | None = None, loop: bool = True) -> str:
    """The cell at another rate with its programs looping, written into ``folder`` beside links to everything
    its own folder holds (its meshes resolve as before)."""
    import yaml

    src = Path(cell_path).resolve()
    for item in src.parent.iterdir():
        if item.name != src.name and not (folder / item.name).exists():
            (folder / item.name).symlink_to(item)
    doc = yaml.safe_load(src.read_text())
    if rate is not None:
        doc["rate_hz"] = rate
    if loop:
        for r in doc["robots"]:
            r.setdefault("program", {})["loop"] = True
    path = folder / f"{src.stem}-{rate or doc.get('rate_hz')}hz.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return str(path)


def loop_run(cell_path: str, rate: float, seconds: float, tuned: bool = False) -> dict:
    """``cellguard run`` of the cell at ``rate`` with its programs looping, recorded; figures from the trace."""
    folder = Path(tempfile.mkdtemp(prefix="cellguard-bench-loop-"))
    cell = variant_cell(cell_path, folder, rate=rate)
    trace = folder / "run.mcap"
    logs = folder / "logs"
    args = [sys.executable, "-m", "services.cli", "run", cell, "--duration", str(seconds), "--record", str(trace), "--json",
            "--listen", f"tcp/127.0.0.1:{_free_port()}", "--logs", str(logs), "--timeout", str(seconds + 60), "--no-truth"]
    if tuned:
        args += ["--pin-workers", "--cpu-latency-us", "0"]
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT))
    out = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=seconds + 600, env=env)
    if out.returncode != 0:
        return {"rate_hz": rate, "error": (out.stderr.strip().splitlines() or ["?"])[-1]}
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    res = trace_figures(str(trace))
    res.update({"rate_hz": rate, "seconds": seconds, "tuned": tuned, "summary_latency_ms": summary.get("latency_ms"),
                "cpu_percent": summary.get("cpu_percent", {}),
                "nuisance_holds": sum(r.get("nuisance_holds", 0) for r in summary.get("robots", {}).values())})
    gw = (logs / "gateway.log")
    if gw.exists():
        import re

        m = re.search(r"poll rtt p50 ([\d.]+) ms p99 ([\d.]+) ms", gw.read_text(errors="replace"))
        if m:
            res["poll_rtt_p50_ms"], res["poll_rtt_p99_ms"] = float(m[1]), float(m[2])
    for f in sorted(logs.glob("*.log")):
        f.unlink()
    trace.unlink(missing_ok=True)
    return res


def trace_figures(path: str) -> dict:
    """From a recorded run: joints received -> command sent (p50, p99, max), cycles held for load, inexact reports,
    command round trip, per-hop medians."""
    from services.replay.check import _load

    msgs = _load(path)
    joints = [js for _, k, _, m in msgs if k.kind == "joints" for js in m.robots]
    if not joints:
        return {"error": "no joints in the trace"}
    last_rx = max(j.received_ns for j in joints)
    cmds = [m for _, k, _, m in msgs if k.kind == "command"]
    lat = [c.latency_ns / 1e6 for c in cmds if c.override_cycle >= 0 and c.latency_ns > 0]
    rtt = [c.rtt_ns / 1e6 for c in cmds if c.acked]
    # Held for load: from each robot's first decision on data (before it, every robot is held until data comes),
    # until the last joints came in (after it the gateway is gone and the deadline holds are the shutdown's).
    started: dict[str, int] = {}
    held = 0
    for _, k, _, m in sorted(((t, k, tp, m) for t, k, tp, m in msgs if k.kind == "override"), key=lambda x: x[3].stamp_ns):
        if m.stamp_ns > last_rx:
            continue
        if m.reason not in LOAD_REASONS:
            started.setdefault(m.robot, m.stamp_ns)
        elif m.hold and m.robot in started:
            held += 1
    first_cmd = min((c.stamp_ns for c in cmds if c.override_cycle >= 0), default=None)
    gw_held = sum(1 for c in cmds if c.override_cycle < 0 and c.reason == "deadline" and first_cmd is not None
                  and first_cmd < c.stamp_ns <= last_rx)
    reports = [m for _, k, _, m in msgs if k.kind == "distance"]
    inexact = [r for r in reports if not r.all_exact]
    return {
        "p50_ms": pct(lat, 50), "p99_ms": pct(lat, 99), "max_ms": max(lat) if lat else None, "commands": len(lat),
        "held_for_load": held + gw_held, "held_by_decider": held, "held_by_gateway": gw_held,
        "cycles": len({j.cycle for j in joints}), "reports": len(reports),
        "inexact_share": len(inexact) / len(reports) if reports else None,
        "gap_p99_mm": pct([r.gap * 1e3 for r in reports if not r.exact], 99),  # the world minimum's gap (own pairs say none)
        "compute_p50_ms": pct([r.compute_ns / 1e6 for r in reports], 50), "compute_p99_ms": pct([r.compute_ns / 1e6 for r in reports], 99),
        "command_rtt_p50_ms": pct(rtt, 50), "command_rtt_p99_ms": pct(rtt, 99),
        "hops": hops(msgs),
    }


def hops(msgs) -> dict:
    """Per robot and hop (joints -> distance -> override, distance -> closest, and joints -> override): median and p99 in
    ms of the recorder's receive times, and how many cycles. No closest -> override: with the aggregation in the decider
    (``cellguard run``) the Override goes out first, before the Closest it was decided on; with a standalone aggregator
    distance -> override spans both of its hops."""
    seen: dict = defaultdict(dict)
    for t, k, _, m in msgs:
        if k.kind == "joints":
            for js in m.robots:  # one message a cycle: every robot's joints arrived with it
                seen[(js.robot, js.cycle)].setdefault("joints", t)
        elif k.kind in ("distance", "closest", "override"):
            seen[(m.robot, m.cycle)].setdefault(k.kind, t)
    pairs = [("joints", "distance"), ("distance", "override"), ("distance", "closest"), ("joints", "override")]
    by = defaultdict(list)
    for (robot, _), st in seen.items():
        for a, b in pairs:
            if a in st and b in st:
                by[(robot, f"{a}->{b}")].append((st[b] - st[a]) / 1e6)
    out: dict = defaultdict(dict)
    for (robot, hop), v in sorted(by.items()):
        out[robot][hop] = {"median_ms": pct(v, 50), "p99_ms": pct(v, 99), "cycles": len(v)}
    return dict(out)


# ----------------------------------------------------------------------------- recorder


def recorder_live(topics: int, rate: float, seconds: float) -> dict:
    """``topics`` publishers on the cell's joints key, each a one-robot CellJoints (a JointState and some 60 bytes) at ``rate``
    Hz (congestion control BLOCK, so any gap is the recorder's), into a ``cellguard record`` process; published,
    recorded, lost, messages per second recorded, the recorder's CPU. (One joints key a cell since schema version 4:
    before, each publisher had its own robot's key.)"""
    import zenoh

    from protocol import keys
    from protocol.messages import CellJoints, JointState, encode
    from services.common.zenoh_io import make_config
    from services.common.trace import read_messages

    cell = "two_arm"

    def joint(robot: str, cycle: int, t: int) -> bytes:
        return encode(CellJoints(cell=cell, cycle=cycle, robots=(
            JointState(cell=cell, robot=robot, cycle=cycle, stamp_ns=t, received_ns=t, positions=(0.1 * (cycle % 7),) * 6,
                       velocities=(0.2,) * 6, override=1.0, state="RUN"),)))

    folder = Path(tempfile.mkdtemp(prefix="cellguard-bench-rec-"))
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = _Proc(["router", "--listen", endpoint], folder, "router")
    out = folder / "bench.mcap"
    rec = None
    try:
        router.wait_for("router listening")
        rec = _Proc(["record", str(CELLS / "two_arm.yaml"), "-o", out, "--connect", endpoint], folder, "recorder")
        rec.wait_for("recorder ready")
        session = zenoh.open(make_config(None, [endpoint], [], "peer"))
        robots = [f"r{i}" for i in range(topics)]
        pubs = {r: session.declare_publisher(keys.joints(cell), encoding=zenoh.Encoding("json"),
                                             congestion_control=zenoh.CongestionControl.BLOCK) for r in robots}
        time.sleep(1.0)
        period = 1.0 / rate
        cycles = int(seconds * rate)
        cpu0 = rec.cpu_s()
        t_start = time.monotonic()
        for c in range(cycles):
            due = t_start + c * period
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)
            stamp = time.time_ns()
            for r in robots:
                pubs[r].put(joint(r, c, stamp))
        t_end = time.monotonic()
        time.sleep(0.3)
        cpu = rec.cpu_s() - cpu0
        rec.stop()
        rec = None
        session.close()
    finally:
        if rec is not None:
            rec.stop()
        router.stop()
    recorded = sum(1 for _, ch, _ in read_messages(str(out)) if ch.metadata.get("kind") == "joints")
    published = cycles * topics
    out.unlink(missing_ok=True)
    span = t_end - t_start
    return {"topics": topics, "rate_hz": rate, "seconds": span, "published": published, "recorded": recorded,
            "lost": published - recorded, "msgs_per_s": recorded / span, "cpu": cpu / span}


# ----------------------------------------------------------------------------- scaling


def row_cell(n: int, folder: Path, rate: float = 100.0) -> str:
    """A generated cell: ``n`` UR5s (gripper, the shipped UR5's self-collision exclusions) in a row 0.9 m apart facing
    alternately, each sweeping its arm on a looping program of its own phase, a block behind the row."""
    import yaml

    ur5 = next(r for r in yaml.safe_load((CELLS / "two_arm.yaml").read_text())["robots"] if r["id"] == "ur5")
    robots = []
    for i in range(n):
        a, b = -2.2 + 0.25 * (i % 3), -0.9 - 0.2 * (i % 2)
        yaw = 0.0 if i % 2 == 0 else 3.141592653589793
        robots.append({
            "id": f"ur5_{i}", "urdf": ur5["urdf"], "base": {"xyz": [0.9 * i, 0.0, 0.0], "rpy": [0.0, 0.0, yaw]},
            "geometry": "collision",
            "tool": {**ur5["tool"], "mesh": str(CELLS / "meshes" / "gripper.stl")},
            "braking": ur5["braking"], "self_collision": ur5["self_collision"],
            "program": {"loop": True, "waypoints": [
                {"q": [a, -1.6, 1.4, -1.37, -1.57, 0.0]},
                {"q": [b, -1.22, 1.318, -1.669, -1.57, 0.0], "t": 2.0 + 0.3 * (i % 3)},
                {"q": [a, -1.6, 1.4, -1.37, -1.57, 0.0], "t": 4.0 + 0.6 * (i % 3)}]},
        })
    doc = {"cell": f"row{n}", "rate_hz": rate, "robots": robots,
           "obstacles": [{"id": "block", "shape": "box", "size": [0.9 * n, 0.2, 1.2], "pose": {"xyz": [0.45 * (n - 1), 0.75, 0.6]},
                          "dynamic": False}],
           "policy": {"kind": "constant", "law": "linear"}}
    path = folder / f"row{n}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return str(path)


def scaling(counts: list[int], seconds: float, tuned: bool) -> list[dict]:
    folder = Path(tempfile.mkdtemp(prefix="cellguard-bench-rows-"))
    out = []
    for n in counts:
        log(f"  scaling: {n} robots ...")
        r = closest_latency(row_cell(n, folder), 100.0, seconds, tuned)
        cpus = [x["cpu"] for x in r["robots"].values()]
        out.append({"robots": n, "rate_hz": 100.0, "p50_ms": r["p50_ms"], "p99_ms": r["p99_ms"], "cpu_per_robot": float(np.mean(cpus)),
                    "cpu_total": float(np.sum(cpus)), "answered": r["answered"], "cycles": r["cycles"]})
    return out


# ----------------------------------------------------------------------------- the command


def measure(args) -> dict:
    quick = args.quick
    parts = PARTS if not args.only else tuple(p.strip() for p in args.only.split(","))
    unknown = set(parts) - set(PARTS)
    if unknown:
        raise ValueError(f"--only: unknown parts {', '.join(sorted(unknown))} (expected some of {', '.join(PARTS)})")
    seconds = args.seconds or (5.0 if quick else 60.0)
    rates = [float(x) for x in args.rates.split(",")]
    result: dict = {"machine": machine(), "quick": quick,
                    "command": "cellguard bench" + (" --quick" if quick else "") + (" --tuned" if args.tuned else "")}
    t_all = time.monotonic()
    if "engine" in parts:
        result["engine"] = {}
        for name in ("two_arm", "panel"):
            log(f"engine: {name} at 100 and 250 Hz ...")
            result["engine"][name] = engine_cell(str(CELLS / f"{name}.yaml"), [100.0, 250.0], every=100 if quick else 10)
    if "latency" in parts:
        log("joints -> Closest: two_arm at 250 Hz ...")
        result["joints_to_closest"] = closest_latency(str(CELLS / "two_arm.yaml"), 250.0, 3.0 if quick else 20.0, args.tuned)
    if "loop" in parts:
        result["loop"] = {}
        for rate in rates:
            log(f"loop: cellguard run two_arm at {rate:g} Hz for {seconds:g} s, recorded ...")
            result["loop"][f"{rate:g}"] = loop_run(str(CELLS / "two_arm.yaml"), rate, seconds, args.tuned)
        ok = [float(k) for k, v in result["loop"].items() if v.get("held_for_load") == 0]
        result["max_rate_hz"] = max(ok) if ok else None
        if not quick and ok and len(ok) < len(rates):
            # between the highest rate that held nothing and the next one up, twice halfway
            lo = max(ok)
            hi = min(float(k) for k, v in result["loop"].items() if float(k) > lo)
            for _ in range(2):
                mid = round((lo + hi) / 2)
                log(f"loop: {mid} Hz (between {lo:g} and {hi:g}) ...")
                r = result["loop"][f"{mid:g}"] = loop_run(str(CELLS / "two_arm.yaml"), mid, seconds, args.tuned)
                lo, hi = (mid, hi) if r.get("held_for_load") == 0 else (lo, mid)
            result["max_rate_hz"] = lo
    if "recorder" in parts:
        topics = 8 if quick else 64
        log(f"recorder: {topics} publishers x 500 Hz ...")
        result["recorder"] = recorder_live(topics, 500.0, 3.0 if quick else 5.0)
    if "scaling" in parts:
        log("scaling: generated cells, one worker per robot, 100 Hz ...")
        result["scaling"] = scaling([2, 4, 6, 8], 2.0 if quick else 10.0, args.tuned)
    result["machine"]["load_avg_end"] = [round(x, 2) for x in os.getloadavg()]
    result["seconds"] = time.monotonic() - t_all
    return result


def _ms(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def table(r: dict) -> str:
    m = r["machine"]
    lines = [f"cellguard bench{' --quick' if r['quick'] else ''}: {m['cpu']}, {m['usable_cores']} cores, Python {m['python']}, "
             f"load {m['load_avg']} -> {m.get('load_avg_end')}, {r['seconds']:.0f} s"]
    if "engine" in r:
        lines.append("engine (budgeted, FK included) vs the exhaustive python-fcl loop, per robot at 100 / 250 Hz:")
        lines.append(f"  {'cell':8s} {'robot':6s} {'Hz':>4s} {'median':>7s} {'p99':>7s} {'max':>7s} {'budget':>7s} {'inexact':>8s} "
                     f"{'(world':>7s} {'self)':>6s} {'gap p99':>8s} {'exhaust.':>9s} {'speed-up':>8s}  equal")
        for cell, robots in r["engine"].items():
            for rid, e in robots.items():
                for hz, x in e["by_rate"].items():
                    gp = "-" if x["gap_p99_mm"] is None else f"{x['gap_p99_mm']:.1f}mm"
                    lines.append(f"  {cell:8s} {rid:6s} {hz:>4s} {_ms(x['median_ms']):>7s} {_ms(x['p99_ms']):>7s} {_ms(x['max_ms']):>7s} "
                                 f"{_ms(x['budget_ms']):>7s} {100 * x['inexact_share']:7.1f}% {100 * x['world_inexact_share']:6.1f}% "
                                 f"{100 * x['self_inexact_share']:5.1f}% {gp:>8s} {_ms(x['exhaustive_median_ms']):>9s} "
                                 f"{(x['speedup'] or 0):7.0f}x  {x['equal']}")
        lines.append("  (ms; inexact: queries that ended on a proven lower bound when the budget ran out, in a link's minimum (world)"
                     " or the self pair; gap: how far the true minimum may lie above the bound)")
    if "joints_to_closest" in r:
        j = r["joints_to_closest"]
        lines.append(f"joints published -> Closest published, {j['cell']} at {j['rate_hz']:g} Hz{' (tuned)' if j['tuned'] else ''}: "
                     f"p50 {_ms(j['p50_ms'])} ms, p99 {_ms(j['p99_ms'])} ms, max {_ms(j['max_ms'])} ms "
                     f"({j['answered']} of {j['cycles']} cycles answered)")
    if "loop" in r:
        lines.append("loop, cellguard run two_arm (programs looping, recorder on): joints received -> override sent at the gateway")
        lines.append(f"  {'Hz':>5s} {'p50':>7s} {'p99':>7s} {'max':>8s} {'held for load':>14s} {'nuisance':>9s} {'inexact':>8s} {'cycles':>7s}")
        for hz, x in sorted(r["loop"].items(), key=lambda kv: float(kv[0])):
            if "error" in x:
                lines.append(f"  {hz:>5s} failed: {x['error']}")
                continue
            share = "-" if x["inexact_share"] is None else f"{100 * x['inexact_share']:.1f}%"
            lines.append(f"  {hz:>5s} {_ms(x['p50_ms']):>7s} {_ms(x['p99_ms']):>7s} {_ms(x['max_ms']):>8s} {x['held_for_load']:>14d} "
                         f"{x.get('nuisance_holds', 0):>9d} {share:>8s} {x['cycles']:>7d}")
        lines.append(f"  highest rate run with no cycle held for load: {r.get('max_rate_hz') or 'none'} Hz "
                     "(nuisance: holds for late data that began with nothing within d_max)")
        for hz, x in sorted(r["loop"].items(), key=lambda kv: float(kv[0])):
            if x.get("cpu_percent"):
                cpus = sorted(x["cpu_percent"].items(), key=lambda kv: -kv[1])
                lines.append(f"  CPU at {hz} Hz, % of one core: " + ", ".join(f"{n} {v:.0f}" for n, v in cpus)
                             + f"; all {sum(v for _, v in cpus):.0f} of {100 * (os.cpu_count() or 1)}")
    if "recorder" in r:
        x = r["recorder"]
        lines.append(f"recorder: {x['topics']} publishers x {x['rate_hz']:g} Hz: {x['msgs_per_s']:,.0f} msg/s recorded, {x['lost']} lost "
                     f"of {x['published']}, recorder CPU {100 * x['cpu']:.0f} %")
    if "scaling" in r:
        lines.append("scaling, generated rows of UR5s, one worker per robot, 100 Hz: joints -> the cycle's last Closest")
        for x in r["scaling"]:
            lines.append(f"  {x['robots']} robots: p50 {_ms(x['p50_ms'])} ms, p99 {_ms(x['p99_ms'])} ms, CPU per robot "
                         f"{100 * x['cpu_per_robot']:.0f} % of a core ({x['answered']} of {x['cycles']} cycles answered)")
    return "\n".join(lines)


def print_hops(path: str) -> None:
    from services.replay.check import _load

    for robot, hs in hops(_load(path)).items():
        for hop, x in hs.items():
            a, _, b = hop.partition("->")
            print(f"{robot:6s} {a:>8s} -> {b:<8s} median {x['median_ms']:6.2f} ms  p99 {x['p99_ms']:6.2f} ms  ({x['cycles']} cycles)")


def run(args) -> int:
    if args.trace:
        if not Path(args.trace).is_file():
            print(f"error: {args.trace}: no such file", file=sys.stderr)
            return 2
        print_hops(args.trace)
        return 0
    try:
        result = measure(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    text = json.dumps(result)
    if args.output:
        Path(args.output).write_text(text + "\n")
    print(text if args.json else table(result), flush=True)
    return 0
