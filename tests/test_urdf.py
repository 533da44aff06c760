"""The one URDF reader: package:// resolution, mesh paths and the mesh files a URDF names."""

import os

import numpy as np
import pytest

from conftest import TWO_ARM
from services.common.cell import load_cell
from services.common.urdf import example_robot_data_root, link_geometry, mesh_files, mesh_path, tree, urdf_summary

PARTS = ("base", "shoulder", "upperarm", "forearm", "wrist1", "wrist2", "wrist3")


def test_mesh_files_of_the_ur5_per_geometry_kind():
    urdf = load_cell(TWO_ARM).robot("ur5").urdf
    folder = example_robot_data_root() / "robots/ur_description/meshes/ur5"
    assert mesh_files(urdf, "collision") == [str(folder / "collision" / f"{p}.stl") for p in PARTS]
    assert mesh_files(urdf, "visual") == [str(folder / "visual" / f"{p}.dae") for p in PARTS]
    with pytest.raises(ValueError, match="geometry"):
        mesh_files(urdf, "inertial")


def test_mesh_path_forms(tmp_path):
    urdf = str(tmp_path / "robots" / "arm.urdf")
    root = example_robot_data_root()
    assert mesh_path("package://example-robot-data/robots/x/../a.stl", urdf) == str(root / "robots" / "a.stl")
    assert mesh_path("file:///opt/m/a.stl", urdf) == "/opt/m/a.stl"
    assert mesh_path("/opt/m/a.stl", urdf) == "/opt/m/a.stl"
    assert mesh_path("meshes/./a.stl", urdf) == str(tmp_path / "robots" / "meshes" / "a.stl")  # beside the URDF
    with pytest.raises(FileNotFoundError, match="unknown package"):
        mesh_path("package://elsewhere/a.stl", urdf)


URDF = """<robot name="two">
  <link name="base">
    <collision><geometry><mesh filename="meshes/base.stl"/></geometry></collision>
    <visual><geometry><mesh filename="package://elsewhere/base.dae"/></geometry></visual>
  </link>
  <link name="arm">
    <collision><origin xyz="0 0 0.5"/><geometry><box size="0.1 0.2 0.3"/></geometry></collision>
    <collision><geometry><mesh filename="file:///abs/arm.stl"/></geometry></collision>
    <collision><geometry><mesh filename="meshes/base.stl"/></geometry></collision>
  </link>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="arm"/><origin xyz="0 0 1"/><axis xyz="0 0 2"/>
    <limit lower="-1" upper="2" velocity="3" effort="1"/>
  </joint>
</robot>
"""


def test_a_written_urdf(tmp_path):
    path = tmp_path / "two.urdf"
    path.write_text(URDF)
    urdf = str(path)
    # missing files and an unknown package are listed too (as resolved, or as written), each once
    assert mesh_files(urdf, "collision") == [str(tmp_path / "meshes" / "base.stl"), "/abs/arm.stl"]
    assert mesh_files(urdf, "visual") == [os.path.normpath("package://elsewhere/base.dae")]
    joints, links = urdf_summary(urdf)
    assert [(j.name, j.lower, j.upper, j.velocity) for j in joints] == [("j1", -1.0, 2.0, 3.0)]
    assert links == {"collision": ["base", "arm"], "visual": ["base"], "all": ["base", "arm"]}
    root, joints = tree(urdf)
    assert root == "base" and [(j.name, j.type, j.parent, j.child, j.mimic) for j in joints] == [("j1", "revolute", "base", "arm", None)]
    assert np.array_equal(joints[0].origin[:3, 3], [0.0, 0.0, 1.0]) and joints[0].axis == (0.0, 0.0, 2.0)
    with pytest.raises(ValueError, match="geometry"):
        link_geometry(urdf, "arm", "inertial")
