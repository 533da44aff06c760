"""The closed-loop proof: `cellguard run` with every real process, the simulator's ground truth as the judge."""

import json
import subprocess
import sys

import pytest

from conftest import PANEL, ROOT, TWO_ARM, free_port
from services.common.cell import load_cell

TOL = 0.005  # m below d_min: the robot brakes along its path after the HOLD decision


def run(*args, timeout=240):
    cmd = [sys.executable, "-m", "services.cli", "run", *args, "--listen", f"tcp/127.0.0.1:{free_port()}", "--json"]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1]), out.stderr


@pytest.mark.parametrize("cell", [TWO_ARM, PANEL], ids=["two_arm", "panel"])
def test_without_avoidance_the_programs_collide(cell):
    s, _ = run(cell, "--no-avoidance")
    assert s["avoidance"] is False
    assert min(r["min_true_distance"] for r in s["robots"].values()) == 0.0
    assert all(r["finished"] and r["holds"] == 0 for r in s["robots"].values())


@pytest.mark.parametrize("policy", ["constant", "adaptive"])
@pytest.mark.parametrize("cell", [TWO_ARM, PANEL], ids=["two_arm", "panel"])
def test_with_avoidance_no_contact_and_the_programs_finish(cell, policy):
    d_min = load_cell(cell).policy.d_min
    s, err = run(cell, "--policy", policy)
    assert s["avoidance"] is True and s["policy"] == policy
    for rid, r in s["robots"].items():
        assert r["min_true_distance"] >= d_min - TOL, (rid, r)
        assert r["finished"], (rid, r)  # auto-resume: held robots went on
        assert r["min_override"] < 1.0  # avoidance did act
    assert s["cycles"] > 100
    assert s["latency_ms"]["p50"] is not None and s["latency_ms"]["p50"] > 0


def test_summary_shape_and_duration():
    s, err = run(TWO_ARM, "--duration", "2")
    assert set(s) == {"cell", "policy", "avoidance", "cycles", "latency_ms", "robots"}
    assert set(s["latency_ms"]) == {"p50", "p99"}
    for r in s["robots"].values():
        assert set(r) == {"min_true_distance", "min_override", "holds", "finished", "program_time_s"}
        assert r["finished"] is False and r["program_time_s"] is None  # stopped after 2 s, programs take longer
    assert "cycle" in err  # live progress went to stderr with --json


def test_a_failing_service_stops_the_run_and_says_which(tmp_path):
    # the endpoint is taken: the run cannot listen and says so, without hanging
    port = free_port()
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
        s.listen()
        out = subprocess.run([sys.executable, "-m", "services.cli", "run", TWO_ARM, "--listen", f"tcp/127.0.0.1:{port}"],
                             cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 1 and "cannot listen" in out.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text("cell: x\n")
    out = subprocess.run([sys.executable, "-m", "services.cli", "run", str(bad)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and str(bad) in out.stderr


def test_a_service_that_dies_mid_run_stops_everything_and_is_named(tmp_path):
    import os
    import signal
    import time

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    p = subprocess.Popen([sys.executable, "-m", "services.cli", "run", TWO_ARM, "--listen", endpoint, "--logs", str(tmp_path)],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        end = time.monotonic() + 90
        while not (tmp_path / "gateway.log").exists() or "gateway connected" not in (tmp_path / "gateway.log").read_text():
            assert p.poll() is None and time.monotonic() < end, p.stderr.read() if p.poll() is not None else "no start"
            time.sleep(0.2)
        victim = subprocess.run(["pgrep", "-f", f"worker .*--robot ur10 .*--connect {endpoint}"], capture_output=True, text=True)
        pids = [int(x) for x in victim.stdout.split()]
        assert pids, "the UR10 worker of this run"
        os.kill(pids[0], signal.SIGKILL)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 1
    assert "worker-ur10-0of1 exited with status -9" in err, err[-2000:]
    # nothing of the run is left behind
    left = subprocess.run(["pgrep", "-f", f"--connect {endpoint}"], capture_output=True, text=True)
    assert left.stdout.strip() == "", left.stdout
