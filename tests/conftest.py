"""Shared fixtures: the shipped cells, one `cellguard` runner, service processes started until ready, a Zenoh router
process, a test-side Zenoh session."""

from __future__ import annotations

import functools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

# Property tests check behaviour, not speed: on a loaded two-core machine drawing inputs is slow.
settings.register_profile("cellguard", suppress_health_check=[HealthCheck.too_slow], deadline=None)
settings.load_profile("cellguard")

ROOT = Path(__file__).resolve().parent.parent
CELLS = ROOT / "cells"
TWO_ARM = str(CELLS / "two_arm.yaml")
PANEL = str(CELLS / "panel.yaml")
# two_arm at 250 Hz with both arms moving from the start and the default law: for the service tests,
# so that tuning the shipped scenario does not change what they measure
SERVICE_CELL = str(ROOT / "tests" / "data" / "two_arm_250.yaml")
sys.path.insert(0, str(ROOT))

from services.launcher.main import free_port  # noqa: E402  (re-exported for the tests)

# generous: the machine is shared, two cores, other suites running beside this one
WAIT = 60.0
# the line each service prints once it serves (as `cellguard run` waits on them)
READY = {"router": "router listening", "worker": " ready: ", "aggregator": "aggregator ready", "decider": "decider ready",
         "record": "recorder ready", "sim": "sim listening", "gateway": "gateway connected",
         "foxglove": "foxglove bridge ready", "ros2": "ros2 bridge ready"}


@functools.cache
def cell_of(path: str):
    """The cell file at ``path``, loaded once per test session (a Cell is frozen: tests share it)."""
    from services.common.cell import load_cell

    return load_cell(path)


@pytest.fixture(scope="session")
def two_arm():
    return cell_of(TWO_ARM)


@pytest.fixture(scope="session")
def panel():
    return cell_of(PANEL)


@pytest.fixture(scope="session")
def service_cell():
    return cell_of(SERVICE_CELL)


def _env(extra=None) -> dict:
    """The environment of a cellguard process: this checkout's code first on the path, whatever the cwd."""
    e = dict(os.environ)
    e["PYTHONUNBUFFERED"] = "1"
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    e.update(extra or {})
    return e


def cellguard(*args, cwd=None, env=None, timeout=600.0) -> subprocess.CompletedProcess:
    """`cellguard ARGS` run to its end: its status, stdout and stderr (text)."""
    return subprocess.run([sys.executable, "-m", "services.cli", *map(str, args)], cwd=cwd or ROOT, capture_output=True, text=True,
                          timeout=timeout, env=_env(env))


def keeping(cls, into: list, lock):
    """A Zenoh callback that decodes each sample as ``cls`` and appends it to ``into`` under ``lock``; what does not decode
    (bad input a test sends on purpose) is left out."""
    from protocol.errors import ProtocolError
    from protocol.messages import decode

    def cb(s):
        try:
            m = decode(s.payload.to_bytes(), cls)
        except ProtocolError:
            return
        with lock:
            into.append(m)
    return cb


def wait_for(cond, what: str, timeout: float = WAIT, every: float = 0.05):
    """Polls ``cond()`` until it returns something true (returned) or ``timeout`` s pass (an AssertionError)."""
    end = time.monotonic() + timeout
    while True:
        got = cond()
        if got:
            return got
        assert time.monotonic() < end, f"timed out after {timeout:g} s waiting for {what}"
        time.sleep(every)


class Proc:
    """A cellguard process started by a test; its output goes to a log file shown on failure."""

    def __init__(self, args: list[str], log: Path, env=None, cwd=None, prefix=None):
        self.args = args
        self.log_path = log
        self._log = open(log, "wb")
        self.p = subprocess.Popen([*(prefix or []), sys.executable, "-m", "services.cli", *args], cwd=cwd or ROOT, stdout=self._log,
                                  stderr=subprocess.STDOUT, env=_env(env), start_new_session=True)

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.p.poll() is None

    def stop(self, sig=signal.SIGTERM, timeout=15.0) -> int | None:
        if self.p.poll() is None:
            try:
                os.killpg(self.p.pid, sig)
            except ProcessLookupError:
                pass
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                from services.launcher.main import stacks_then_kill

                stacks_then_kill(self.p, " ".join(map(str, self.args[:2])), self.log_path)
                self._log.flush()
                print(self.output()[-4000:], file=sys.stderr)  # shown with the test's failure
        self._log.close()
        return self.p.returncode

    def kill9(self):
        self.stop(signal.SIGKILL)

    def wait_output(self, text: str, timeout=WAIT) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            out = self.output()
            if text in out:
                return out
            if not self.alive():
                break
            time.sleep(0.05)
        raise AssertionError(f"{' '.join(self.args)}: no {text!r} within {timeout}s; output:\n{self.output()}")

    def wait_ready(self, timeout=WAIT) -> "Proc":
        """Waits for the service's ready line (READY); fails at once if it exits first."""
        self.wait_output(READY[self.args[0]], timeout)
        return self


@pytest.fixture
def spawn(tmp_path, request):
    """spawn(args) starts `cellguard ARGS` as its own process (with ready=True, returns once the service says it is
    ready); all are stopped at the end of the test."""
    procs: list[Proc] = []

    def _spawn(args, name=None, env=None, cwd=None, prefix=None, ready=False) -> Proc:
        name = name or f"{len(procs)}-{args[0]}"
        pr = Proc([str(a) for a in args], tmp_path / f"{name}.log", env, cwd, prefix)
        procs.append(pr)
        return pr.wait_ready() if ready else pr

    yield _spawn
    # services first, the router they talk through last
    for pr in reversed(procs):
        pr.stop()
    if request.node.rep_call.failed if hasattr(request.node, "rep_call") else False:
        for pr in procs:
            print(f"----- {' '.join(pr.args)} -----\n{pr.output()[-4000:]}")


@pytest.hookimpl(tryfirst=True, hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    setattr(item, "rep_" + rep.when, rep)


@pytest.fixture
def router(spawn):
    """A Zenoh router on a free loopback port; returns its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    spawn(["router", "--listen", endpoint], name="router", ready=True)
    return endpoint


@pytest.fixture
def zsession(router):
    """A test-side Zenoh peer session connected to the router."""
    from services.common.zenoh_io import make_config
    import zenoh

    s = zenoh.open(make_config(None, [router], [], "peer"))
    wait_for(lambda: list(s.info.routers_zid()), "the test session to reach the router")
    yield s
    s.close()
