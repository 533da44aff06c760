"""URDF files, read in one place (yourdfpy): package:// resolution, joints, links, link geometry and mesh files."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from functools import lru_cache, partial
from pathlib import Path

import numpy as np

PACKAGE_PREFIX = "package://"
FILE_PREFIX = "file://"
GEOMETRY_KINDS = ("collision", "visual")


@dataclass(frozen=True)
class JointSpec:
    """An actuated joint: its limits (rad or m) and its velocity limit."""

    name: str
    lower: float
    upper: float
    velocity: float


@dataclass(frozen=True)
class TreeJoint:
    """A joint of the kinematic tree as the URDF writes it (no motion applied)."""

    name: str
    type: str  # revolute | continuous | prismatic | fixed | floating | planar
    parent: str
    child: str
    origin: np.ndarray  # 4x4 child2parent at zero motion
    axis: tuple[float, float, float] | None
    mimic: tuple[str, float, float] | None  # (joint it follows, multiplier, offset)


@lru_cache(maxsize=1)
def example_robot_data_root() -> Path:
    """The share folder the example-robot-data distribution installs its robots into."""
    import importlib.metadata as md

    try:
        dist = md.distribution("example-robot-data")
    except md.PackageNotFoundError:
        raise FileNotFoundError("example-robot-data is not installed") from None
    marker = "cmeel.prefix/share/example-robot-data/"
    for f in dist.files or ():
        s = str(f)
        if s.startswith(marker):
            return Path(dist.locate_file(marker)).resolve()
    raise FileNotFoundError("example-robot-data is installed but holds no cmeel.prefix/share/example-robot-data")


def is_package(uri: str) -> bool:
    """Whether a file name is a ``package://`` URI (a file of an installed package, not one beside the cell)."""
    return uri.startswith(PACKAGE_PREFIX)


def resolve_package(uri: str) -> str:
    """Resolve ``package://example-robot-data/...`` (the only package URDFs here use) to a file path."""
    rest = uri[len(PACKAGE_PREFIX):]
    pkg, _, sub = rest.partition("/")
    if pkg != "example-robot-data":
        raise FileNotFoundError(f"unknown package {pkg!r} in {uri!r}")
    return str(example_robot_data_root() / sub)


def mesh_path(filename: str, urdf: str) -> str:
    """The path of a mesh file a URDF names: package:// resolved (FileNotFoundError for an unknown package),
    file:// taken off, a relative name against the URDF's folder."""
    if is_package(filename):
        path = resolve_package(filename)
    elif filename.startswith(FILE_PREFIX):
        path = filename[len(FILE_PREFIX):]
    else:
        path = filename if os.path.isabs(filename) else os.path.join(os.path.dirname(urdf), filename)
    return os.path.normpath(path)


def filename_handler(urdf: str):
    """yourdfpy's filename_handler for the URDF at ``urdf`` (see mesh_path)."""
    return partial(mesh_path, urdf=urdf)


@lru_cache(maxsize=32)
def load_urdf(path: str):
    """The parsed URDF (a yourdfpy.URDF, meshes not loaded), once per path and process."""
    import yourdfpy

    return yourdfpy.URDF.load(
        path,
        filename_handler=filename_handler(path),
        load_meshes=False,
        load_collision_meshes=False,
        build_scene_graph=False,
        build_collision_scene_graph=False,
    )


def link_order(path: str) -> list[str]:
    """Links root first, children in joint order (a stable kinematic order)."""
    u = load_urdf(path)
    children: dict[str, list[str]] = {}
    for j in u.robot.joints:
        children.setdefault(j.parent, []).append(j.child)
    child_links = {j.child for j in u.robot.joints}
    roots = [ln.name for ln in u.robot.links if ln.name not in child_links]
    if len(roots) != 1:
        raise ValueError(f"URDF must have exactly one root link, found {roots}")
    out, stack = [], [roots[0]]
    while stack:
        ln = stack.pop(0)
        out.append(ln)
        stack[0:0] = children.get(ln, [])
    return out


def urdf_summary(path: str) -> tuple[list[JointSpec], dict[str, list[str]]]:
    """(actuated joints with limits, {"collision": links, "visual": links, "all": links}) of a URDF."""
    u = load_urdf(path)
    joints = []
    for name in u.actuated_joint_names:
        j = u.joint_map[name]
        if j.type == "continuous" or j.limit is None or j.limit.lower is None:
            lo, hi = -4 * math.pi, 4 * math.pi
        else:
            lo, hi = float(j.limit.lower), float(j.limit.upper)
        vel = float(j.limit.velocity) if j.limit is not None and j.limit.velocity else 1.0
        joints.append(JointSpec(name, lo, hi, vel))
    order = link_order(path)
    coll = [ln for ln in order if u.link_map[ln].collisions]
    vis = [ln for ln in order if u.link_map[ln].visuals]
    return joints, {"collision": coll, "visual": vis, "all": order}


def tree(path: str) -> tuple[str, list[TreeJoint]]:
    """(root link, the joint above every other link, in link_order) of a URDF."""
    u = load_urdf(path)
    order = link_order(path)
    by_child = {}
    for ln in order[1:]:
        for j in u.robot.joints:
            if j.child == ln:
                by_child[ln] = j
    out = []
    for j in by_child.values():
        origin = np.array(j.origin, dtype=float) if j.origin is not None else np.eye(4)
        axis = None if j.axis is None else tuple(float(x) for x in j.axis)
        mimic = None
        if j.mimic is not None:
            mult = float(j.mimic.multiplier if j.mimic.multiplier is not None else 1.0)
            off = float(j.mimic.offset if j.mimic.offset is not None else 0.0)
            mimic = (j.mimic.joint, mult, off)
        out.append(TreeJoint(j.name, j.type, j.parent, j.child, origin, axis, mimic))
    return order[0], out


def _elements(link, geometry: str) -> list:
    """A yourdfpy link's collision or visual elements."""
    if geometry not in GEOMETRY_KINDS:
        raise ValueError(f"geometry must be one of {', '.join(GEOMETRY_KINDS)}, not {geometry!r}")
    return link.collisions if geometry == "collision" else link.visuals


def link_geometry(path: str, link: str, geometry: str):
    """A link's ``geometry`` elements (each in its ``origin`` frame) merged into one trimesh in the link frame;
    None when it has none with triangles."""
    import trimesh

    parts = []
    for el in _elements(load_urdf(path).link_map[link], geometry):
        m = _element_mesh(el.geometry, path)
        if m is None or len(m.faces) == 0:
            continue
        if el.origin is not None:
            m.apply_transform(np.asarray(el.origin, dtype=float))
        parts.append(m)
    if not parts:
        return None
    return trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]


def _element_mesh(geom, path: str):
    import trimesh

    from services.common import meshes as meshlib

    if geom.mesh is not None:
        m = trimesh.load(mesh_path(geom.mesh.filename, path), force="mesh")
        if geom.mesh.scale is not None:
            m.apply_scale(np.asarray(geom.mesh.scale, dtype=float))
        return m
    if geom.box is not None:
        return meshlib.box(geom.box.size)
    if geom.cylinder is not None:
        return meshlib.cylinder(geom.cylinder.radius, geom.cylinder.length)
    if geom.sphere is not None:
        return meshlib.sphere(geom.sphere.radius)
    return None


def mesh_files(path: str, geometry: str) -> list[str]:
    """Mesh files a URDF's ``collision`` or ``visual`` elements name, resolved to paths (missing files too, and an
    unknown package's URI as written), each once, in the order the URDF names them."""
    u = load_urdf(path)
    out: list[str] = []
    for ln in u.robot.links:
        for el in _elements(ln, geometry):
            name = el.geometry.mesh.filename if el.geometry is not None and el.geometry.mesh is not None else None
            if not name:
                continue
            try:
                p = mesh_path(name, path)
            except FileNotFoundError:
                p = os.path.normpath(name)
            if p not in out:
                out.append(p)
    return out
