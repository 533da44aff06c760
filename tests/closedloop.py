"""Closed loops for the tests: `cellguard run` with every real process, judged from outside.

The run records its trace; the simulator's ground-truth ticks are read back with the `mcap`
library's own reader and judged by the independent oracle (tests/oracle.py) over every tick.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from scipy.spatial.transform import Rotation

from conftest import cellguard, free_port

TOL = 0.005  # m below d_min: the robot brakes along its path after the HOLD decision


def run(cell, *args, record: Path | None = None, timeout=300):
    """`cellguard run CELL ARGS --json` (recording to ``record``): (summary, stderr)."""
    rec = [] if record is None else ["--record", record]
    out = cellguard("run", cell, *args, "--listen", f"tcp/127.0.0.1:{free_port()}", "--json", *rec, timeout=timeout)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1]), out.stderr


def truth_ticks(trace: Path) -> list:
    """(tick, {robot: q}, {obstacle: 4x4}) of every SimTruth in the trace, in tick order."""
    ticks = []
    with open(trace, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            if not channel.topic.endswith("/sim/truth"):
                continue
            for m in json.loads(message.data)["ticks"]:
                obstacles = {}
                for oid, p in m.get("obstacles", {}).items():
                    T = np.eye(4)
                    T[:3, :3] = Rotation.from_quat(p[3:7]).as_matrix()
                    T[:3, 3] = p[:3]
                    obstacles[oid] = T
                ticks.append((m["tick"], {rid: tuple(q) for rid, q in m["robots"].items()}, obstacles))
    ticks.sort(key=lambda t: t[0])
    return ticks


def overrides(trace: Path, robot: str) -> list[dict]:
    """Every Override of a robot in the trace, in log order."""
    out = []
    with open(trace, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if channel.topic.endswith(f"/robot/{robot}/override"):
                out.append(json.loads(message.data))
    return out


def exact_cycles(trace: Path, robot: str) -> set[int]:
    """The cycles of a robot whose Closest in the trace is exact (every shard's query finished inside its budget)."""
    with open(trace, "rb") as f:
        return {m["cycle"] for _, ch, msg in make_reader(f).iter_messages() if ch.topic.endswith(f"/robot/{robot}/closest")
                for m in (json.loads(msg.data),) if m["exact"] and m["complete"]}


def last_joints_ns(trace: Path) -> int:
    """Log time of the trace's last joints: the controller's last cycle (what the decider says later, with no data
    coming any more, is the shutdown's)."""
    with open(trace, "rb") as f:
        return max(m.log_time for _, ch, m in make_reader(f).iter_messages() if ch.topic.endswith("/joints"))


def judge(cell_path, trace: Path, threshold: float, self_threshold: float = 0.0) -> dict:
    """The oracle's verdict over every simulator tick of a recorded run (a gap in the ticks raises)."""
    from oracle import judge_ticks

    from services.common.cell import load_cell
    from services.common.robot import RobotModel

    cell = load_cell(cell_path)
    touching = {r.id: [p for p, why in RobotModel(r).self_excluded.items() if why == "always touching"] for r in cell.robots}
    ticks = truth_ticks(trace)
    assert ticks, "the trace holds no ground truth"
    return judge_ticks(cell_path, ticks, threshold, always_touching=touching, self_threshold=self_threshold)
