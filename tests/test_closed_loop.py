"""The closed-loop proof: `cellguard run` with every real process, judged by the independent oracle over every
simulator tick of the recorded run (tests/closedloop.py), and by the run's own summary beside it."""

import json
import subprocess

import pytest

from closedloop import TOL, judge, last_joints_ns, overrides, run, truth_ticks
from conftest import PANEL, ROOT, TWO_ARM, WAIT, cellguard, free_port, wait_for
from protocol.keys import shard_name
from services.common.cell import load_cell
from services.tools.bench import LOAD_REASONS

FOLD = str(ROOT / "tests" / "data" / "fold.yaml")


@pytest.mark.parametrize("cell", [TWO_ARM, PANEL], ids=["two_arm", "panel"])
def test_without_avoidance_the_programs_collide(cell, tmp_path):
    s, _ = run(cell, "--no-avoidance", record=tmp_path / "t.mcap")
    assert s["avoidance"] is False
    assert min(r["min_true_distance"] for r in s["robots"].values()) == 0.0
    assert all(r["finished"] and r["holds"] == 0 for r in s["robots"].values())
    # the oracle agrees: not above 1 mm (it proves the bound, so "not proven" means it found a tick below)
    verdict = judge(cell, tmp_path / "t.mcap", 0.001, self_threshold=0.0)
    assert not all(v["proven_above"] for v in verdict.values()), verdict
    assert min(v["min_distance"] for v in verdict.values()) <= 0.001


@pytest.mark.parametrize("policy", ["constant", "adaptive"])
@pytest.mark.parametrize("cell", [TWO_ARM, PANEL], ids=["two_arm", "panel"])
def test_with_avoidance_no_contact_and_the_programs_finish(cell, policy, tmp_path):
    d_min = load_cell(cell).policy.d_min
    s, err = run(cell, "--policy", policy, record=tmp_path / "t.mcap")
    assert s["avoidance"] is True and s["policy"] == policy
    for rid, r in s["robots"].items():
        assert r["min_true_distance"] >= d_min - TOL, (rid, r)
        assert r["finished"], (rid, r)  # auto-resume: held robots went on
        assert r["min_override"] < 1.0  # avoidance did act
    assert s["cycles"] > 100
    assert s["latency_ms"]["p50"] is not None and s["latency_ms"]["p50"] > 0
    # where the CPU went: every process of the run, each a share of one core, none more than the machine has
    import os

    cpu = s["cpu_percent"]
    c = load_cell(cell)
    names = {"run", "sim", "gateway", "decider", "recorder"} | {
        f"worker-{r.id}-{shard_name(k, c.shards(r.id).count)}" for r in c.robots for k in range(c.shards(r.id).count)}
    assert set(cpu) == names, cpu
    assert all(0 < v <= 100 * os.cpu_count() for v in cpu.values()) and sum(cpu.values()) <= 105 * os.cpu_count(), cpu
    # judged from outside: every tick of the trace, no gap, proven above d_min - TOL (own links: no contact)
    ticks = truth_ticks(tmp_path / "t.mcap")
    # the trace holds every tick the run judged (the run stops taking them before the simulator stops, and the
    # recorder after it: the trace may go on a few ticks)
    tr = s["truth"]
    assert tr["gaps"] == 0 and tr["last"] - tr["first"] + 1 == tr["ticks"]
    assert {t for t, _, _ in ticks} >= set(range(tr["first"], tr["last"] + 1)), (tr, ticks[0][0], ticks[-1][0], len(ticks))
    # the trace's ticks hold the whole motion: from before any robot moved to after every program ended
    c = load_cell(cell)
    for r in c.robots:
        assert ticks[0][1][r.id] == pytest.approx(r.program.waypoints[0].q, abs=1e-12), r.id
        assert ticks[-1][1][r.id] == pytest.approx(r.program.waypoints[-1].q, abs=1e-9), r.id
    verdict = judge(cell, tmp_path / "t.mcap", d_min - TOL, self_threshold=0.0)
    for rid, v in verdict.items():
        assert v["proven_above"] and v["ticks"] == len(ticks), (rid, v)
        # the run's own minimum is over every tick; the oracle's smallest value at the ticks it computed can only be
        # at or above it (were the run's engine to overstate a distance, this would catch it)
        assert v["min_other_distance"] >= s["robots"][rid]["min_true_distance"] - 1e-6, (rid, v, s["robots"][rid])
        if v["min_self_distance"] is not None and s["robots"][rid]["min_self_distance"] is not None:
            assert v["min_self_distance"] >= s["robots"][rid]["min_self_distance"] - 1e-6, (rid, v, s["robots"][rid])


def test_a_robot_folding_into_itself_is_held_before_contact(tmp_path):
    """A UR10's torch folds into its own upper arm: contact without avoidance, held short of it with."""
    s, _ = run(FOLD, "--no-avoidance")
    assert s["robots"]["ur10"]["min_self_distance"] == 0.0 and s["robots"]["ur10"]["finished"]
    s, _ = run(FOLD, "--duration", "12", record=tmp_path / "t.mcap")
    r = s["robots"]["ur10"]
    assert not r["finished"] and r["holds"] >= 1 and r["min_self_distance"] > 0.0, r
    assert r["waiting"] == "blocked by ur10:tool" or r["waiting"] == "blocked by ur10:upper_arm_link", r
    # the hold it ends in (every Override from the first of that last hold on) names the folding pair
    end = last_joints_ns(tmp_path / "t.mcap")
    ovs = [o for o in overrides(tmp_path / "t.mcap", "ur10") if o["stamp_ns"] <= end]
    last_free = max(k for k, o in enumerate(ovs) if not o["hold"])
    final = ovs[last_free + 1:]
    assert all(o["hold"] for o in final)
    # decided on data, it holds for the pair; on a loaded machine a cycle's data may come late or not at all, and
    # that cycle is held for it ("deadline", "incomplete", ...): a hold too, and never a release
    on_data = [o for o in final if o["reason"] not in LOAD_REASONS]
    assert len(on_data) > 50 and all(o["reason"] == "hold" for o in on_data), \
        [(o["reason"], o["cycle"]) for o in on_data if o["reason"] != "hold"][:5] or len(on_data)
    assert all(o["cause"] in ("ur10:tool", "ur10:upper_arm_link") for o in on_data), {o["cause"] for o in on_data}
    verdict = judge(FOLD, tmp_path / "t.mcap", 0.02, self_threshold=1e-4)  # the post is 2 m away
    assert verdict["ur10"]["proven_above"], verdict
    # the figures state the same cost of safety, from the trace's own joint states
    from services.tools.plot import cost_text, series

    fig = series(str(tmp_path / "t.mcap"))["robots"]["ur10"]
    assert abs(fig["cost"].held_ns / 1e9 - r["held_s"]) < 0.1 and fig["nominal_s"] == r["nominal_time_s"]
    assert cost_text(fig).startswith("not finished (alone at full speed 4.00 s), held ")


def test_summary_shape_and_duration():
    s, err = run(TWO_ARM, "--duration", "2")
    assert set(s) == {"cell", "policy", "avoidance", "cycles", "latency_ms", "truth", "cpu_percent", "robots"}
    assert set(s["latency_ms"]) == {"p50", "p99"}
    assert set(s["truth"]) == {"ticks", "gaps", "computed", "judged", "first", "last"} and s["truth"]["gaps"] == 0 and s["truth"]["ticks"] > 500
    assert s["truth"]["judged"] is True and s["truth"]["computed"] > 0
    for r in s["robots"].values():
        assert set(r) == {"min_true_distance", "min_self_distance", "min_override", "holds", "nuisance_holds", "finished",
                          "program_time_s", "nominal_time_s", "held_s", "slowed_s", "holds_why", "waiting"}
        assert r["finished"] is False and r["program_time_s"] is None  # stopped after 2 s, programs take longer
        assert r["min_true_distance"] > 0.1
    assert "cycle" in err  # live progress went to stderr with --json
    # --no-truth: the same run, its ticks received and counted, the true minimum not worked out
    s, err = run(TWO_ARM, "--duration", "2", "--no-truth")
    assert s["truth"]["judged"] is False and s["truth"]["computed"] == 0 and s["truth"]["ticks"] > 500 and s["truth"]["gaps"] == 0
    assert all(r["min_true_distance"] is None and r["min_self_distance"] is None for r in s["robots"].values()), s
    assert "computing the true minimum" not in err
    out = cellguard("run", TWO_ARM, "--duration", "1", "--no-truth", "--listen", f"tcp/127.0.0.1:{free_port()}")
    assert out.returncode == 0 and "not judged (--no-truth)" in out.stdout and "true min distance n/a" in out.stdout, out.stdout


def test_a_failing_service_stops_the_run_and_says_which(tmp_path):
    # the endpoint is taken: the run cannot listen and says so, without hanging
    port = free_port()
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
        s.listen()
        out = cellguard("run", TWO_ARM, "--listen", f"tcp/127.0.0.1:{port}")
    assert out.returncode == 1 and "cannot listen" in out.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text("cell: x\n")
    out = cellguard("run", bad)
    assert out.returncode == 2 and str(bad) in out.stderr


def test_a_service_that_dies_mid_run_stops_everything_and_is_named(spawn, tmp_path):
    import os
    import signal

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    logs = tmp_path / "logs"
    run = spawn(["run", TWO_ARM, "--listen", endpoint, "--logs", logs], name="run")
    gateway_log = logs / "gateway.log"
    wait_for(lambda: gateway_log.exists() and "gateway connected" in gateway_log.read_text() or not run.alive(), "the run's gateway")
    assert run.alive(), run.output()
    victim = subprocess.run(["pgrep", "-f", f"worker .*--robot ur10 .*--connect {endpoint}"], capture_output=True, text=True)
    pids = [int(x) for x in victim.stdout.split()]
    assert pids, "the UR10 worker of this run"
    os.kill(pids[0], signal.SIGKILL)
    assert run.p.wait(WAIT) == 1
    assert "worker-ur10-0of1 exited with status -9" in run.output(), run.output()[-2000:]
    # nothing of the run is left behind
    left = subprocess.run(["pgrep", "-f", f"--connect {endpoint}"], capture_output=True, text=True)
    assert left.stdout.strip() == "", left.stdout


def test_ctrl_c_stops_a_run_cleanly_with_its_summary(spawn, tmp_path):
    """SIGINT (Ctrl-C) to `cellguard run` mid-run: it says so, stops every service, and still prints the summary of what
    ran, judged by the true distances of the ticks it saw."""
    import os
    import signal

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    logs = tmp_path / "logs"
    run = spawn(["run", TWO_ARM, "--listen", endpoint, "--logs", logs, "--json"], name="run")
    wait_for(lambda: run.output().count(" s] ") >= 3 or not run.alive(), "three status lines of the run")
    assert run.alive(), run.output()
    os.kill(run.p.pid, signal.SIGINT)
    assert run.p.wait(WAIT) == 0, run.output()[-3000:]
    out = run.output()
    assert "stopping (interrupted)" in out
    summary = json.loads(next(line for line in reversed(out.splitlines()) if line.startswith("{")))
    assert set(summary["robots"]) == {"ur5", "ur10"} and summary["cycles"] > 0, summary
    assert all(r["min_true_distance"] > 0 for r in summary["robots"].values()), summary
    left = subprocess.run(["pgrep", "-f", f"--connect {endpoint}"], capture_output=True, text=True)
    assert left.stdout.strip() == "", left.stdout
