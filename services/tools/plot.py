"""`cellguard plot TRACE [-o DIR]`: per robot, distance with d_max and the override over time, as PNG (the paper's Figs. 8-12)."""

from __future__ import annotations

import sys
from collections import defaultdict
from pathlib import Path


def add_arguments(p) -> None:
    p.add_argument("trace", metavar="TRACE.mcap", help="a trace written by `cellguard record` or `cellguard run --record`")
    p.add_argument("-o", "--output", default=".", metavar="DIR", help="folder for the PNG files (default: here)")


def series(path: str) -> dict:
    """{robot: {"closest": [(t, distance)], "override": [(t, value, d_max, d_min, hold)], "applied": [(t, override)]}} from a trace."""
    from protocol import keys
    from protocol.errors import ProtocolError
    from protocol.messages import CellJoints, Closest, Override, decode
    from services.common.trace import read_messages

    from services.launcher.core import SafetyCost

    out: dict = defaultdict(lambda: {"closest": [], "override": [], "applied": [], "cost": SafetyCost()})
    joints = defaultdict(list)
    cell = None
    for _schema, channel, message in read_messages(path):
        data = message.data
        try:
            k = keys.parse(channel.topic)
        except ProtocolError:
            continue
        cell = cell or k.cell
        try:
            if k.kind == "closest":
                m = decode(data, Closest)
                if m.complete:
                    out[m.robot]["closest"].append((m.stamp_ns, m.distance))
                    if m.self_pair is not None:
                        out[m.robot].setdefault("own", []).append((m.stamp_ns, m.self_pair.distance))
                else:
                    out[m.robot].setdefault("incomplete", []).append(m.stamp_ns)
            elif k.kind == "override":
                m = decode(data, Override)
                out[m.robot]["override"].append((m.stamp_ns, m.value, m.d_max, m.d_min, m.hold))
            elif k.kind == "joints":
                for m in decode(data, CellJoints).robots:
                    out[m.robot]["applied"].append((m.stamp_ns, m.override))
                    joints[m.robot].append((m.stamp_ns, m.state, m.override))
        except ProtocolError:
            continue
    for rid, js in joints.items():
        for j in sorted(js):
            out[rid]["cost"].add(*j)
    nominal = {}
    try:
        from services.common.program import trajectory
        from services.common.trace import trace_cell

        tc = trace_cell(path)
        nominal = {r.id: trajectory(r).duration for r in tc.robots} if tc is not None else {}
    except Exception:  # a trace without its cell: no time alone to compare with
        nominal = {}
    for rid, r in out.items():
        r["nominal_s"] = nominal.get(rid)
    return {"cell": cell, "robots": dict(out)}


def cost_text(r: dict) -> str:
    """The cost of safety in one line: program time against the time alone at full speed, time held and slowed."""
    c = r["cost"]
    prog = "not finished" if c.program_s is None else f"program {c.program_s:.2f} s"
    if r.get("nominal_s") is not None:
        prog += f" (alone at full speed {r['nominal_s']:.2f} s)"
    return f"{prog}, held {c.held_ns / 1e9:.2f} s, slowed {c.slowed_ns / 1e9:.2f} s"


def plot(path: str, folder: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = series(path)
    robots = data["robots"]
    if not robots:
        raise ValueError(f"{path}: no closest, override or joints messages to plot")
    t0 = min(s[0][0] for r in robots.values() for k, s in r.items() if k in ("closest", "override", "applied") and s)
    Path(folder).mkdir(parents=True, exist_ok=True)
    files = []
    for rid, r in sorted(robots.items()):
        fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(9, 6))
        if r["closest"]:
            t, d = zip(*r["closest"])
            ax1.plot([(x - t0) / 1e9 for x in t], d, label="minimum distance", color="tab:blue")
        if r.get("own"):
            t, d = zip(*r["own"])
            ax1.plot([(x - t0) / 1e9 for x in t], d, ".", markersize=2, label="closest pair of its own links", color="tab:purple")
        if r.get("incomplete"):
            ax1.plot([(x - t0) / 1e9 for x in r["incomplete"]], [0.0] * len(r["incomplete"]), "x", color="tab:red", markersize=3,
                     label="incomplete cycle (held)")
        if r["override"]:
            t, v, dmax, dmin, hold = zip(*r["override"])
            ts = [(x - t0) / 1e9 for x in t]
            ax1.plot(ts, dmax, label="d_max", color="tab:red", linestyle="--")
            ax1.plot(ts, dmin, label="d_min", color="tab:gray", linestyle=":")
            ax2.plot(ts, [100 * x for x in v], label="decided override", color="tab:green")
        if r["applied"]:
            t, a = zip(*r["applied"])
            ax2.plot([(x - t0) / 1e9 for x in t], [100 * x for x in a], label="applied by the controller", color="tab:orange", alpha=0.7)
        ax1.set_ylabel("distance [m]")
        ax1.set_title(f"{data['cell']}: {rid}\n{cost_text(r)}", fontsize=10)
        ax1.legend(loc="upper right")
        ax1.grid(True, alpha=0.3)
        ax2.set_ylabel("speed override [%]")
        ax2.set_xlabel("time [s]")
        ax2.set_ylim(-5, 105)
        ax2.legend(loc="lower right")
        ax2.grid(True, alpha=0.3)
        fig.tight_layout()
        f = str(Path(folder) / f"{data['cell']}_{rid}.png")
        fig.savefig(f, dpi=100)
        plt.close(fig)
        files.append(f)
    return files


def run(args) -> int:
    if not Path(args.trace).is_file():
        print(f"error: {args.trace}: no such trace file", file=sys.stderr)
        return 2
    try:
        files = plot(args.trace, args.output)
    except Exception as exc:  # a trace that is not MCAP or holds nothing to plot
        print(f"error: {args.trace}: {exc}", file=sys.stderr)
        return 2
    for f in files:
        print(f)
    return 0
