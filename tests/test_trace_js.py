"""A real trace read by @mcap/core in Node (the TypeScript MCAP library Foxglove uses), a reader this project did not write."""

from __future__ import annotations

import fcntl
import json
import shutil
import subprocess
from collections import Counter

import pytest
from mcap.reader import make_reader

from conftest import ROOT
from services.common.foxglove_view import FRAME_TRANSFORMS, SCENE_UPDATE, viz_bodies_topic, viz_topic, viz_transforms_topic
from test_replay_check import trace  # noqa: F401  (the module's real recorded run: `cellguard run --record`)

JS = ROOT / "tests" / "js"
CELL = "two_arm"


def _tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        pytest.fail(f"{name} not found: this test reads traces with Node.js (apt-get install nodejs npm; .ci/run does it)")
    return path


@pytest.fixture(scope="module")
def node():
    """The node binary, with tests/js/node_modules installed from its lock file (npm ci, once; later runs reuse it)."""
    lock = JS / "package-lock.json"
    stamp = JS / "node_modules" / ".package-lock.json"  # npm writes it on install: the tree it holds
    with open(lock, "rb") as held:
        fcntl.flock(held, fcntl.LOCK_EX)  # another pytest in this checkout may be installing the same tree
        if not stamp.is_file() or stamp.stat().st_mtime < lock.stat().st_mtime:
            out = subprocess.run([_tool("npm"), "ci", "--no-audit", "--no-fund"], cwd=JS, capture_output=True, text=True,
                                 timeout=300)
            assert out.returncode == 0, f"npm ci in {JS} failed:\n{out.stdout[-2000:]}\n{out.stderr[-3000:]}"
    return _tool("node")


def read_with_node(node, path) -> dict:
    out = subprocess.run([node, str(JS / "read_trace.mjs"), str(path)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout)


def python_counts(path) -> Counter:
    with open(path, "rb") as f:
        return Counter(ch.topic for _, ch, _ in make_reader(f).iter_messages(log_time_order=False))


def test_mcap_core_reads_every_channel_with_its_schema_and_the_python_readers_counts(node, trace):  # noqa: F811
    got = read_with_node(node, trace)
    assert got["header"]["profile"] == "cellguard"
    channels = got["channels"]
    assert channels, got
    for ch in channels:
        assert ch["schema"] is not None, f"{ch['topic']}: no schema"
        assert ch["schema"]["encoding"] == "jsonschema" and ch["schema"]["bytes"] > 0 and ch["message_encoding"] == "json", ch

    want = python_counts(trace)
    kinds = Counter(ch["metadata"].get("kind") for ch in channels)
    assert {"joints", "distance", "closest", "override", "command", "sim_truth", "alive", "viz"} <= set(kinds), kinds
    assert got["counts"] == dict(want)
    assert got["statistics"] == dict(want)  # the summary's own counts agree with the messages
    assert got["stream"]["counts"] == dict(want) and got["stream"]["footer"] and got["stream"]["done"]
    assert got["stream"]["channels"] == len(channels)
    assert got["log_time_ordered"]
    assert got["metadata"]["cellguard"]["cell"] == CELL
    assert [a["name"] for a in got["attachments"]] == ["two_arm.yaml", "cell-bundle.json"]


def test_the_foxglove_scene_topics_carry_foxgloves_schema_names(node, trace):  # noqa: F811
    got = read_with_node(node, trace)
    schema = {ch["topic"]: ch["schema"]["name"] for ch in got["channels"]}
    assert schema[viz_bodies_topic(CELL)] == SCENE_UPDATE == "foxglove.SceneUpdate"
    assert schema[viz_topic(CELL)] == SCENE_UPDATE
    assert schema[viz_transforms_topic(CELL)] == FRAME_TRANSFORMS == "foxglove.FrameTransforms"
    # the joints: one topic for the cell, a CellJoints a cycle (its robots' JointStates inside), no topic per robot
    assert schema["cellguard/two_arm/joints"] == "CellJoints" and not [t for t in schema if t.endswith("/joints") and "/robot/" in t]
    assert got["counts"]["cellguard/two_arm/joints"] > 100
    assert {t for t in schema if "/viz/" in t} == {viz_bodies_topic(CELL), viz_topic(CELL), viz_transforms_topic(CELL)}
    assert got["counts"][viz_bodies_topic(CELL)] == 1
    assert got["counts"][viz_transforms_topic(CELL)] > 100 and got["counts"][viz_topic(CELL)] > 100

    # what the 3D panel takes from them: entities in the bodies' frames, transforms of those frames into "cell"
    first = got["first_viz"]
    bodies = first[viz_bodies_topic(CELL)]["entities"]
    frames = {e["frame_id"] for e in bodies}
    assert {"ur5/wrist_3_link", "ur10/tool", "obstacle/block"} <= frames
    assert all(e["triangles"] and e["frame_locked"] for e in bodies)
    tfs = first[viz_transforms_topic(CELL)]["transforms"]
    assert {t["parent_frame_id"] for t in tfs} == {"cell"} and {t["child_frame_id"] for t in tfs} == frames
    (segment,) = first[viz_topic(CELL)]["entities"]
    assert segment["frame_id"] == "cell" and len(segment["lines"][0]["points"]) == 2
