"""`cellguard check CELL [--json]`: validate a cell file; print the resolved cell."""

from __future__ import annotations

import json
import sys

from services.common.cell import Cell, CellError, load_cell


def add_arguments(p) -> None:
    p.add_argument("cell", metavar="CELL", help="cell YAML file")
    p.add_argument("--json", action="store_true", help="print the resolved cell as JSON")


def resolved(cell: Cell) -> dict:
    """The resolved cell in the documented JSON shape."""
    robots = []
    for r in cell.robots:
        robots.append(
            {
                "id": r.id,
                "urdf": r.urdf,
                "base": r.base.tolist(),
                "geometry": r.geometry,
                "joints": r.joint_names,
                "limits": r.limits,
                "links": list(r.links),
                "tool": None if r.tool is None else {"mesh": r.tool.mesh, "link": r.tool.link, "pose": r.tool.pose.tolist()},
                "self_collision": {"check": r.self_check, "allowed": [list(p) for p in r.self_allowed]},
            }
        )
    obstacles = [
        {"id": o.id, "shape": o.shape, "size": list(o.size), "mesh": o.mesh, "pose": o.pose.tolist(), "dynamic": o.dynamic}
        for o in cell.obstacles
    ]
    return {"cell": cell.name, "robots": robots, "obstacles": obstacles}


def contacts_at_start(cell: Cell, scene=None) -> list[str]:
    """One line per robot that touches something (another body, or one of its own links) at its program's first
    waypoint, naming the pair."""
    from services.common.engine import Scene

    scene = scene or Scene(cell)
    for r in cell.robots:
        scene.set_robot(r.id, r.program.waypoints[0].q)
    out = []
    for r in cell.robots:
        res = scene.query(r.id)
        for ln, pr in res.links.items():
            if pr.distance == 0.0:
                out.append(f"{r.id}:{ln} touches {pr.other} at the program's first waypoint")
        if res.self_pair is not None and res.self_pair[1].distance == 0.0:
            out.append(f"{r.id}:{res.self_pair[0]} touches its own {res.self_pair[1].other} at the program's first waypoint")
    return out


def run(args) -> int:
    try:
        cell = load_cell(args.cell)
    except CellError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for line in contacts_at_start(cell):
        print(f"warning: {args.cell}: {line}", file=sys.stderr)
    if args.json:
        print(json.dumps(resolved(cell), indent=2))
    else:
        print(f"{args.cell}: cell {cell.name!r} is valid: {len(cell.robots)} robots, {len(cell.obstacles)} obstacles, {cell.rate_hz:g} Hz")
    return 0
