"""The cell as containers: the image built without a registry (deploy/container/), the two_arm cell run by
deploy/compose.yaml, one container per service on their own network; no contact, the programs finish, the trace is
in the volume and `cellguard replay --check` passes on it.

Needs root and a running dockerd (`.ci/run` starts one); elsewhere the tests are skipped, in CI
(CELLGUARD_CI=1) they fail instead.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time

import pytest

from conftest import ROOT, TWO_ARM, cellguard

COMPOSE = ROOT / "deploy" / "compose.yaml"
PROJECT = "cellguard-test"
NET = "10.233.250"  # CELL_NET: clear of the compose file's default, so a deployment on this host is left alone
WAIT = 240.0


def _docker_ready() -> str | None:
    """Why containers cannot run here, or None."""
    if shutil.which("docker") is None or shutil.which("docker-compose") is None:
        return "docker or docker-compose is not installed"
    r = subprocess.run(["docker", "info", "--format", "{{.ServerVersion}}"], capture_output=True, text=True, timeout=60)
    if r.returncode != 0:
        return f"no dockerd answers: {r.stderr.strip()[:200]}"
    return None


@pytest.fixture(scope="module")
def image():
    why = _docker_ready()
    if why:
        if os.environ.get("CELLGUARD_CI"):
            pytest.fail(f"containers are part of CI: {why}")
        pytest.skip(why)
    r = subprocess.run(["sh", str(ROOT / "deploy" / "container" / "build.sh")], cwd=ROOT, capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    return "cellguard:latest"


def compose(*args, timeout=300, check=True) -> subprocess.CompletedProcess:
    env = dict(os.environ, CELL_NET=NET)
    r = subprocess.run(["docker-compose", "-p", PROJECT, "-f", str(COMPOSE), *args], cwd=ROOT, capture_output=True, text=True,
                       timeout=timeout, env=env)
    if check:
        assert r.returncode == 0, (args, r.stdout[-2000:], r.stderr[-3000:])
    return r


def truth_ticks(trace) -> list:
    """(tick, {robot: q}, {}) of every SimTruth in the trace (the cell has no moving obstacle), read with mcap's own reader."""
    from mcap.reader import make_reader

    ticks = []
    with open(trace, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            if channel.topic.endswith("/sim/truth"):
                for m in json.loads(message.data)["ticks"]:
                    ticks.append((m["tick"], {rid: tuple(q) for rid, q in m["robots"].items()}, {}))
    return sorted(ticks, key=lambda t: t[0])


def test_the_two_arm_cell_across_containers(image, tmp_path):
    import zenoh

    from protocol import keys
    from protocol.messages import CellJoints, decode
    from services.common.cell import load_cell
    from services.common.robot import RobotModel
    from services.common.zenoh_io import make_config

    compose("down", "-v", check=False)
    compose("up", "-d")
    z = None
    try:
        # watched from this host over the containers' network: the router has a fixed address on it
        z = zenoh.open(make_config(None, [f"tcp/{NET}.2:7447"], [], "peer"))
        state: dict[str, str] = {}
        alive: set[str] = set()
        subs = [z.declare_subscriber(keys.joints("two_arm"), lambda s: state.update(
                    (js.robot, js.state) for js in decode(s.payload.to_bytes(), CellJoints).robots)),
                z.liveliness().declare_subscriber(keys.all_alive("two_arm"), lambda s: alive.add(str(s.key_expr).split("/")[3]), history=True)]
        end = time.monotonic() + WAIT
        while not (state and all(v == "DONE" for v in state.values()) and len(state) == 2):
            assert time.monotonic() < end, f"programs not finished: {state}\n{compose('logs', '--tail', '20', check=False).stdout[-4000:]}"
            time.sleep(0.2)
        assert {"gateway", "sim", "worker", "aggregator", "decider", "recorder"} <= alive, alive
        for s in subs:
            s.undeclare()
    finally:
        if z is not None:
            z.close()
        stopped = compose("stop", timeout=120, check=False)
        logs = compose("logs", "--no-color", check=False).stdout
        (tmp_path / "compose.log").write_text(logs)
    assert stopped.returncode == 0, stopped.stderr
    ps = compose("ps", "-q").stdout.split()
    codes = {subprocess.run(["docker", "inspect", "-f", "{{.Name}} exit {{.State.ExitCode}} restarts {{.RestartCount}}", c],
                            capture_output=True, text=True).stdout.strip() for c in ps}
    # every container stopped cleanly, and none had been restarted (restart: on-failure would hide a crash)
    assert len(codes) == 8 and all(c.endswith(" exit 0 restarts 0") for c in codes), codes
    assert "Traceback" not in logs, logs[logs.index("Traceback"):][:3000]
    # the trace in the volume, whole
    vol = subprocess.run(["docker", "volume", "inspect", "-f", "{{.Mountpoint}}", f"{PROJECT}_traces"], capture_output=True, text=True,
                         check=True).stdout.strip()
    trace = tmp_path / "two_arm.mcap"
    shutil.copy(os.path.join(vol, "two_arm.mcap"), trace)
    compose("down", "-v", check=False)
    out = cellguard("replay", trace, "--check")
    assert out.returncode == 0 and "recomputed and equal" in out.stdout, out.stdout[-2000:] + out.stderr[-2000:]
    # no contact, over every tick of the simulator, by the oracle that shares no code with the services
    sys.path.insert(0, str(ROOT / "tests"))
    from oracle import judge_ticks

    cell = load_cell(TWO_ARM)
    touching = {r.id: [p for p, why in RobotModel(r).self_excluded.items() if why == "always touching"] for r in cell.robots}
    ticks = truth_ticks(trace)
    assert len(ticks) > 1000
    verdict = judge_ticks(TWO_ARM, ticks, cell.policy.d_min - 0.005, always_touching=touching, self_threshold=0.0)
    assert all(v["proven_above"] for v in verdict.values()), verdict
    print(f"containers: {len(ticks)} ticks judged, min distance to anything else "
          + ", ".join(f"{r} {v['min_other_distance']:.3f} m" for r, v in verdict.items()))
