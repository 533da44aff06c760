"""Scenarios nobody tuned: variants of the shipped cells, each run as a closed loop and judged by the oracle.

A variant moves the obstacles by a few centimetres, may drop an extra obstacle near a robot's
path, plays every program (and the clamp's motion) 40 % faster to 40 % slower, and may give the
robots other priorities. Run as a script for more than the suite runs:

    python tests/scenarios.py --scenarios 30
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))

from conftest import CELLS, PANEL, TWO_ARM  # noqa: E402

SHIPPED = {"two_arm": TWO_ARM, "panel": PANEL}


def variant(base: str, seed: int, folder: Path) -> tuple[Path, dict]:
    """Write variant ``seed`` of shipped cell ``base`` into ``folder``: (its path, what was changed)."""
    rng = np.random.default_rng(seed)
    doc = yaml.safe_load(Path(SHIPPED[base]).read_text())
    doc["cell"] = f"{base}_v{seed}"
    what: dict = {"base": base, "seed": seed}
    for r in doc["robots"]:
        if "tool" in r:
            r["tool"]["mesh"] = str(CELLS / r["tool"]["mesh"])
    speed = float(rng.uniform(0.6, 1.4))  # program time scale: < 1 is faster
    what["time_scale"] = round(speed, 3)
    for r in doc["robots"]:
        for w in r["program"]["waypoints"]:
            if "t" in w:
                w["t"] = round(w["t"] * speed, 4)
    for o in doc["obstacles"]:
        if o.get("motion"):
            for w in o["motion"]["waypoints"]:
                w["t"] = round(w["t"] * speed, 4)
        elif not o.get("dynamic"):
            xyz = o["pose"]["xyz"]
            shift = rng.uniform(-0.04, 0.04, 2)
            o["pose"]["xyz"] = [round(float(xyz[0] + shift[0]), 4), round(float(xyz[1] + shift[1]), 4), xyz[2]]
            what[f"moved_{o['id']}"] = [round(float(x), 3) for x in shift]
    if len(doc["robots"]) > 1 and rng.random() < 0.5:
        order = rng.permutation(len(doc["robots"]))
        for r, p in zip(doc["robots"], order):
            r["priority"] = int(p)
        what["priorities"] = {r["id"]: r["priority"] for r in doc["robots"]}
    if rng.random() < 0.6:
        extra = _extra_obstacle(doc, rng)
        if extra is not None:
            doc["obstacles"].append(extra)
            what["extra"] = extra
    path = folder / f"{doc['cell']}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path, what


def _extra_obstacle(doc: dict, rng) -> dict | None:
    """A small box or cylinder 0.1-0.3 m off a point of one robot's path (off its tool's track), clear of every
    robot at its program's first waypoint."""
    import trimesh

    from services.common.cell import parse_cell
    from services.common.engine import Scene
    from services.common.program import trajectory

    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "probe.yaml"
        p.write_text(yaml.safe_dump(doc, sort_keys=False))
        cell = parse_cell(p.read_text(), str(p), Path(tmp))
    scene = Scene(cell)  # robots at their first waypoints
    start = []
    for b in scene.whole.values():
        if b.robot is not None:
            m = b.mesh.copy()
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = b.R, b.t
            start.append(m.apply_transform(T))
    clear = cell.policy.d_min + cell.policy.hysteresis + 0.02
    r = cell.robots[int(rng.integers(len(cell.robots)))]
    tr = trajectory(r)
    for _ in range(20):
        T = scene.models[r.id].fk(tr.position(float(rng.uniform(0.2, 0.8)) * tr.duration))
        tip = T["tool" if r.tool else scene.models[r.id].links[-1]][:3, 3]
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        centre = tip + direction * float(rng.uniform(0.1, 0.3))
        if centre[2] < 0.05:
            continue
        shape = "box" if rng.random() < 0.5 else "cylinder"
        size = [0.08, 0.08, 0.08] if shape == "box" else [0.04, 0.1]
        reach = 0.07 if shape == "box" else 0.065  # its circumradius
        if all(trimesh.proximity.closest_point(m, [centre])[1][0] > reach + clear for m in start):
            return {"id": "extra", "shape": shape, "size": size, "pose": {"xyz": [round(float(c), 4) for c in centre]},
                    "dynamic": False}
    return None


def blocked(cell_path: Path) -> dict[str, bool]:
    """Per robot, whether its own path (the other robots left out) comes within d_min of a static obstacle over
    its program sampled every 10 ms: such a program is held there for good. (Which programs must finish is
    sorted out with the engine; whether anything touched is the oracle's verdict, in check.)"""
    from services.common.cell import load_cell
    from services.common.engine import Scene
    from services.common.program import trajectory

    cell = load_cell(cell_path)
    scene = Scene(cell)
    for o in cell.obstacles:
        scene.set_enabled(f"obstacle:{o.id}", not o.dynamic)
    out = {}
    for r in cell.robots:
        for x in cell.robots:
            scene.set_enabled_robot(x.id, x.id == r.id)
        tr = trajectory(r)
        out[r.id] = any(scene.query(r.id).distance <= cell.policy.d_min + 0.005
                        for t in np.arange(0.0, tr.duration + 1e-9, 0.01) if scene.set_robot(r.id, tr.position(t)) is None)
    return out


def check(cell_path: Path, trace: Path, summary: dict, stuck: dict[str, bool] | None = None) -> list[str]:
    """What went wrong in a scenario's closed loop (empty: nothing): contact by the oracle over every tick, and
    programs that are not blocked but did not finish."""
    from closedloop import TOL, judge

    from services.common.cell import load_cell

    cell = load_cell(cell_path)
    problems = []
    verdict = judge(cell_path, trace, cell.policy.d_min - TOL, self_threshold=0.0)
    for rid, v in verdict.items():
        if not v["proven_above"]:
            problems.append(f"{rid}: the oracle finds {v['min_distance']:.4f} m, below d_min - {TOL} (contact or near it)")
    stuck = blocked(cell_path) if stuck is None else stuck
    for rid, r in summary["robots"].items():
        if not r["finished"] and not stuck[rid]:
            problems.append(f"{rid}: its path is clear but it did not finish ({r['waiting']})")
    return problems


def run_scenario(base: str, seed: int, folder: Path) -> tuple[dict, list[str]]:
    from closedloop import run

    from services.common.cell import load_cell
    from services.common.program import trajectory

    path, what = variant(base, seed, folder)
    cell = load_cell(path)
    nominal = max(trajectory(r).duration for r in cell.robots)
    trace = folder / f"{path.stem}.mcap"
    stuck = blocked(path)
    what["blocked"] = [rid for rid, b in stuck.items() if b]
    # a blocked program never ends: the run stops after a while (the others must have finished by then);
    # otherwise it ends when every program has, and fails if that takes longer than --timeout
    limit = ["--duration", f"{4 * nominal + 20:.1f}"] if what["blocked"] else ["--timeout", "300"]
    # judged by the oracle from the trace (check): the run's own true minimum is not needed
    summary, _ = run(path, *limit, "--no-truth", record=trace, timeout=600)
    return {"what": what, "summary": summary}, check(path, trace, summary, stuck)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", type=int, default=10, help="how many variants (alternating the two shipped cells)")
    ap.add_argument("--seed", type=int, default=1000, help="first seed")
    a = ap.parse_args()
    failed = 0
    with tempfile.TemporaryDirectory(prefix="cellguard-scenarios-") as tmp:
        for k in range(a.scenarios):
            base = ("two_arm", "panel")[k % 2]
            result, problems = run_scenario(base, a.seed + k, Path(tmp))
            rs = result["summary"]["robots"]
            times = ", ".join(f"{rid} {r['program_time_s'] or float('nan'):.2f}/{r['nominal_time_s']:.2f} s" for rid, r in rs.items())
            print(f"{base} seed {a.seed + k}: {'FAIL ' + '; '.join(problems) if problems else 'ok'} | {times} | {result['what']}")
            failed += bool(problems)
    print(f"{a.scenarios - failed} of {a.scenarios} scenarios passed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
