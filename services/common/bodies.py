"""Every body of a cell (robot links, tools, obstacles): its mesh in its own frame and its pose in the cell frame.

This is the one place that says where a body is. A link's mesh is its URDF elements, each in its
``origin`` frame, in the link frame; a tool's mesh is in the tool frame, which is ``tool.pose`` in
its flange link's frame; an obstacle's mesh is in the obstacle frame, which is its ``pose`` (or its
scripted motion at time t, or the pose last published for it) in the cell frame. The engine, the
simulator's truth, point velocities, the 3D views and the figures all go through here or through
``RobotModel.poses``, which this module calls.
"""

from __future__ import annotations

import numpy as np
import trimesh

from services.common import meshes as meshlib
from services.common.cell import Cell, ObstacleSpec
from services.common.robot import RobotModel


def robot_body(rid: str, link: str) -> str:
    """The name of a robot's link (or its tool, link "tool") as distances report it: "<robot>:<link>"."""
    return f"{rid}:{link}"


def obstacle_body(oid: str) -> str:
    """The name of an obstacle as distances report it: "obstacle:<id>"."""
    return f"obstacle:{oid}"


def obstacle_mesh(o: ObstacleSpec) -> trimesh.Trimesh:
    """An obstacle's mesh in its own frame (round shapes as polyhedra that contain them)."""
    if o.shape == "box":
        return meshlib.box(o.size)
    if o.shape == "cylinder":
        return meshlib.cylinder(o.size[0], o.size[1])
    if o.shape == "sphere":
        return meshlib.sphere(o.size[0])
    m = trimesh.load(o.mesh, force="mesh")
    if o.size and o.size[0] != 1.0:
        m.apply_scale(o.size[0])
    return m


def models_of(cell: Cell, models: dict[str, RobotModel] | None = None) -> dict[str, RobotModel]:
    return models if models is not None else {r.id: RobotModel(r) for r in cell.robots}


def body_meshes(cell: Cell, models: dict[str, RobotModel] | None = None) -> dict[str, trimesh.Trimesh]:
    """Body name -> mesh in the body's own frame, robots in cell order (links, then the tool), then obstacles."""
    models = models_of(cell, models)
    out: dict[str, trimesh.Trimesh] = {}
    for r in cell.robots:
        for ln, mesh in models[r.id].link_meshes().items():
            out[robot_body(r.id, ln)] = mesh
    for o in cell.obstacles:
        out[obstacle_body(o.id)] = obstacle_mesh(o)
    return out


def body_poses(cell: Cell, models: dict[str, RobotModel], joints: dict[str, "np.ndarray | tuple"],
               obstacles: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Body name -> body2cell 4x4 for the robots' geometry links and tools at ``joints`` (robots not given are
    left out) and every obstacle (``obstacles`` overrides an obstacle's pose from the cell file)."""
    obstacles = obstacles or {}
    out: dict[str, np.ndarray] = {}
    for r in cell.robots:
        if r.id not in joints:
            continue
        m = models[r.id]
        T = m.fk(joints[r.id])
        for ln in m.links:
            out[robot_body(r.id, ln)] = T[ln]
    for o in cell.obstacles:
        out[obstacle_body(o.id)] = np.asarray(obstacles.get(o.id, o.pose), dtype=float)
    return out
