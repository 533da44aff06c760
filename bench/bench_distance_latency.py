"""Benchmark: JointState published -> Closest published, for both robots of a cell, at the cell rate.

Starts a Zenoh router, one worker per robot and the aggregator as real processes; this
process publishes the joints of every robot each cycle (along the programs, at full speed)
and times the arrival of each robot's Closest for that cycle. Prints median and p99.
usage: python bench/bench_distance_latency.py [CELL] [--seconds S] [--rate HZ]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from protocol import keys  # noqa: E402
from protocol.messages import Closest, DistanceReport, JointState, decode, encode  # noqa: E402
from services.common.cell import load_cell  # noqa: E402
from services.common.program import trajectory  # noqa: E402
from services.common.zenoh_io import make_config  # noqa: E402
from services.launcher.main import free_port  # noqa: E402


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
    a = ap.parse_args()
    cell = load_cell(a.cell)
    rate = a.rate or cell.rate_hz
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = [start(["router", "--listen", endpoint], "router listening")]
    try:
        for r in cell.robots:
            procs.append(start(["worker", a.cell, "--robot", r.id, "--connect", endpoint], "ready"))
        procs.append(start(["aggregator", a.cell, "--connect", endpoint], "aggregator ready"))
        z = zenoh.open(make_config(None, [endpoint], [], "peer"))
        sent: dict[int, int] = {}
        got: dict[str, dict[int, int]] = {r.id: {} for r in cell.robots}
        complete = {r.id: 0 for r in cell.robots}

        def on_closest(s):
            t = time.perf_counter_ns()
            c = decode(s.payload.to_bytes(), Closest)
            got[c.robot][c.cycle] = t
            complete[c.robot] += c.complete

        reports: dict[tuple[str, int], tuple[int, int]] = {}

        def on_report(s):
            t = time.perf_counter_ns()
            rep = decode(s.payload.to_bytes(), DistanceReport)
            reports[(rep.robot, rep.cycle)] = (t, rep.compute_ns)

        sub = z.declare_subscriber(keys.all_closest(cell.name), on_closest)
        sub2 = z.declare_subscriber(keys.all_distances(cell.name), on_report)
        pubs = {r.id: z.declare_publisher(keys.joints(cell.name, r.id)) for r in cell.robots}
        time.sleep(1.0)
        trajs = {r.id: trajectory(r) for r in cell.robots}
        span = max(t.duration for t in trajs.values())
        period = 1.0 / rate
        n = int(a.seconds * rate)
        t0 = time.perf_counter()
        for cycle in range(n):
            tau = (cycle * period) % span
            stamp = time.time_ns()
            for r in cell.robots:
                q = trajs[r.id].position(tau)
                qd = trajs[r.id].velocity(tau)
                msg = JointState(cell=cell.name, robot=r.id, cycle=cycle, stamp_ns=stamp, received_ns=stamp, positions=tuple(map(float, q)),
                                 velocities=tuple(map(float, qd)), override=1.0, state="RUN")
                pubs[r.id].put(encode(msg))
            sent[cycle] = time.perf_counter_ns()  # the last robot's joints are out
            next_t = t0 + (cycle + 1) * period
            while (d := next_t - time.perf_counter()) > 0:
                time.sleep(min(d, 0.001))
        time.sleep(0.5)
        sub.undeclare()
        sub2.undeclare()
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
    lat = {rid: np.array([(got[rid][c] - sent[c]) / 1e6 for c in sent if c >= warm and c in got[rid]]) for rid in got}
    both = np.array([(max(got[r][c] for r in got) - sent[c]) / 1e6 for c in sent if c >= warm and all(c in got[r] for r in got)])
    print(f"cell {cell.name}: {n} cycles at {rate:g} Hz; JointState published -> Closest published")
    for rid, v in lat.items():
        print(f"  {rid:6s} median {np.median(v):.3f} ms  p99 {np.percentile(v, 99):.3f} ms  ({len(v)} of {n - warm} cycles answered, {complete[rid]} complete)")
    for rid in got:
        w = np.array([(reports[(rid, c)][0] - sent[c]) / 1e6 for c in sent if c >= warm and (rid, c) in reports])
        comp = np.array([reports[(rid, c)][1] / 1e6 for c in sent if c >= warm and (rid, c) in reports])
        agg = np.array([(got[rid][c] - reports[(rid, c)][0]) / 1e6 for c in sent if c >= warm and (rid, c) in reports and c in got[rid]])
        print(f"  {rid:6s} joints -> report median {np.median(w):.3f} ms (compute {np.median(comp):.3f} ms), report -> closest median {np.median(agg):.3f} ms")
    print(f"  both   median {np.median(both):.3f} ms  p99 {np.percentile(both, 99):.3f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
