"""Mesh building: URDF primitives as conservative triangle meshes, and the shipped tool meshes."""

from __future__ import annotations

import math

import numpy as np
import trimesh

# Round primitives become polyhedra that contain the true shape, so a mesh distance never
# exceeds the distance to the real surface (an inscribed polygon would be unsafe).
ROUND_SECTIONS = 48


def box(extents) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=[float(e) for e in extents])


def cylinder(radius: float, length: float, sections: int = ROUND_SECTIONS) -> trimesh.Trimesh:
    """Prism around +-length/2 on z whose flat sides touch the true cylinder from outside."""
    r_out = radius / math.cos(math.pi / sections)
    return trimesh.creation.cylinder(radius=r_out, height=length, sections=sections)


def sphere(radius: float, subdivisions: int = 3) -> trimesh.Trimesh:
    """Icosphere scaled so every face plane lies at or beyond the radius."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    inradius = float(np.min(np.abs(np.einsum("ij,ij->i", m.face_normals, m.triangles[:, 0, :]))))
    m.apply_scale(radius / inradius)
    return m


def _placed(mesh: trimesh.Trimesh, xyz=(0, 0, 0), rot: np.ndarray | None = None) -> trimesh.Trimesh:
    m = mesh.copy()
    t = np.eye(4)
    if rot is not None:
        t[:3, :3] = rot
    t[:3, 3] = xyz
    m.apply_transform(t)
    return m


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def welding_torch() -> trimesh.Trimesh:
    """A MIG torch in its flange frame (z out of the flange): mount, body, a 35 degree swan neck, nozzle."""
    parts = [
        _placed(cylinder(0.035, 0.04), (0, 0, 0.02)),  # flange mount and insulator
        _placed(cylinder(0.022, 0.16), (0, 0, 0.12)),  # torch body
    ]
    bend = math.radians(35)
    neck_len = 0.12
    neck_mid = np.array([math.sin(bend) * neck_len / 2, 0, 0.2 + math.cos(bend) * neck_len / 2])
    parts.append(_placed(cylinder(0.012, neck_len), neck_mid, _rot_y(bend)))
    tip = np.array([math.sin(bend) * neck_len, 0, 0.2 + math.cos(bend) * neck_len])
    nozzle_mid = tip + 0.025 * np.array([math.sin(bend), 0, math.cos(bend)])
    parts.append(_placed(cylinder(0.016, 0.05), nozzle_mid, _rot_y(bend)))
    return _merge(parts)


def gripper() -> trimesh.Trimesh:
    """A parallel two-finger gripper in its flange frame: adapter, housing, two open fingers."""
    parts = [
        _placed(cylinder(0.04, 0.02), (0, 0, 0.01)),  # adapter plate
        _placed(box([0.13, 0.06, 0.08]), (0, 0, 0.06)),  # housing
        _placed(box([0.02, 0.03, 0.09]), (0.045, 0, 0.145)),  # finger
        _placed(box([0.02, 0.03, 0.09]), (-0.045, 0, 0.145)),  # finger
    ]
    return _merge(parts)


def _merge(parts) -> trimesh.Trimesh:
    m = trimesh.util.concatenate(parts)
    m.merge_vertices()
    return m


TOOLS = {"welding_torch": welding_torch, "gripper": gripper}


def write_tools(folder) -> list[str]:
    """Write every shipped tool mesh as binary STL into ``folder`` (how cells/meshes/ is made)."""
    from pathlib import Path

    out = []
    Path(folder).mkdir(parents=True, exist_ok=True)
    for name, make in TOOLS.items():
        path = Path(folder) / f"{name}.stl"
        make().export(path, file_type="stl")
        out.append(str(path))
    return out


if __name__ == "__main__":
    import sys

    for p in write_tools(sys.argv[1] if len(sys.argv) > 1 else "cells/meshes"):
        print(p)
