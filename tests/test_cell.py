"""Cell files: the shipped cells load; every kind of mistake is an error naming file, path and problem."""

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import CELLS, PANEL, TWO_ARM
from services.common.cell import CellError, load_cell, pose_matrix, quat_matrix, shard_links


def test_shipped_cells_load():
    two = load_cell(TWO_ARM)
    assert two.name == "two_arm" and [r.id for r in two.robots] == ["ur5", "ur10"]
    assert two.obstacle("block").size == (0.39, 0.25, 1.5)
    assert all(r.tool is not None and Path(r.tool.mesh).is_file() for r in two.robots)
    assert two.policy.d_min == 0.02 and two.policy.d_max == 0.45 and two.policy.d_bar == 0.3
    panel = load_cell(PANEL)
    assert len(panel.robots[0].joints) == 7
    assert panel.obstacle("panel").size == (0.02, 1.47, 1.87)
    assert panel.obstacle("clamp").dynamic and panel.obstacle("clamp").motion is not None


def test_block_and_panel_placement_match_the_paper():
    two = load_cell(TWO_ARM)
    block = two.obstacle("block")
    half = np.array(block.size[:2]) / 2
    for rid, want in (("ur5", 0.41), ("ur10", 0.64)):
        base = two.robot(rid).base[:2, 3]
        gap = np.maximum(np.abs(base - block.pose[:2, 3]) - half, 0)
        assert math.hypot(*gap) == pytest.approx(want, abs=1e-4)
    panel = load_cell(PANEL).obstacle("panel")
    assert panel.pose[0, 3] - panel.size[0] / 2 == pytest.approx(0.45)


def write(tmp_path, doc, name="cell.yaml") -> Path:
    p = tmp_path / name
    p.write_text(doc if isinstance(doc, str) else yaml.safe_dump(doc))
    return p


def base_doc():
    d = yaml.safe_load(Path(TWO_ARM).read_text())
    for r in d["robots"]:
        r["tool"]["mesh"] = str(CELLS / r["tool"]["mesh"])
    return d


def expect_error(tmp_path, doc, *parts):
    p = write(tmp_path, doc)
    with pytest.raises(CellError) as ei:
        load_cell(p)
    msg = str(ei.value)
    assert str(p) in msg, msg
    for part in parts:
        assert part in msg, msg
    return msg


def test_copy_of_shipped_cell_is_valid(tmp_path):
    assert load_cell(write(tmp_path, base_doc())).name == "two_arm"


def test_unknown_key(tmp_path):
    d = base_doc()
    d["robots"][1]["colour"] = "orange"
    expect_error(tmp_path, d, "robots[1].colour", "unknown key")


def test_wrong_type(tmp_path):
    d = base_doc()
    d["rate_hz"] = "fast"
    expect_error(tmp_path, d, "rate_hz", "expected a number")
    d = base_doc()
    d["obstacles"][0]["size"] = [1, 2]
    expect_error(tmp_path, d, "obstacles[0].size", "expected 3 numbers")


def test_missing_files(tmp_path):
    d = base_doc()
    d["robots"][0]["tool"]["mesh"] = "nowhere/torch.stl"
    expect_error(tmp_path, d, "robots[0].tool.mesh", "file not found")
    d = base_doc()
    d["robots"][1]["urdf"] = "package://example-robot-data/robots/none.urdf"
    expect_error(tmp_path, d, "robots[1].urdf", "file not found")


def test_joint_values_outside_limits(tmp_path):
    d = base_doc()
    d["robots"][0]["program"]["waypoints"][1]["q"][2] = 4.0
    expect_error(tmp_path, d, "robots[0].program.waypoints[1].q", "elbow_joint = 4.0 is outside its limits")
    d = base_doc()
    d["robots"][0]["program"]["waypoints"][0]["q"] = [0, 0, 0]
    expect_error(tmp_path, d, "robots[0].program.waypoints[0].q", "expected 6 numbers, got 3")


def test_missing_required_and_bad_values(tmp_path):
    d = base_doc()
    del d["robots"][0]["id"]
    expect_error(tmp_path, d, "robots[0].id", "missing required key")
    d = base_doc()
    d["robots"][1]["id"] = "ur5"
    expect_error(tmp_path, d, "robots[1].id", "duplicate robot id")
    d = base_doc()
    d["obstacles"][0]["shape"] = "cone"
    expect_error(tmp_path, d, "obstacles[0].shape", "not one of")
    d = base_doc()
    d["policy"] = {"d_min": 0.5, "d_max": 0.45}
    expect_error(tmp_path, d, "policy.d_max", "must be above d_min")
    d = base_doc()
    d["robots"][0]["program"]["waypoints"][2]["t"] = 1.0
    expect_error(tmp_path, d, "robots[0].program.waypoints[2].t", "not after")
    d = base_doc()
    d["obstacles"][0]["motion"] = {"waypoints": [{"xyz": [0, 0, 0], "t": 0}, {"xyz": [1, 0, 0], "t": 1}]}
    expect_error(tmp_path, d, "obstacles[0].motion", "only a dynamic obstacle")
    d = base_doc()
    d["robots"][0]["base"] = {"xyz": [0, 0, float("nan")]}
    expect_error(tmp_path, d, "robots[0].base.xyz[2]", "not a finite number")


def test_policy_kind_and_law_take_the_names_the_decider_and_the_command_line_take(tmp_path):
    """One list of names (protocol.messages): every policy `cellguard run --policy` and the decider accept is a
    cell's policy.kind too, adaptive_paper included (a reproduction run is described, and replayed, by its file);
    "off" is a run mode (`--no-avoidance`), not a cell's policy."""
    from protocol.messages import LAWS, POLICIES

    assert "adaptive_paper" in POLICIES
    for kind in POLICIES:
        for law in LAWS:
            d = base_doc()
            d["policy"].update(kind=kind, law=law)
            cell = load_cell(write(tmp_path, d))
            assert (cell.policy.kind, cell.policy.law) == (kind, law)
    for kind, law, where in (("off", "linear", "policy.kind"), ("adaptive_v2", "linear", "policy.kind"), ("constant", "none", "policy.law")):
        d = base_doc()
        d["policy"].update(kind=kind, law=law)
        expect_error(tmp_path, d, where, "not one of")
    run, dec = _choices("run"), _choices("decider")
    assert run["policy"] == POLICIES and run["law"] == LAWS
    assert dec["policy"] == (*POLICIES, "off") and dec["law"] == LAWS


def _choices(verb: str) -> dict[str, tuple]:
    """A `cellguard VERB` option's dest -> its choices."""
    import argparse

    from services.cli import build_parser

    sub = next(a for a in build_parser(verb)._actions if isinstance(a, argparse._SubParsersAction)).choices[verb]
    return {a.dest: tuple(a.choices) for a in sub._actions if a.choices}


def test_sharding_validation(tmp_path):
    d = base_doc()
    d["sharding"] = {"ur5": [["base_link", "tool"], ["forearm_link"]]}
    expect_error(tmp_path, d, "sharding.ur5", "links not in any shard")
    d["sharding"] = {"ur5": [["base_link"], ["base_link"]]}
    expect_error(tmp_path, d, "sharding.ur5[1][0]", "already in shard 0")
    d["sharding"] = {"ur7": 2}
    expect_error(tmp_path, d, "sharding.ur7", "no robot")


def test_not_yaml_and_not_a_mapping(tmp_path):
    expect_error(tmp_path, "cell: [unclosed\n", "not valid YAML")
    expect_error(tmp_path, "- just\n- a list\n", "<document>", "expected a mapping")
    with pytest.raises(CellError, match="cell file not found"):
        load_cell(tmp_path / "absent.yaml")


def test_default_shards_cover_every_link_once():
    two = load_cell(TWO_ARM)
    links = two.robot("ur5").all_links
    for n in (1, 2, 3):
        got = [ln for k in range(n) for ln in shard_links(two, "ur5", k, n)]
        assert sorted(got) == sorted(links)


def test_pose_helpers():
    T = pose_matrix((1, 2, 3), (0, 0, math.pi / 2))
    assert np.allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0])
    Q = quat_matrix((1, 2, 3), (0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)))
    assert np.allclose(T, Q)
    with pytest.raises(ValueError):
        quat_matrix((0, 0, 0), (0, 0, 0, 0))
