"""Benchmark: the gateway's controller poll round trip and cycle rate, with real router, sim and gateway processes.

Starts `cellguard router`, `cellguard sim` and `cellguard gateway` on loopback, acts as the
decider (an Override per robot per cycle, alternating 99 % / 100 % so that every cycle sends
an OVR), and prints numbers, no verdicts:
- JPOS? round trip as the gateway measures it (sent -> reply read), p50/p99;
- achieved cycle rate and cycle gaps, from the JointStates on Zenoh;
- override command round trip (OVR -> ACK) and joints-to-command latency, from ControllerCommands;
- for comparison, the bare JPOS? round trip of a direct TCP client to the simulator.
usage: python bench/bench_gateway_rtt.py [CELL] [--seconds S] [--rate HZ] [--no-decider]
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from protocol import ascii as A  # noqa: E402
from protocol import keys  # noqa: E402
from protocol.messages import ControllerCommand, JointState, Override, decode, encode  # noqa: E402
from services.common.cell import load_cell  # noqa: E402
from services.common.zenoh_io import make_config  # noqa: E402
from services.launcher.main import free_port  # noqa: E402


def pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(len(xs) * q))] if xs else float("nan")


class Service:
    def __init__(self, args, logdir):
        self.log_path = Path(logdir) / f"{args[0]}.log"
        self.log = open(self.log_path, "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT))
        self.p = subprocess.Popen([sys.executable, "-m", "services.cli", *map(str, args)], cwd=ROOT, stdout=self.log,
                                  stderr=subprocess.STDOUT, env=env)

    def text(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_for(self, needle, timeout=30.0):
        end = time.monotonic() + timeout
        while needle not in self.text():
            if self.p.poll() is not None or time.monotonic() > end:
                raise SystemExit(f"no {needle!r}:\n{self.text()}")
            time.sleep(0.05)

    def stop(self):
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(10)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
        self.log.close()


def direct_rtt(port: int, n: int = 2000) -> list[float]:
    s = socket.create_connection(("127.0.0.1", port))
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    buf = A.LineBuffer()
    out = []
    for i in range(n):
        t = time.perf_counter()
        s.sendall(A.encode_request(A.JointRequest(i)))
        lines = []
        while not lines:
            lines = buf.feed(s.recv(65536))
        out.append((time.perf_counter() - t) * 1e3)
    s.close()
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("cell", nargs="?", default=str(ROOT / "cells" / "two_arm.yaml"))
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, help="gateway poll rate (default: the cell's)")
    ap.add_argument("--no-decider", action="store_true", help="publish no overrides (the robots get held by the deadline)")
    a = ap.parse_args()
    cell = load_cell(a.cell)
    robots = [r.id for r in cell.robots]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()
    logdir = tempfile.mkdtemp(prefix="bench_gateway_")
    services = []
    try:
        services.append(Service(["router", "--listen", endpoint], logdir))
        services[-1].wait_for("router listening")
        sim = Service(["sim", a.cell, "--port", port, "--connect", endpoint, "--start", "hold"], logdir)
        services.append(sim)
        sim.wait_for("sim listening")
        gw_args = ["gateway", a.cell, "--controller", f"127.0.0.1:{port}", "--connect", endpoint]
        if a.rate:
            gw_args += ["--rate", a.rate]
        gw = Service(gw_args, logdir)
        services.append(gw)
        zs = zenoh.open(make_config(None, [endpoint], [], "peer"))
        jsub = zs.declare_subscriber(keys.all_joints(cell.name), zenoh.handlers.FifoChannel(1_000_000))
        csub = zs.declare_subscriber(keys.all_commands(cell.name), zenoh.handlers.FifoChannel(1_000_000))
        pubs = {r: zs.declare_publisher(keys.override(cell.name, r)) for r in robots}
        gw.wait_for("gateway connected to")
        seen: dict[int, set] = {}
        joints, commands = [], []
        t_end = time.monotonic() + 1.0 + a.seconds
        t_start_ns = time.time_ns() + int(1e9)  # the first second is warm-up
        while time.monotonic() < t_end:
            got = False
            while (s := jsub.try_recv()) is not None:
                got = True
                js = decode(s.payload.to_bytes(), JointState)
                joints.append(js)
                have = seen.setdefault(js.cycle, set())
                have.add(js.robot)
                if len(have) == len(robots) and not a.no_decider:
                    value = 0.99 if js.cycle % 2 else 1.0
                    for r in robots:
                        ov = Override(cell=cell.name, robot=r, cycle=js.cycle, stamp_ns=time.time_ns(), value=value, hold=False,
                                      policy="constant", law="bench", distance=1.0, d_min=0.02, d_max=0.45, approaching=False,
                                      reason="clear")
                        pubs[r].put(encode(ov))
            while (s := csub.try_recv()) is not None:
                got = True
                commands.append(decode(s.payload.to_bytes(), ControllerCommand))
            if not got:
                time.sleep(0.0002)
        t_stop_ns = time.time_ns()
        gw.stop()
        direct = direct_rtt(port)  # with the gateway gone, so the two do not share the simulator
        summary = re.search(r"poll rtt p50 ([\d.]+) ms p99 ([\d.]+) ms over the last (\d+)", gw.text())
        zs.close()
    finally:
        for s in reversed(services):
            s.stop()

    window = [j for j in joints if j.received_ns >= t_start_ns and j.robot == robots[0]]
    span = (window[-1].received_ns - window[0].received_ns) / 1e9 if len(window) > 1 else float("nan")
    gaps = [(b.received_ns - a_.received_ns) / 1e6 for a_, b in zip(window, window[1:])]
    cmds = [c for c in commands if c.stamp_ns >= t_start_ns and c.acked]
    print(f"cell {cell.name}, {len(robots)} robots, gateway rate {a.rate or cell.rate_hz:g} Hz, {a.seconds:g} s measured, host {os.cpu_count()} cores")
    if summary:
        print(f"JPOS? round trip (gateway):  p50 {float(summary[1]):.3f} ms  p99 {float(summary[2]):.3f} ms  ({summary[3]} polls)")
    print(f"JPOS? round trip (direct):   p50 {pct(direct, 0.5):.3f} ms  p99 {pct(direct, 0.99):.3f} ms  ({len(direct)} polls)")
    if len(window) > 1:
        print(f"achieved cycle rate:         {(window[-1].cycle - window[0].cycle) / span:.1f} Hz  "
              f"(cycle gap p50 {pct(gaps, 0.5):.2f} ms, p99 {pct(gaps, 0.99):.2f} ms, max {max(gaps):.2f} ms)")
    if cmds:
        rtt = [c.rtt_ns / 1e6 for c in cmds]
        lat = [c.latency_ns / 1e6 for c in cmds if c.override_cycle >= 0]
        print(f"OVR -> ACK round trip:       p50 {pct(rtt, 0.5):.3f} ms  p99 {pct(rtt, 0.99):.3f} ms  ({len(cmds)} commands)")
        if lat:
            print(f"joints -> command latency:   p50 {pct(lat, 0.5):.3f} ms  p99 {pct(lat, 0.99):.3f} ms  (via the decider on Zenoh)")
    holds = [c for c in commands if c.hold and t_start_ns <= c.stamp_ns <= t_stop_ns]
    print(f"holds while measuring: {len(holds)} ({', '.join(sorted({c.reason for c in holds})) or 'none'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
