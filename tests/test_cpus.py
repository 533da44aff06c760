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
    one that hangs holding the GIL ends it too; a teardown that finishes cancels the watchdog."""
    import subprocess
    import sys
    import time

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
    # a teardown that blocks holding the GIL (one long C call here) starves the timer thread: the C backstop ends it
    # one second later, status 1, with the stack of the call it hung in
    gil = ("from services.common.zenoh_io import shutdown_watchdog\n"
           "def teardown():\n    return sum(range(10**13))\n"
           "with shutdown_watchdog('svc', 0.5):\n    teardown()\n    print('not reached')\n")
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-c", gil], cwd=ROOT, capture_output=True, text=True, timeout=20)
    assert out.returncode == 1 and "not reached" not in out.stdout and time.monotonic() - t0 < 10
    assert "Timeout" in out.stderr and "teardown" in out.stderr, out.stderr


def test_a_service_asked_for_its_stacks_prints_them_and_keeps_running(spawn, router, tmp_path, capsys):
    """SIGUSR1 (sent before a kill to a service that does not stop) prints every thread's Python stack; the service
    goes on and stops cleanly after."""
    import signal
    import time

    agg = spawn(["aggregator", str(TWO_ARM), "--connect", router], name="aggregator", ready=True)
    os.kill(agg.p.pid, signal.SIGUSR1)
    end = time.monotonic() + 10
    while "_run_module_as_main" not in agg.output() and time.monotonic() < end:  # the main thread's stack, written last
        time.sleep(0.1)
    out = agg.output()
    assert "most recent call first" in out and "services/common/service.py" in out and "in run" in out, out[-2000:]
    assert agg.alive(), agg.output()[-3000:]
    assert agg.stop() == 0, agg.output()[-3000:]
    # the launcher's and the tests' way with a child that does not stop: its stacks into its log, a line, then SIGKILL
    import subprocess
    import sys

    from conftest import ROOT
    from services.launcher.main import stacks_then_kill

    log = tmp_path / "stuck.log"
    with open(log, "wb") as f:
        p = subprocess.Popen([sys.executable, "-m", "services.cli", "aggregator", str(TWO_ARM), "--connect", router], cwd=ROOT,
                             stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
        while "aggregator ready" not in log.read_text() and p.poll() is None:
            time.sleep(0.1)
        stacks_then_kill(p, "aggregator", log)
    assert p.returncode == -signal.SIGKILL and "most recent call first" in log.read_text()
    assert f"aggregator did not stop when asked; killed (its stacks at that moment are at the end of {log})" in capsys.readouterr().err


def _blocked(pid: int, sig: int) -> list[bool]:
    """For each thread of ``pid``: whether it blocks ``sig`` (/proc/PID/task/TID/status, SigBlk)."""
    out = []
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/status") as f:
            mask = next(int(line.split()[1], 16) for line in f if line.startswith("SigBlk:"))
        out.append(bool(mask >> (sig - 1) & 1))
    return out


@pytest.mark.parametrize("sig_name", ["SIGTERM", "SIGINT"])
def test_a_stop_signal_reaches_a_service_through_its_own_thread(spawn, router, sig_name):
    """Every thread of a service blocks SIGINT and SIGTERM (Zenoh's included) but the one waiting for them in sigwait,
    so a stop signal never depends on the main thread's eval loop noticing it; either one stops the service cleanly."""
    import signal

    sig = getattr(signal, sig_name)
    dec = spawn(["decider", str(TWO_ARM), "--connect", router], name="decider", ready=True)
    blocked = _blocked(dec.p.pid, sig)
    assert len(blocked) > 3 and blocked.count(False) == 1, blocked  # sigwait shows its signals unblocked while it waits
    assert dec.stop(sig) == 0
    assert "decider ready" in dec.output()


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
