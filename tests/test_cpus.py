"""Pinning services to CPUs (the --cpus list, the launcher's spread of workers, a real pinned worker) and their CPU wake-up latency request."""

from __future__ import annotations

import argparse
import os

import pytest

from conftest import TWO_ARM
from services.common.cliargs import apply_cpus, cpu_set, current_cpu_latency_us, hold_cpu_latency
from services.launcher.main import worker_cpus


@pytest.mark.parametrize("text, cpus", [("1", {1}), ("0,2", {0, 2}), ("0-3,6", {0, 1, 2, 3, 6}), (" 2 , 3", {2, 3})])
def test_cpu_list(text, cpus):
    assert cpu_set(text) == cpus


@pytest.mark.parametrize("text", ["", "x", "1-", "3-1", "-1", "1,,2"])
def test_bad_cpu_list_is_named(text):
    with pytest.raises(argparse.ArgumentTypeError, match="CPU"):
        cpu_set(text)


def test_cpus_outside_the_allowed_set_are_refused():
    have = os.sched_getaffinity(0)
    why = apply_cpus({max(have) + 1})
    assert why is not None and "may only use CPUs" in why
    assert os.sched_getaffinity(0) == have  # nothing changed
    assert apply_cpus(None) is None


def test_workers_are_spread_round_robin():
    assert worker_cpus(2, {0, 1}) == [0, 1]
    assert worker_cpus(3, {1, 0}) == [0, 1, 0]
    assert worker_cpus(2, {5}) == [5, 5]


def test_a_pinned_worker_runs_only_on_its_cpu(spawn, router):
    cpu = min(os.sched_getaffinity(0))
    w = spawn(["worker", str(TWO_ARM), "--robot", "ur5", "--cpus", str(cpu), "--connect", router], name="worker")
    w.wait_ready()
    assert os.sched_getaffinity(w.p.pid) == {cpu}
    bad = spawn(["worker", str(TWO_ARM), "--robot", "ur5", "--cpus", str(max(os.sched_getaffinity(0)) + 1), "--connect", router],
                name="bad")
    assert bad.p.wait(timeout=30) == 2
    assert "may only use CPUs" in bad.output()


def test_shutdown_watchdog_ends_a_stuck_teardown_and_a_finished_one_is_left_alone():
    """A teardown that hangs (as Zenoh's can while peers vanish) ends the process with status 0 and a line saying so;
    a teardown that finishes cancels the watchdog."""
    import subprocess
    import sys

    from conftest import ROOT

    stuck = ("from services.common.zenoh_io import shutdown_watchdog\nimport time\n"
             "with shutdown_watchdog('svc', 0.5):\n    time.sleep(30)\n    print('not reached')\n")
    out = subprocess.run([sys.executable, "-c", stuck], cwd=ROOT, capture_output=True, text=True, timeout=20)
    assert out.returncode == 0 and "not reached" not in out.stdout
    assert "svc: Zenoh teardown still running after 0.5 s" in out.stderr
    done = ("from services.common.zenoh_io import shutdown_watchdog\nimport time\n"
            "with shutdown_watchdog('svc', 0.5):\n    pass\ntime.sleep(1.0)\nprint('finished')\n")
    out = subprocess.run([sys.executable, "-c", done], cwd=ROOT, capture_output=True, text=True, timeout=20)
    assert out.returncode == 0 and "finished" in out.stdout and "teardown" not in out.stderr


def test_cpu_latency_request_errors_name_the_problem(tmp_path):
    assert hold_cpu_latency(None) is None
    assert "must be >= 0" in hold_cpu_latency(-1)
    why = hold_cpu_latency(0, device=str(tmp_path / "no-such-device"))
    assert "cannot open" in why and "no-such-device" in why


def test_a_worker_holds_its_cpu_latency_request_while_it_runs(spawn, router):
    """The kernel's target is the smallest request held: 7 us while the worker runs, back to what it was after."""
    import signal

    before = current_cpu_latency_us()
    assert before > 7, f"another process holds a CPU latency request of {before} us"
    w = spawn(["worker", str(TWO_ARM), "--robot", "ur5", "--cpu-latency-us", "7", "--connect", router], name="worker")
    w.wait_ready()
    assert current_cpu_latency_us() == 7
    w.p.send_signal(signal.SIGTERM)
    assert w.p.wait(timeout=20) == 0
    assert current_cpu_latency_us() == before
    bad = spawn(["worker", str(TWO_ARM), "--robot", "ur5", "--cpu-latency-us", "-3", "--connect", router], name="bad")
    assert bad.p.wait(timeout=30) == 2 and "--cpu-latency-us must be >= 0" in bad.output()
