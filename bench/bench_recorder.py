"""Benchmark: the recorder's write throughput offline, and its loss live at 500 Hz on N topics.

Offline: TraceWriter on pre-encoded JointStates (what the recorder does per sample, Zenoh aside),
then read_messages on the result. Live: a router and a `cellguard record` process; this process
publishes N JointState topics at RATE Hz each (congestion control BLOCK, so any gap is the
recorder's), stops the recorder with SIGTERM (or kill -9 with --kill9) and counts per topic:
published, recorded, lost, cycle gaps, the recorder's CPU, and with --kill9 how much of the run
before the kill is missing.
usage: python bench/bench_recorder.py [--topics 2,8,32] [--rate 500] [--seconds 5] [--kill9]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from protocol import keys  # noqa: E402
from protocol.messages import JointState, encode  # noqa: E402
from services.recorder.core import TraceWriter, read_info, read_messages  # noqa: E402

CELL = "two_arm"
TWO_ARM = str(ROOT / "cells" / "two_arm.yaml")


def joint(robot: str, cycle: int, t: int) -> bytes:
    return encode(JointState(cell=CELL, robot=robot, cycle=cycle, stamp_ns=t, received_ns=t, positions=(0.1 * (cycle % 7),) * 6,
                             velocities=(0.2,) * 6, override=1.0, state="RUN"))


def offline(n: int = 200_000) -> None:
    payloads = [joint(f"r{i % 8}", i, 1_700_000_000_000_000_000 + i * 250_000) for i in range(4096)]
    key_of = [keys.joints(CELL, f"r{i % 8}") for i in range(4096)]
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "w.mcap")
        with open(path, "wb") as f:
            tw = TraceWriter(f)
            t0 = time.perf_counter()
            for i in range(n):
                j = i & 4095
                tw.write(key_of[j], payloads[j], 1_700_000_000_000_000_000 + i * 250_000)
                if i % 2000 == 1999:
                    tw.flush(i)  # the live recorder flushes every 0.25 s; this is far more often
            tw.finish(n)
            dt = time.perf_counter() - t0
        size = os.path.getsize(path)
        raw = sum(len(payloads[i & 4095]) for i in range(n))
        t1 = time.perf_counter()
        m = sum(1 for _ in read_messages(path))
        rt = time.perf_counter() - t1
    print(f"offline write: {n / dt:,.0f} msg/s ({raw / dt / 1e6:.1f} MB/s of JSON, validated, zstd), "
          f"file {size / 1e6:.2f} MB for {raw / 1e6:.1f} MB of payload (x{raw / size:.1f})")
    print(f"offline read : {m / rt:,.0f} msg/s with read_messages")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cli(args, log):
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "services.cli", *map(str, args)], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env)


def wait_for(path: Path, text: str, timeout=30.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if text in path.read_text(errors="replace"):
            return
        time.sleep(0.05)
    raise SystemExit(f"no {text!r} in {path}:\n{path.read_text()}")


def cpu_s(pid: int) -> float:
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def live(topics: int, rate: float, seconds: float, kill9: bool) -> None:
    import zenoh

    from services.common.zenoh_io import make_config

    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        rlog, clog = open(d / "router.log", "wb"), open(d / "rec.log", "wb")
        router = cli(["router", "--listen", endpoint], rlog)
        wait_for(d / "router.log", "router listening")
        out = d / "bench.mcap"
        rec = cli(["record", TWO_ARM, "-o", out, "--connect", endpoint], clog)
        wait_for(d / "rec.log", "recorder ready")
        session = zenoh.open(make_config(None, [endpoint], [], "peer"))
        robots = [f"r{i}" for i in range(topics)]
        pubs = {r: session.declare_publisher(keys.joints(CELL, r), encoding=zenoh.Encoding("json"),
                                             congestion_control=zenoh.CongestionControl.BLOCK) for r in robots}
        time.sleep(1.0)  # let the subscription reach us
        period = 1.0 / rate
        cycles = int(seconds * rate)
        cpu0 = cpu_s(rec.pid)
        t_start = time.monotonic()
        late = 0
        kill_at = int(0.7 * cycles) if kill9 else -1
        kill_ns = 0
        cpu = None
        for c in range(cycles):
            if c == kill_at:  # mid-run, while samples keep coming
                cpu = cpu_s(rec.pid) - cpu0
                kill_ns, kill_mono = time.time_ns(), time.monotonic()
                rec.send_signal(signal.SIGKILL)
            due = t_start + c * period
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)
            elif now - due > period:
                late += 1
            stamp = time.time_ns()
            for r in robots:
                pubs[r].put(joint(r, c, stamp))
        t_end = time.monotonic()
        if not kill9:
            time.sleep(0.3)
            cpu = cpu_s(rec.pid) - cpu0
            rec.send_signal(signal.SIGTERM)
        rec.wait(30)
        session.close()
        router.terminate()
        router.wait(10)
        seqs: dict[str, list[int]] = defaultdict(list)
        last_log = 0
        for _, ch, m in read_messages(out):
            if ch.metadata.get("kind") == "joints":
                seqs[ch.topic].append(json.loads(m.data)["cycle"])
                last_log = max(last_log, m.log_time)
        info = read_info(out)
        recorded = sum(len(v) for v in seqs.values())
        published = (kill_at if kill9 else cycles) * topics
        gaps = sum(sum(1 for a, b in zip(v, v[1:]) if b != a + 1) for v in seqs.values())
        missing_head = sum(min(v) for v in seqs.values() if v) + sum(cycles for r in robots if keys.joints(CELL, r) not in seqs)
        missing_tail = sum((kill_at if kill9 else cycles) - 1 - max(v) for v in seqs.values() if v)
        pub_rate = cycles * topics / (t_end - t_start)
        busy = (kill_mono if kill9 else t_end) - t_start
        line = (f"live {topics:3d} topics x {rate:.0f} Hz = {pub_rate:7,.0f} msg/s for {t_end - t_start:.1f} s: published {published}, "
                f"recorded {recorded}, lost {published - recorded} (head {missing_head}, gaps {gaps}, tail {missing_tail}), "
                f"recorder CPU {100 * cpu / busy:.0f}%, file {os.path.getsize(out) / 1e6:.2f} MB, "
                f"{'complete' if info.complete else 'cut'}; publisher late cycles {late}")
        if kill9:
            line += f"; kill -9 mid-run: the last {(kill_ns - last_log) / 1e9:.3f} s before the kill are missing"
        print(line, flush=True)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--topics", default="2,8,32", help="comma-separated topic counts (default 2,8,32)")
    ap.add_argument("--rate", type=float, default=500.0, help="Hz per topic (default 500)")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--kill9", action="store_true", help="end the recorder with kill -9 and report how much was lost")
    ap.add_argument("--no-offline", action="store_true")
    a = ap.parse_args()
    if not a.no_offline:
        offline()
    for n in (int(x) for x in a.topics.split(",")):
        live(n, a.rate, a.seconds, a.kill9)
    return 0


if __name__ == "__main__":
    sys.exit(main())
