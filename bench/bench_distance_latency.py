"""Benchmark: JointState published -> Closest published, for both robots of a cell, at the cell rate.

Starts a Zenoh router, one worker per robot and the aggregator as real processes; this
process publishes the joints of every robot each cycle (along the programs, at full speed)
and times each robot's Closest for that cycle. "Published" is the Zenoh timestamp the
publishing session puts on a sample (the services run with timestamping enabled through a
Zenoh config file, as any deployment can); "received" is when this process got the sample,
one hop later; a cycle's joints count as published just before the first robot's are put.
Prints median and p99 of both. This process takes as little CPU from the services as it can
(every sample received costs a process about 0.1 ms of CPU here): the joints of every cycle are
computed before the timed loop, it decodes only the few fields it needs, and it does not listen
to its own joints; --breakdown also listens to the workers' reports to print where the time
goes (two more samples a cycle, which the services' two cores feel).
--pin puts each worker on its own CPU (as `cellguard run --pin-workers` does); --cpu-latency-us 0
has the services keep idle CPUs polling (as `--cpu-latency-us` on any cycle service does).
usage: python bench/bench_distance_latency.py [CELL] [--seconds S] [--rate HZ] [--pin] [--cpu-latency-us US] [--breakdown]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgspec
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from protocol import keys  # noqa: E402
from protocol.messages import JointState, encode  # noqa: E402
from services.common.cell import load_cell  # noqa: E402
from services.common.program import trajectory  # noqa: E402
from services.common.zenoh_io import make_config  # noqa: E402
from services.launcher.main import free_port, worker_cpus  # noqa: E402


class _ClosestHead(msgspec.Struct):
    """The fields of a Closest this process needs (msgspec skips the rest of the message)."""

    robot: str
    cycle: int
    complete: bool


class _ReportHead(msgspec.Struct):
    robot: str
    cycle: int
    compute_ns: int


def start(args, ready):
    p = subprocess.Popen([sys.executable, "-m", "services.cli", *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True, start_new_session=True)
    line = p.stdout.readline()
    if ready not in line:
        raise SystemExit(f"{args[0]} did not start: {line}{p.stdout.read()}")
    return p


def main() -> int:
    import zenoh

    ap = argparse.ArgumentParser()
    ap.add_argument("cell", nargs="?", default=str(ROOT / "cells" / "two_arm.yaml"))
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=None)
    ap.add_argument("--pin", action="store_true", help="pin each worker to its own CPU")
    ap.add_argument("--cpu-latency-us", type=int, metavar="US", help="the services hold this CPU wake-up latency request (PM QoS)")
    ap.add_argument("--breakdown", action="store_true", help="also time the workers' reports (costs the services CPU)")
    a = ap.parse_args()
    cell = load_cell(a.cell)
    rate = a.rate or cell.rate_hz
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    zconf = Path(tempfile.mkdtemp(prefix="cellguard-bench-")) / "zenoh.json5"
    zconf.write_text('{mode: "peer", timestamping: {enabled: true}}\n')
    procs = [start(["router", "--listen", endpoint], "router listening")]
    try:
        qos = [] if a.cpu_latency_us is None else ["--cpu-latency-us", str(a.cpu_latency_us)]
        cpus = worker_cpus(len(cell.robots), os.sched_getaffinity(0)) if a.pin else [None] * len(cell.robots)
        for r, cpu in zip(cell.robots, cpus):
            pin = [] if cpu is None else ["--cpus", str(cpu)]
            procs.append(start(["worker", a.cell, "--robot", r.id, *pin, *qos, "-c", str(zconf), "--connect", endpoint], "ready"))
        procs.append(start(["aggregator", a.cell, *qos, "-c", str(zconf), "--connect", endpoint], "aggregator ready"))
        z = zenoh.open(make_config(str(zconf), [endpoint], [], "peer"))
        sent: dict[int, int] = {}  # cycle -> published (the first robot's joints)
        got: dict[str, dict[int, int]] = {r.id: {} for r in cell.robots}  # received
        pub_at: dict[str, dict[int, int]] = {r.id: {} for r in cell.robots}  # published
        complete = {r.id: 0 for r in cell.robots}

        def published(s) -> int:
            return s.timestamp.get_time_as_ntp64().as_nanos()

        head_closest = msgspec.json.Decoder(_ClosestHead)
        head_report = msgspec.json.Decoder(_ReportHead)

        def on_closest(s):
            t = time.time_ns()
            c = head_closest.decode(s.payload.to_bytes())
            got[c.robot][c.cycle] = t
            pub_at[c.robot][c.cycle] = published(s)
            complete[c.robot] += c.complete

        reports: dict[tuple[str, int], tuple[int, int]] = {}

        def on_report(s):
            rep = head_report.decode(s.payload.to_bytes())
            reports[(rep.robot, rep.cycle)] = (published(s), rep.compute_ns)

        subs = [z.declare_subscriber(keys.all_closest(cell.name), on_closest)]
        if a.breakdown:
            subs.append(z.declare_subscriber(keys.all_distances(cell.name), on_report))
        pubs = {r.id: z.declare_publisher(keys.joints(cell.name, r.id)) for r in cell.robots}
        trajs = {r.id: trajectory(r) for r in cell.robots}
        span = max(t.duration for t in trajs.values())
        period = 1.0 / rate
        n = int(a.seconds * rate)
        joints = [[(r.id, tuple(map(float, trajs[r.id].position(tau))), tuple(map(float, trajs[r.id].velocity(tau))))
                   for r in cell.robots] for tau in ((c * period) % span for c in range(n))]
        time.sleep(1.0)
        t0 = time.perf_counter()
        for cycle in range(n):
            stamp = time.time_ns()
            sent[cycle] = stamp
            for rid, q, qd in joints[cycle]:
                msg = JointState(cell=cell.name, robot=rid, cycle=cycle, stamp_ns=stamp, received_ns=stamp, positions=q,
                                 velocities=qd, override=1.0, state="RUN")
                pubs[rid].put(encode(msg))
            next_t = t0 + (cycle + 1) * period
            while (d := next_t - time.perf_counter()) > 0:
                time.sleep(min(d, 0.001))
        time.sleep(0.5)
        for x in subs:
            x.undeclare()
        z.close()
    finally:
        for p in reversed(procs):  # the router last
            os.killpg(p.pid, signal.SIGTERM)
            try:
                tail = p.communicate(timeout=10)[0].strip().splitlines()
                if tail and p is not procs[0]:
                    print("  " + tail[-1])
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
    warm = int(rate)  # skip the first second
    cycles = [c for c in sorted(sent) if c >= warm]

    def pct(v) -> str:
        v = np.asarray(v, dtype=float) / 1e6
        return f"median {np.median(v):.3f} ms  p99 {np.percentile(v, 99):.3f} ms" if len(v) else "no samples"

    qos_text = "" if a.cpu_latency_us is None else f", CPU wake-up latency <= {a.cpu_latency_us} us"
    print(f"cell {cell.name}: {n} cycles at {rate:g} Hz, workers {'pinned to CPUs ' + ','.join(map(str, cpus)) if a.pin else 'not pinned'}{qos_text}")
    print("JointState published -> Closest published:")
    for rid in got:
        v = [pub_at[rid][c] - sent[c] for c in cycles if c in pub_at[rid]]
        print(f"  {rid:6s} {pct(v)}  ({len(v)} of {n - warm} cycles answered, {complete[rid]} complete)")
    both = [max(pub_at[r][c] for r in got) - sent[c] for c in cycles if all(c in pub_at[r] for r in got)]
    print(f"  both   {pct(both)}")
    print("JointState published -> Closest received here (one hop more):")
    both_rx = [max(got[r][c] for r in got) - sent[c] for c in cycles if all(c in got[r] for r in got)]
    print(f"  both   {pct(both_rx)}")
    if not a.breakdown:
        return 0
    print("where the time goes, median / p99: joints published -> report published (its compute) | report -> closest published")
    for rid in got:
        keys_ = [c for c in cycles if (rid, c) in reports and c in pub_at[rid]]
        w = np.array([reports[(rid, c)][0] - sent[c] for c in keys_]) / 1e6
        comp = np.array([reports[(rid, c)][1] for c in keys_]) / 1e6
        agg = np.array([pub_at[rid][c] - reports[(rid, c)][0] for c in keys_]) / 1e6
        print(f"  {rid:6s} " + " | ".join(f"{np.median(x):.3f} / {np.percentile(x, 99):.3f} ms" for x in (w, comp, agg)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
