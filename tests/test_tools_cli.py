"""`cellguard check` and `cellguard distance`: output shapes and errors, through the real command."""

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import PANEL, TWO_ARM, cellguard
from services.common.cell import load_cell
from services.common.engine import Scene


def test_check_json_shape():
    out = cellguard("check", TWO_ARM, "--json")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d["cell"] == "two_arm"
    r = d["robots"][0]
    assert set(r) == {"id", "urdf", "base", "geometry", "joints", "limits", "links", "tool", "self_collision"}
    assert r["self_collision"]["check"] is True and ["wrist_1_link", "wrist_3_link"] in r["self_collision"]["allowed"]
    assert r["urdf"].startswith("/") and r["urdf"].endswith("ur5_robot.urdf")
    assert np.array(r["base"]).shape == (4, 4) and r["geometry"] == "collision"
    assert len(r["joints"]) == 6 and len(r["limits"]) == 6 and all(len(x) == 2 for x in r["limits"])
    assert set(r["tool"]) == {"mesh", "link", "pose"} and r["tool"]["mesh"].startswith("/")
    assert np.array(r["tool"]["pose"]).shape == (4, 4)
    o = d["obstacles"][0]
    assert set(o) == {"id", "shape", "size", "mesh", "pose", "dynamic"}
    assert o["shape"] == "box" and o["size"] == [0.39, 0.25, 1.5] and o["mesh"] is None and o["dynamic"] is False


def test_check_plain_and_bad_cell(tmp_path):
    out = cellguard("check", PANEL)
    assert out.returncode == 0 and "valid" in out.stdout
    bad = tmp_path / "bad.yaml"
    bad.write_text("cell: x\nrobots: 3\n")
    out = cellguard("check", str(bad))
    assert out.returncode == 2
    assert str(bad) in out.stderr and "robots" in out.stderr


def test_check_warns_of_contact_at_the_first_waypoint_and_names_the_pair(tmp_path):
    text = (Path(TWO_ARM).read_text().replace("meshes/", str(Path(TWO_ARM).parent / "meshes") + "/")
            .replace("pose: {xyz: [0.30205, 0.52078, 0.75]}", "pose: {xyz: [0.0, 0.0, 0.75]}"))  # the block on the UR5
    cell = tmp_path / "touching.yaml"
    cell.write_text(text)
    out = cellguard("check", str(cell))
    assert out.returncode == 0 and "valid" in out.stdout
    assert "warning:" in out.stderr and "touches obstacle:block at the program's first waypoint" in out.stderr
    assert "ur5:" in out.stderr
    out = cellguard("check", TWO_ARM)
    assert out.returncode == 0 and "warning" not in out.stderr, out.stderr


@pytest.mark.parametrize("edit, where, why", [
    (("link: wrist_3_link", "link: no_such_link"), "robots[0].tool.link", "no link 'no_such_link'"),
    (("pose: {xyz: [0.0, 0.0823, 0.0], rpy: [-1.5707963267948966, 0.0, 0.0]}", "pose: {xyz: [0, 0, 0], quat: [0, 0, 0, 2]}"),
     "robots[0].tool.pose.quat", "rigid transform"),
    (("allowed: [[wrist_1_link, wrist_3_link]", "allowed: [[wrist_1_link, elbow]"), "robots[0].self_collision.allowed[0][1]",
     "no geometry link 'elbow'"),
])
def test_bad_tool_and_self_collision_entries_name_the_key(tmp_path, edit, where, why):
    text = Path(TWO_ARM).read_text().replace("meshes/", str(Path(TWO_ARM).parent / "meshes") + "/")
    assert edit[0] in text
    bad = tmp_path / "bad.yaml"
    bad.write_text(text.replace(edit[0], edit[1], 1))
    out = cellguard("check", str(bad))
    assert out.returncode == 2, out.stderr
    assert where in out.stderr and why in out.stderr, out.stderr


def test_distance_json_shape_and_values():
    q5 = "0,-1.57,1.57,-1.57,-1.57,0"
    q10 = "3.14,-1.57,1.57,-1.57,-1.57,0"
    out = cellguard("distance", TWO_ARM, "--joints", f"ur5={q5};ur10={q10}", "--json")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert set(d) == {"robots"} and set(d["robots"]) == {"ur5", "ur10"}
    r = d["robots"]["ur5"]
    assert set(r) == {"distance", "link", "other", "point", "other_point", "links", "self"}
    assert len(r["point"]) == 3 and len(r["other_point"]) == 3
    assert all(set(v) == {"distance", "other"} for v in r["links"].values())
    assert r["distance"] == min(v["distance"] for v in r["links"].values())
    # the command's answer is the exhaustive answer
    scene = Scene(load_cell(TWO_ARM))
    scene.set_robot("ur5", [float(x) for x in q5.split(",")])
    scene.set_robot("ur10", [float(x) for x in q10.split(",")])
    ref = scene.exhaustive("ur5")
    assert abs(r["distance"] - ref.distance) <= 1e-9
    for ln, v in r["links"].items():
        assert abs(v["distance"] - ref.links[ln].distance) <= 1e-9


def test_distance_obstacle_pose_flag():
    q = "-0.771,-1.904,0.264,0.922,0.887,1.798,-0.046"
    far = json.loads(cellguard("distance", PANEL, "--joints", f"xarm7={q}", "--json").stdout)
    near = json.loads(cellguard("distance", PANEL, "--joints", f"xarm7={q}", "--obstacle", "clamp=0.37,0.25,0.47,0,0,0,1", "--json").stdout)
    assert near["robots"]["xarm7"]["distance"] < far["robots"]["xarm7"]["distance"]
    assert near["robots"]["xarm7"]["other"] == "obstacle:clamp"


@pytest.mark.parametrize(
    "joints, message",
    [
        ("ur5=0,0,0,0,0", "expected 6 numbers, got 5"),
        ("ur5=0,0,0,0,0,zero", "value 6 'zero' is not a number"),
        ("ur5=0,0,9,0,0,0", "outside its limits"),
        ("ur5=0,0,nan,0,0,0", "not a finite number"),
        ("ur7=0,0,0,0,0,0", "no robot 'ur7'"),
        ("ur5 0,0,0,0,0,0", "is not ROBOT=q1,q2"),
    ],
)
def test_distance_bad_joints(joints, message):
    out = cellguard("distance", TWO_ARM, "--joints", joints, "--json")
    assert out.returncode == 2
    assert message in out.stderr and out.stdout == ""


def test_distance_bad_obstacle_flag():
    out = cellguard("distance", PANEL, "--obstacle", "clamp=1,2", "--json")
    assert out.returncode == 2 and "expected 3" in out.stderr
    out = cellguard("distance", PANEL, "--obstacle", "nope=1,2,3", "--json")
    assert out.returncode == 2 and "no obstacle 'nope'" in out.stderr


def test_safety_cost_counts_held_and_slowed_controller_time_while_the_program_runs():
    from services.launcher.core import SafetyCost

    c = SafetyCost()
    ms = 1_000_000
    for t, state, ov in [(0, "HOLD", 0.0), (10, "RUN", 1.0), (20, "RUN", 0.5), (30, "STOPPING", 0.2), (40, "HOLD", 0.0),
                         (60, "RUN", 0.1), (70, "RUN", 1.0), (80, "DONE", 1.0), (90, "DONE", 1.0), (85, "RUN", 0.0)]:
        c.add(t * ms, state, ov)
    assert c.program_s == pytest.approx(0.070)
    assert c.held_ns == 30 * ms  # STOPPING 30-40, HOLD 40-60; nothing before it ran or after DONE
    assert c.slowed_ns == 20 * ms  # 20-30 at 50 %, 60-70 at 10 %
