"""Monitor: the pure fold and render, then `monitor --once` against a live sim + gateway and against a replay."""

from __future__ import annotations

import re
import time

from conftest import TWO_ARM, free_port
from protocol import keys
from protocol.messages import encode
from services.cli import main as cli
from services.monitor.core import MonitorState, render
from test_recorder import CELL, MS, T0, cell_joints, closest, command, distance, override, run_messages, write_trace


def test_state_folds_messages_and_renders_every_robot():
    st = MonitorState(CELL, ("ur5", "ur10"))
    now = T0
    for c in range(10):
        now = T0 + c * 4 * MS
        st.on_sample(keys.joints(CELL), encode(cell_joints(c, now, robots=("ur5",))), now)
    st.on_sample(keys.distance(CELL, "ur5", "0"), encode(distance("ur5", "0", 9, now)), now + MS)
    st.on_sample(keys.closest(CELL, "ur5"), encode(closest("ur5", 9, now, d=0.1234)), now + MS)
    st.on_sample(keys.override(CELL, "ur5"), encode(override("ur5", 9, now, value=0.42)), now + 3 * MS)
    st.on_sample(keys.command(CELL, "ur5"), encode(command("ur5", 9, now)), now + 4 * MS)
    assert st.on_sample(keys.override(CELL, "ur10"), b'{"oops": 1}', now) is not None
    st.on_sample("cellguard/other_cell/joints", encode(cell_joints(99, now)), now)  # not ours
    assert st.on_sample(keys.joints(CELL), b'{"cycle": 99}', now) is not None  # refused, counted, nothing taken from it
    st.on_alive(keys.alive(CELL, "gateway", "h-1"), True, now)
    st.on_alive(keys.alive(CELL, "worker", "h-1"), True, now)
    st.on_alive(keys.alive(CELL, "worker", "h-2"), True, now)
    st.on_alive(keys.alive(CELL, "worker", "h-1"), False, now)

    v = st.view(now + 5 * MS)
    ur5, ur10 = v.robots
    assert ur5.cycle == 9 and ur5.state == "RUN" and ur5.distance == 0.1234 and ur5.value == 0.42
    assert ur5.loop_ns == 3 * MS  # joints of cycle 9 arrived -> override of cycle 9 arrived
    assert ur5.command_latency_ns == 2 * MS and ur5.shards == 1 and ur5.rate_hz == 10
    assert ur10.cycle is None and v.bad == 2
    assert v.alive == {"gateway": 1, "worker": 1}

    lines = render(v)
    text = "\n".join(lines)
    row5 = next(line for line in lines if line.startswith("ur5 "))
    assert "0.123m" in row5 and "42% warning" in row5 and "3.0ms" in row5 and "0.45" in row5 and "wrist_3_link -> ur10:tool" in row5
    assert next(line for line in lines if line.startswith("ur10 ")).split()[2] == "no"  # "no data"
    assert "alive: gateway, worker" in text and "2 bad" in text

    later = render(st.view(now + 2_000_000_000))
    assert "2.0s old" in next(line for line in later if line.startswith("ur5 "))
    # one message a cycle carries every robot's joints: each row takes its own
    st.on_sample(keys.joints(CELL), encode(cell_joints(10, now + 4 * MS)), now + 4 * MS)
    assert [(r.robot, r.cycle, r.state) for r in st.view(now + 5 * MS).robots] == [("ur5", 10, "RUN"), ("ur10", 10, "RUN")]


def test_monitor_needs_a_cell(capsys):
    assert cli(["monitor", "--once"]) == 2
    assert "give a CELL file or --cell-name" in capsys.readouterr().err


def test_monitor_once_against_a_live_sim_and_gateway(spawn, router, zsession):
    import zenoh

    port = free_port()
    spawn(["sim", TWO_ARM, "--port", port, "--truth", "--connect", router], name="sim", ready=True)
    spawn(["gateway", TWO_ARM, "--controller", f"127.0.0.1:{port}", "--connect", router], name="gw", ready=True)
    # the test plays aggregator + decider for ur5: a Closest and an Override for every 5th cycle it sees
    joints = zsession.declare_subscriber(keys.joints(CELL), zenoh.handlers.FifoChannel(10_000))
    mon = spawn(["monitor", TWO_ARM, "--once", "--window", "2", "--connect", router], name="monitor")
    from protocol.messages import CellJoints, decode

    end = time.monotonic() + 40
    while mon.alive() and time.monotonic() < end:
        s = joints.try_recv()
        if s is None:
            time.sleep(0.001)
            continue
        js = decode(s.payload.to_bytes(), CellJoints).robots[0]
        assert js.robot == "ur5"
        if js.cycle % 5 == 0:
            now = time.time_ns()
            zsession.put(keys.closest(CELL, "ur5"), encode(closest("ur5", js.cycle, now, d=0.2468)), encoding="json")
            zsession.put(keys.override(CELL, "ur5"), encode(override("ur5", js.cycle, now, value=0.5)), encoding="json")
    assert mon.p.wait(10) == 0, mon.output()
    lines = mon.output().splitlines()
    row5 = next(line for line in lines if line.startswith("ur5 "))
    row10 = next(line for line in lines if line.startswith("ur10 "))
    assert "0.247m" in row5 and "50% warning" in row5 and "0.45" in row5, row5
    assert re.split(r"\s{2,}", row5)[8].endswith("ms"), row5  # LOOP: joints -> override latency was measured
    assert "/s" in row10 and "no data" not in row10, row10
    alive = next(line for line in lines if line.startswith("alive:"))
    assert "gateway" in alive and "sim" in alive, alive


def test_monitor_once_against_a_replay_without_the_cell_file(spawn, router, tmp_path):
    path = tmp_path / "trace.mcap"
    write_trace(path, run_messages(3.0, t0=time.time_ns()))
    mon = spawn(["monitor", "--cell-name", CELL, "--once", "--window", "2.5", "--connect", router], name="monitor")
    time.sleep(0.5)
    rep = spawn(["replay", path, "--connect", router, "--wait", "5"], name="replay")
    assert mon.p.wait(30) == 0, mon.output()
    lines = mon.output().splitlines()
    for robot in ("ur5", "ur10"):
        row = next(line for line in lines if line.startswith(robot + " "))
        assert "0.321m" in row and "50% warning" in row and "/s" in row, row
    assert any(line.startswith("traffic:") and "joints" in line for line in lines)
    assert "replay" in next(line for line in lines if line.startswith("alive:"))
    rep.stop()
