"""`cellguard view CELL [--joints ...] [--obstacle ...] [-o FILE.png]`: a picture of the cell at given joints.

Every body is drawn from ``services.common.bodies`` (its mesh in its own frame, posed by
``body_poses``), the closest segment of each robot from the engine's witness points. Large meshes
are thinned for drawing only (``decimated``); the distances come from the full meshes.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from services.common.cell import CellError
from services.tools.distance import UsageError, add_pose_arguments, read_poses

DRAW_FACES = 1500  # most triangles drawn of one body: the xArm7's 41k draw in seconds, not minutes
LINK_RGB = {0: (0.55, 0.66, 0.80), 1: (0.62, 0.74, 0.62), 2: (0.80, 0.70, 0.55)}  # per robot, cycling
TOOL_RGB = (0.62, 0.20, 0.85)  # violet: unlike every link, obstacle and distance colour
OBSTACLE_RGBA = (0.60, 0.50, 0.40, 0.45)  # see-through, so nothing hides behind a wall or a block
LIGHT = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])


def add_arguments(p) -> None:
    add_pose_arguments(p)
    p.add_argument("-o", "--output", metavar="FILE.png", help="image to write (default: <cell>-view.png in the current folder)")
    p.add_argument("--elev", type=float, default=22.0, help="viewpoint elevation in degrees (default 22)")
    p.add_argument("--azim", type=float, default=-62.0, help="viewpoint azimuth in degrees (default -62)")


def decimated(mesh, max_faces: int):
    """``(vertices, faces)`` of ``mesh`` with at most ``max_faces`` triangles, by vertex clustering.

    Vertices are snapped to a grid (a coarser one until few enough faces are left), each cluster
    becomes its members' mean, and the triangles that collapse or repeat are dropped: the shape
    keeps its outline without holes. Only for pictures: distances always use the full mesh.
    """
    v = np.asarray(mesh.vertices, dtype=float)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if len(f) <= max_faces:
        return v, f
    lo = v.min(axis=0)
    size = float(np.ptp(v, axis=0).max()) / np.sqrt(max_faces) / 2 or 1.0
    for _ in range(60):
        key = np.floor((v - lo) / size).astype(np.int64)
        _, inv = np.unique(key, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        nf = inv[f]
        nf = nf[(nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])]
        _, first = np.unique(np.sort(nf, axis=1), axis=0, return_index=True)
        nf = nf[np.sort(first)]
        if len(nf) <= max_faces:
            break
        size *= 1.25
    n = int(inv.max()) + 1
    nv = np.zeros((n, 3))
    np.add.at(nv, inv, v)
    nv /= np.bincount(inv, minlength=n)[:, None]
    used, nf = np.unique(nf, return_inverse=True)
    return nv[used], nf.reshape(-1, 3)


def distance_rgb(d: float, d_min: float, d_max: float) -> tuple[float, float, float]:
    """Red inside d_min, orange inside d_max, green beyond."""
    return (0.90, 0.10, 0.10) if d <= d_min else (1.0, 0.55, 0.0) if d < d_max else (0.10, 0.70, 0.20)


def cell_joints(cell, given: dict) -> dict[str, tuple[float, ...]]:
    """Every robot's joints: the given ones, else its program's first waypoint."""
    return {r.id: tuple(given.get(r.id, r.program.waypoints[0].q)) for r in cell.robots}


def render(cell, joints: dict, obstacles: dict, path: str, *, elev: float = 22.0, azim: float = -62.0, models=None) -> dict:
    """Draw the cell with every robot at ``joints`` (all robots) and ``obstacles`` ({id: 4x4}, others
    where the cell puts them) to the PNG ``path``; returns the engine's QueryResult per robot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from services.common.bodies import body_meshes, body_poses, models_of, obstacle_body, robot_body
    from services.common.robot import TOOL_LINK
    from services.tools.distance import posed_scene

    models = models_of(cell, models)
    scene = posed_scene(cell, joints, obstacles.items(), models)
    results = {r.id: scene.query(r.id) for r in cell.robots}

    meshes = body_meshes(cell, models)
    poses = body_poses(cell, models, joints, obstacles)
    colour: dict[str, tuple] = {}
    for i, r in enumerate(cell.robots):
        for ln in models[r.id].links:
            colour[robot_body(r.id, ln)] = (*(TOOL_RGB if ln == TOOL_LINK else LINK_RGB[i % len(LINK_RGB)]), 1.0)
    for o in cell.obstacles:
        colour[obstacle_body(o.id)] = OBSTACLE_RGBA

    # one collection for every triangle, so matplotlib orders them all by depth together
    polys, rgba = [], []
    for name, mesh in meshes.items():
        v, f = decimated(mesh, DRAW_FACES)
        T = poses[name]
        tri = (v @ T[:3, :3].T + T[:3, 3])[f]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-15)
        shade = 0.45 + 0.55 * np.abs(n @ LIGHT)  # two-sided: some meshes wind their faces either way
        c = np.array(colour[name])
        face = np.empty((len(f), 4))
        face[:, :3] = np.clip(c[:3] * shade[:, None], 0.0, 1.0)
        face[:, 3] = c[3]
        polys.append(tri)
        rgba.append(face)
    polys = np.concatenate(polys)
    rgba = np.concatenate(rgba)

    fig = plt.figure(figsize=(10, 8.5))
    ax = fig.add_subplot(projection="3d")
    ax.computed_zorder = False  # the closest segments stay on top of the meshes
    ax.add_collection3d(Poly3DCollection(polys, facecolors=rgba, edgecolors="none", zorder=1))

    pts = polys.reshape(-1, 3)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    lo[2] = min(lo[2], 0.0)
    pad = 0.05 * float((hi - lo).max())
    lo, hi = lo - pad, hi + pad
    # the floor under the cell, for depth
    fx, fy = np.meshgrid([lo[0], hi[0]], [lo[1], hi[1]])
    ax.plot_surface(fx, fy, np.zeros_like(fx), color=(0.85, 0.85, 0.85), alpha=0.35, zorder=0, shade=False)

    pol = cell.policy
    lines = []
    for rid, res in results.items():
        p, q = np.asarray(res.point), np.asarray(res.other_point)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            continue
        rgb = distance_rgb(res.distance, pol.d_min, pol.d_max)
        ax.plot(*zip(p, q), color=rgb, linewidth=2.5, zorder=10)
        ax.scatter(*zip(p, q), color=[rgb], s=18, depthshade=False, zorder=11)
        mid = (p + q) / 2
        ax.text(*mid, f" {rid} {res.distance * 1000:.0f} mm", color=rgb, fontsize=9, fontweight="bold", zorder=12)
        lines.append(f"{rid}: {res.distance * 1000:.1f} mm  {res.link} -> {res.other}")

    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(tuple(hi - lo))  # equal scaling on every axis
    ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(f"cell {cell.name}\n" + "\n".join(lines), fontsize=10)
    legend = [Patch(color=LINK_RGB[i % len(LINK_RGB)], label=f"{r.id} links") for i, r in enumerate(cell.robots)]
    legend += [Patch(color=TOOL_RGB, label="tools"), Patch(color=OBSTACLE_RGBA, label="obstacles")]
    legend += [Line2D([], [], color=distance_rgb(d, pol.d_min, pol.d_max), linewidth=2.5, label=text) for d, text in (
        (pol.d_min, f"closest <= d_min {pol.d_min * 1000:.0f} mm"),
        ((pol.d_min + pol.d_max) / 2, f"closest < d_max {pol.d_max * 1000:.0f} mm"),
        (pol.d_max, "closest >= d_max"))]
    ax.legend(handles=legend, loc="upper left", fontsize=8, framealpha=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return results


def run(args) -> int:
    try:
        cell, given, poses = read_poses(args)
    except (CellError, UsageError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = args.output or f"{cell.name}-view.png"
    if not out.lower().endswith(".png"):
        print(f"error: -o {out}: the picture is a PNG, give a FILE.png", file=sys.stderr)
        return 2
    folder = Path(out).resolve().parent
    if not folder.is_dir():
        print(f"error: cannot write {out}: folder {folder} does not exist", file=sys.stderr)
        return 2
    try:
        render(cell, cell_joints(cell, given), dict(poses), out, elev=args.elev, azim=args.azim)
    except OSError as exc:
        print(f"error: cannot write {out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(out)
    return 0
