"""The README's benchmark commands run and print their numbers (short runs: numbers here are not judged, only produced).

Benchmarks measure; these tests only check that each one works end to end on the real
processes, with the few checks a benchmark makes itself (the engine's exactness, no loss).
"""

from __future__ import annotations

import re
import subprocess
import sys

from conftest import PANEL, ROOT

NUM = r"([0-9]+\.[0-9]+) ms"


def bench(*args, timeout=240):
    out = subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, (out.stdout[-2000:], out.stderr[-2000:])
    return out.stdout


def test_engine_bench_is_exact_and_prints_both_robots():
    out = bench("bench/bench_engine.py", "--rate", "5", "--exhaustive-every", "3")
    for rid in ("ur5", "ur10"):
        row = next(ln for ln in out.splitlines() if ln.strip().startswith(rid))
        assert re.search(rf"engine median {NUM}\s+p99 {NUM}", row), row
    worst = float(re.search(r"worst \|engine - exhaustive\| over all per-link minima: (\S+) m", out).group(1))
    assert worst <= 1e-9


def test_engine_bench_on_the_panel_cell():
    out = bench("bench/bench_engine.py", str(PANEL), "--rate", "4", "--exhaustive-every", "4")
    assert re.search(rf"xarm7\s+engine median {NUM}", out), out


def test_distance_latency_bench_answers_every_robot():
    out = bench("bench/bench_distance_latency.py", "--seconds", "3", "--rate", "50", "--pin", "--cpu-latency-us", "0", "--breakdown")
    rows = {m.group(1): int(m.group(2)) for m in re.finditer(r"^\s+(ur5|ur10)\s+median .* \((\d+) of \d+ cycles answered", out, re.M)}
    assert set(rows) == {"ur5", "ur10"} and min(rows.values()) > 0, out
    assert re.search(rf"both\s+median {NUM}\s+p99 {NUM}", out), out
    assert "pinned to CPUs" in out and "CPU wake-up latency <= 0 us" in out, out
    # --breakdown: per robot, median / p99 of each hop
    hop = r"[0-9]+\.[0-9]+ / [0-9]+\.[0-9]+ ms"
    assert len(re.findall(rf"^\s+(?:ur5|ur10)\s+{hop} \| {hop} \| {hop}$", out, re.M)) == 2, out


def test_distance_latency_bench_plain():
    out = bench("bench/bench_distance_latency.py", "--seconds", "2", "--rate", "50")
    assert re.search(rf"both\s+median {NUM}\s+p99 {NUM}", out) and "where the time goes" not in out, out


def test_gateway_rtt_bench():
    out = bench("bench/bench_gateway_rtt.py", "--seconds", "2")
    assert re.search(rf"OVR -> ACK round trip:\s+p50 {NUM}", out), out
    assert int(re.search(r"\((\d+) commands\)", out).group(1)) > 0


def test_recorder_bench_loses_nothing():
    out = bench("bench/bench_recorder.py", "--topics", "2", "--rate", "100", "--seconds", "1")
    m = re.search(r"published (\d+), recorded (\d+), lost (\d+)", out)
    assert m and int(m.group(1)) > 0 and m.group(1) == m.group(2) and m.group(3) == "0", out
