"""Robot geometry: URDF resolution, forward kinematics against hand-computed poses, point velocities."""

import math

import numpy as np
import pytest

from conftest import PANEL, TWO_ARM
from services.common.cell import load_cell
from services.common.robot import RobotModel

# UR5 joint origins from its URDF, chained by hand at q = 0: shoulder 0.089159 up; upper arm
# 0.13585 along y, then turned by Ry(pi/2); elbow (0, -0.1197, 0.425) in that frame is
# (+0.425, -0.1197, 0); wrist 1 adds 0.39225 along x and turns to Ry(pi); wrist 2 adds 0.093
# along y; wrist 3 adds 0.09465 along the turned z (world -z).
UR5_WRIST3_AT_ZERO = np.array([0.425 + 0.39225, 0.13585 - 0.1197 + 0.093, 0.089159 - 0.09465])


@pytest.fixture(scope="module")
def ur5(two_arm):
    return RobotModel(two_arm.robot("ur5"))


@pytest.fixture(scope="module")
def ur10(two_arm):
    return RobotModel(two_arm.robot("ur10"))


def test_fk_matches_hand_computed_pose(ur5):
    T = ur5.fk(np.zeros(6))
    assert np.allclose(T["wrist_3_link"][:3, 3], UR5_WRIST3_AT_ZERO, atol=1e-12)
    # wrist 3 frame: Ry(pi) about the base -> x flips, z flips
    assert np.allclose(T["wrist_3_link"][:3, :3], np.diag([-1.0, 1.0, -1.0]), atol=1e-9)
    # pan by +90 degrees turns everything about the base z axis
    Tp = ur5.fk([math.pi / 2, 0, 0, 0, 0, 0])
    x, y, z = UR5_WRIST3_AT_ZERO
    assert np.allclose(Tp["wrist_3_link"][:3, 3], [-y, x, z], atol=1e-9)


def test_base_pose_and_tool_on_flange(ur10, two_arm):
    cell = two_arm
    spec = cell.robot("ur10")
    T = ur10.fk(np.zeros(6))
    # the UR10 stands at x = 1 m turned by pi: its base link origin is there
    assert np.allclose(T["base_link"][:3, 3], [1.0, 0.0, 0.0])
    assert np.allclose(T["tool"], T[spec.tool.link] @ spec.tool.pose)
    assert "tool" in ur10.links and "tool" in ur10.link_meshes()


def test_link_meshes_resolve_package_uris(ur5):
    meshes = ur5.link_meshes()
    assert set(meshes) == set(ur5.links)
    assert len(meshes["upper_arm_link"].faces) == 1176  # the UR5 collision STL
    assert sum(len(meshes[ln].faces) for ln in ur5.links if ln not in ("tool", "ee_link")) == 5328


def test_point_velocity_matches_finite_difference(ur5):
    rng = np.random.default_rng(3)
    for _ in range(10):
        q = rng.uniform(-2, 2, 6)
        qd = rng.uniform(-1, 1, 6)
        for link in ("forearm_link", "wrist_3_link", "tool"):
            T = ur5.fk(q)[link]
            local = np.array([0.03, -0.02, 0.05, 1.0])
            p = (T @ local)[:3]
            v = ur5.point_velocity(q, qd, link, p)
            h = 1e-6
            fd = ((ur5.fk(q + qd * h)[link] @ local)[:3] - (ur5.fk(q - qd * h)[link] @ local)[:3]) / (2 * h)
            assert np.allclose(v, fd, atol=1e-7)


def test_base_link_point_does_not_move(ur5):
    assert np.allclose(ur5.point_velocity(np.zeros(6), np.ones(6), "base_link", [0.1, 0, 0]), 0)


def test_bad_joint_vectors(ur5):
    with pytest.raises(ValueError, match="expected 6 joint values"):
        ur5.fk([0, 0])
    with pytest.raises(ValueError, match="finite"):
        ur5.fk([0, 0, 0, float("nan"), 0, 0])


def test_seven_dof_arm_loads(panel):
    m = RobotModel(panel.robots[0])
    T = m.fk(np.zeros(7))
    assert "tool" in T and len(m.joint_names) == 7


@pytest.mark.parametrize("cellfile, rid", [(TWO_ARM, "ur5"), (TWO_ARM, "ur10"), (PANEL, "xarm7")])
def test_fk_matches_yourdfpy_scene_graph(cellfile, rid):
    """Our FK (products of per-joint factors) against yourdfpy's own scene graph at random joints."""
    import yourdfpy

    from services.common.urdf import filename_handler

    spec = load_cell(cellfile).robot(rid)
    model = RobotModel(spec)
    u = yourdfpy.URDF.load(spec.urdf, filename_handler=filename_handler(spec.urdf), load_meshes=False, load_collision_meshes=False)
    rng = np.random.default_rng(1)
    for _ in range(5):
        q = np.array([rng.uniform(max(j.lower, -3), min(j.upper, 3)) for j in spec.joints])
        u.update_cfg(dict(zip(spec.joint_names, q)))
        T, axes = model.frames(q)
        for ln in model.links:
            if ln == "tool":
                continue
            want = spec.base @ u.get_transform(frame_to=ln, frame_from=u.base_link)
            assert np.allclose(T[ln], want, atol=1e-12), ln


SLIDE_URDF = """<?xml version="1.0"?>
<robot name="slide">
  <link name="base"><collision><geometry><box size="0.2 0.2 0.1"/></geometry></collision></link>
  <link name="carriage"><collision><geometry><box size="0.1 0.1 0.1"/></geometry></collision></link>
  <link name="arm"><collision><origin xyz="0.2 0 0"/><geometry><box size="0.4 0.05 0.05"/></geometry></collision></link>
  <link name="mount"/>
  <link name="finger"><collision><geometry><box size="0.02 0.02 0.06"/></geometry></collision></link>
  <link name="finger2"><collision><geometry><box size="0.02 0.02 0.06"/></geometry></collision></link>
  <joint name="rail" type="prismatic">
    <parent link="base"/><child link="carriage"/><origin xyz="0 0 0.1" rpy="0.1 0.2 0.3"/><axis xyz="1 0 0"/>
    <limit lower="-0.5" upper="0.5" velocity="1" effort="1"/>
  </joint>
  <joint name="turn" type="revolute">
    <parent link="carriage"/><child link="arm"/><origin xyz="0 0 0.1" rpy="0 0.3 0"/><axis xyz="0 1 1"/>
    <limit lower="-3" upper="3" velocity="2" effort="1"/>
  </joint>
  <joint name="fix" type="fixed"><parent link="arm"/><child link="mount"/><origin xyz="0.4 0 0" rpy="0 0 0.5"/></joint>
  <joint name="grip" type="prismatic">
    <parent link="mount"/><child link="finger"/><origin xyz="0 0.02 0"/><axis xyz="0 1 0"/>
    <limit lower="0" upper="0.04" velocity="0.1" effort="1"/>
  </joint>
  <joint name="grip2" type="prismatic">
    <parent link="mount"/><child link="finger2"/><origin xyz="0 -0.02 0"/><axis xyz="0 1 0"/>
    <limit lower="-0.04" upper="0" velocity="0.1" effort="1"/>
    <mimic joint="grip" multiplier="-1" offset="0.001"/>
  </joint>
</robot>
"""

SLIDE_CELL = """cell: slide
rate_hz: 100
robots:
  - id: s
    urdf: slide.urdf
    base: {xyz: [0.1, -0.2, 0.3], rpy: [0.0, 0.0, 0.7]}
    program:
      waypoints:
        - {q: [0.0, 0.0, 0.0]}
obstacles:
  - id: block
    shape: box
    size: [0.1, 0.1, 0.1]
    pose: {xyz: [1.0, 1.0, 0.0]}
policy:
  kind: constant
"""


@pytest.mark.parametrize("which", ["ur5", "xarm7", "slide"])
def test_poses_are_the_joint_by_joint_products_bit_for_bit(which, two_arm, panel, tmp_path):
    """poses() forms every joint's factor at once: the same values, to the bit, as the definition taken joint by joint
    (parent @ (M0 + cos v Mc + sin v Ms), parent @ (M0 + v Ms), parent @ M0), revolute, prismatic, mimic and fixed."""
    from services.common.robot import TOOL_LINK

    if which == "slide":
        (tmp_path / "slide.urdf").write_text(SLIDE_URDF)
        (tmp_path / "cell.yaml").write_text(SLIDE_CELL)
        spec = load_cell(tmp_path / "cell.yaml").robots[0]
    else:
        spec = (two_arm if which == "ur5" else panel).robot(which)
    m = RobotModel(spec)
    rng = np.random.default_rng(5)
    for _ in range(50):
        q = tuple(float(rng.uniform(max(j.lower, -3), min(j.upper, 3))) for j in spec.joints)
        want = {m.root: spec.base}
        for j, (M0, Mc, Ms) in zip(m._chain, m._factors):
            v = None if j.kind == "fixed" else q[j.index] * j.multiplier + j.offset
            X = M0 if v is None else M0 + math.cos(v) * Mc + math.sin(v) * Ms if j.kind == "revolute" else M0 + v * Ms
            want[j.child] = want[j.parent] @ X
        if spec.tool:
            want[TOOL_LINK] = want[spec.tool.link] @ spec.tool.pose
        got = m.poses(q)
        assert list(got) == list(want)
        assert all(got[k].tobytes() == want[k].tobytes() for k in want)
    if which == "slide":
        assert [j.kind for j in m._chain] == ["prismatic", "revolute", "fixed", "prismatic", "prismatic"]
