"""Recorder: the trace writer (channels, schemas, raw samples, provenance), reading cut files, and a real run recorded live."""

from __future__ import annotations

import hashlib
import io
import json
import os
import time
from collections import defaultdict

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

import factories
from conftest import TWO_ARM
from protocol import keys
from protocol.messages import (
    CellJoints,
    Closest,
    ControllerCommand,
    DistanceReport,
    JointState,
    LinkDistance,
    ObstaclePose,
    Override,
    SimTruth,
    TruthTick,
    decode,
    encode,
)
from services.common.bodies import body_poses
from services.common.cell import load_cell, quat_matrix
from services.common.foxglove_view import body_frame, viz_bodies_topic, viz_transforms_topic
from services.common.trace import META_CELL, META_FILES, TraceError, read_info, read_messages
from services.recorder.core import TraceWriter
from services.recorder.provenance import make_provenance

CELL = "two_arm"
T0 = 1_700_000_000_000_000_000
MS = 1_000_000


# --- message builders (also used by test_replay and test_monitor) --------------------------------------


def joint(robot: str, cycle: int, t: int) -> JointState:
    return JointState(cell=CELL, robot=robot, cycle=cycle, stamp_ns=t, received_ns=t + 100_000,
                      positions=(0.001 * cycle,) * 6, velocities=(0.25,) * 6, override=1.0, state="RUN")


def cell_joints(cycle: int, t: int, *states: JointState, robots=("ur5", "ur10")) -> CellJoints:
    """The gateway's message of a cycle: ``joint`` of each of ``robots`` (both of two_arm by default), or ``states`` as given."""
    return CellJoints(cell=CELL, cycle=cycle, robots=states or tuple(joint(r, cycle, t) for r in robots))


def closest(robot: str, cycle: int, t: int, d: float = 0.321) -> Closest:
    return factories.closest(d, 0.1, robot=robot, cycle=cycle, stamp_ns=t, link="wrist_3_link", other="ur10:tool",
                             point=(0.0, 0.1, 0.2), other_point=(0.0, 0.1, 0.5), point_velocity=(0.0, 0.0, 0.1))


def override(robot: str, cycle: int, t: int, value: float = 0.5) -> Override:
    return factories.override(robot, cycle, value, value == 0.0, stamp_ns=t, distance=0.321, approaching=True, reason="warning")


def distance(robot: str, shard: str, cycle: int, t: int) -> DistanceReport:
    return DistanceReport(cell=CELL, robot=robot, shard=shard, cycle=cycle, stamp_ns=t, distance=0.321, link="wrist_3_link",
                          other="ur10:tool", point=(0.0, 0.1, 0.2), other_point=(0.0, 0.1, 0.5),
                          point_velocity=(0.0, 0.2, 0.0), other_velocity=(0.0, -0.1, 0.0),
                          links={"wrist_3_link": LinkDistance(0.321, "ur10:tool")}, compute_ns=800_000)


def command(robot: str, cycle: int, t: int) -> ControllerCommand:
    return ControllerCommand(cell=CELL, robot=robot, cycle=cycle, stamp_ns=t, override_cycle=cycle, value=0.5, hold=False,
                             reason="override", acked=True, rtt_ns=300_000, latency_ns=2_000_000)


def truth(tick: int, t: int) -> SimTruth:
    return SimTruth(cell=CELL, ticks=(TruthTick(tick=tick, stamp_ns=t, robots={"ur5": (0.0,) * 6, "ur10": (0.0,) * 6}),))


def obstacle(t: int) -> ObstaclePose:
    return ObstaclePose(cell=CELL, obstacle="clamp", stamp_ns=t, position=(0.3, 0.0, 0.4))


def run_messages(seconds: float = 0.6, t0: int = T0):
    """(key, payload, log_ns) of a plausible run: both robots' joints at 250 Hz and what follows each cycle, truth at 500 Hz."""
    out = []
    n = int(seconds * 250)
    for c in range(n):
        t = t0 + c * 4 * MS
        out.append((keys.sim_truth(CELL), encode(truth(2 * c, t)), t))
        out.append((keys.joints(CELL), encode(cell_joints(c, t)), t + 100_000))
        for r in ("ur5", "ur10"):
            out.append((keys.distance(CELL, r, "0"), encode(distance(r, "0", c, t)), t + 1 * MS))
            out.append((keys.closest(CELL, r), encode(closest(r, c, t)), t + 1 * MS + 200_000))
            out.append((keys.override(CELL, r), encode(override(r, c, t)), t + 1 * MS + 400_000))
            out.append((keys.command(CELL, r), encode(command(r, c, t)), t + 2 * MS))
        out.append((keys.sim_truth(CELL), encode(truth(2 * c + 1, t + 2 * MS)), t + 2 * MS + 50_000))
        if c % 25 == 0:
            out.append((keys.obstacle_pose(CELL, "clamp"), encode(obstacle(t)), t + 2 * MS + 60_000))
    return out


def write_trace(path, messages, *, alive=("gateway",), extra=(), flush_every: int = 0, cell=None) -> TraceWriter:
    """A trace written by the recorder's own writer; ``extra`` samples (key, payload, log_ns) go last."""
    with open(path, "wb") as f:
        tw = TraceWriter(f)
        if cell is not None:
            tw.add_provenance(make_provenance(cell, ["cellguard", "record", "test"], "testhost", T0), T0)
        for svc in alive:
            tw.write_liveliness(keys.alive(CELL, svc, "h-1"), True, T0)
        for i, (k, p, t) in enumerate(list(messages) + list(extra)):
            tw.write(k, p, t)
            if flush_every and i % flush_every == flush_every - 1:
                tw.flush(t)
        tw.finish(T0 + 10**10)
    return tw


@pytest.fixture(scope="module")
def cell(two_arm):
    return two_arm


# --- writer and reader ----------------------------------------------------------------------


def test_trace_round_trips_through_the_standard_reader(tmp_path, cell):
    msgs = run_messages(0.2)
    bad_json = (keys.joints(CELL), b"{not json", T0 + 10**9)
    bad_schema = (keys.override(CELL, "ur5"), json.dumps({"cell": CELL, "value": 7}).encode(), T0 + 10**9 + 1)
    foreign = ("cellguard/two_arm/lab/notes", b"hello", T0 + 10**9 + 2)
    good_after_bad = (keys.joints(CELL), encode(cell_joints(10**6, T0)), T0 + 10**9 + 3)
    path = tmp_path / "t.mcap"
    tw = write_trace(path, msgs, extra=(bad_json, bad_schema, foreign, good_after_bad), cell=cell)
    assert tw.raw == {"undecodable": 2, "unknown": 1}

    with open(path, "rb") as f:
        r = make_reader(f)
        got = list(r.iter_messages(log_time_order=False))
        summary = r.get_summary()
        metadata = {m.name: m.metadata for m in r.iter_metadata()}
        attachments = list(r.iter_attachments())
    got = [(ch, m, s) for s, ch, m in got if ch.metadata.get("kind") != "alive"]
    assert [(ch.topic, m.data, m.log_time) for ch, m, _ in got] == [
        (k, p, t) for k, p, t in msgs + [bad_json, bad_schema, foreign, good_after_bad]
    ]
    good_after_bad_channel = got[-1][0]
    got = got[:-1]
    assert good_after_bad_channel.schema_id != 0  # one bad sample does not send its key's later ones to the raw channel

    # typed channels: one per key, schema named after the message type, JSON schema with an object root
    for ch, m, schema in got[: len(msgs)]:
        assert ch.message_encoding == "json" and schema.encoding == "jsonschema"
        d = json.loads(m.data)
        stamp = d["robots"][0]["stamp_ns"] if ch.metadata["kind"] == "joints" else (d["ticks"][-1] if "ticks" in d else d)["stamp_ns"]
        assert m.publish_time == stamp  # CellJoints: the robots' controller time; SimTruth: its newest tick
        body = json.loads(schema.data)
        assert body["type"] == "object" and body["title"] == schema.name
    names = {s.name for s in summary.schemas.values()}
    assert {"CellJoints", "SimTruth", "DistanceReport", "Closest", "Override", "ControllerCommand", "ObstaclePose"} <= names
    typed = [c for c in summary.channels.values() if c.schema_id]
    assert len({c.topic for c in typed}) == len(typed)
    # raw samples: recorded byte for byte on a schemaless channel of the same topic, publish time = receive time
    for ch, m, schema in got[len(msgs):]:
        assert schema is None and ch.schema_id == 0 and ch.metadata["cellguard"] == "raw"
        assert m.publish_time == m.log_time

    assert metadata[META_CELL]["cell"] == "two_arm"
    assert metadata[META_CELL]["version"]
    assert metadata[META_CELL]["command"] == "cellguard record test"
    files = metadata[META_FILES]
    urdfs = [r.urdf for r in cell.robots]
    tools = [r.tool.mesh for r in cell.robots]
    for p in urdfs + tools:
        assert files[p] == hashlib.sha256(open(p, "rb").read()).hexdigest()
    assert any(p.endswith((".stl", ".dae", ".obj")) and "ur_description" in p for p in files), files
    assert [a.name for a in attachments] == ["two_arm.yaml", "cell-bundle.json"]
    assert attachments[0].data.decode() == open(TWO_ARM).read()
    from services.common.cellshare import unbundle

    assert unbundle(attachments[1].data).source == open(TWO_ARM).read()  # the trace carries its cell and tool meshes

    info = read_info(path)
    assert info.complete and info.cell_name == "two_arm" and info.cell_text == open(TWO_ARM).read()
    assert info.message_count == len(got) + 2  # + the liveliness record and good_after_bad
    assert [(ch.topic, m.data) for _, ch, m in read_messages(path) if ch.metadata.get("kind") != "alive"][:-1] == [
        (ch.topic, m.data) for ch, m, _ in got
    ]


def test_schemas_validate_what_is_recorded_and_the_3d_view(tmp_path, cell):
    path = tmp_path / "v.mcap"
    with open(path, "wb") as f:
        tw = TraceWriter(f, viz=(0.02, 0.45), bodies=cell)
        tw.add_bodies(T0)
        for k, p, t in run_messages(0.1):
            tw.write(k, p, t)
        tw.write(keys.closest(CELL, "ur10"), encode(closest("ur10", 99, T0, d=0.01)), T0 + 10**9)
        tw.finish(T0 + 10**9)
    rows = list(read_messages(path))
    for schema, ch, m in rows:
        jsonschema.Draft202012Validator(json.loads(schema.data)).validate(json.loads(m.data))
    assert {ch.topic for _, ch, _ in rows} >= {viz_bodies_topic(CELL), viz_transforms_topic(CELL)}
    assert [ch.topic for _, ch, _ in rows].count(viz_bodies_topic(CELL)) == 1
    viz = [(ch, m) for _, ch, m in rows if ch.topic == "cellguard/two_arm/viz/closest"]
    closests = [m for _, ch, m in rows if ch.metadata.get("kind") == "closest"]
    assert len(viz) == len(closests) > 0
    assert {ch.metadata["kind"] for ch, _ in viz} == {"viz"}
    assert rows[[i for i, (_, ch, _) in enumerate(rows) if ch.metadata.get("kind") == "viz"][0]][0].name == "foxglove.SceneUpdate"
    last = json.loads(viz[-1][1].data)["entities"][0]
    assert last["id"] == "closest/ur10" and last["frame_id"] == "cell"
    assert [(p["x"], p["y"], p["z"]) for p in last["lines"][0]["points"]] == [(0.0, 0.1, 0.2), (0.0, 0.1, 0.5)]
    assert last["lines"][0]["color"]["r"] > 0.8 and last["lines"][0]["color"]["g"] < 0.2  # 1 cm: red
    assert "10 mm" in last["texts"][0]["text"]


def test_the_3d_view_at_its_own_rate_records_every_message(tmp_path, cell):
    """With a view period of 20 ms over 250 Hz cycles: every message recorded, each robot's closest scene and the
    bodies' frames once per 20 ms of their stamps (every fifth cycle), none missing, and a timeline that starts over
    (a stamp before the last drawn) is drawn at once."""
    path = tmp_path / "r.mcap"
    period = 20 * MS
    msgs = run_messages(0.6)
    with open(path, "wb") as f:
        tw = TraceWriter(f, viz=(0.02, 0.45), bodies=cell, viz_period_ns=period)
        for k, p, t in msgs:
            tw.write(k, p, t)
        again = T0 - 10**9  # an earlier timeline (a replay from the start): drawn at once
        tw.write(keys.joints(CELL), encode(cell_joints(10_000, again)), again)
        tw.write(keys.closest(CELL, "ur5"), encode(closest("ur5", 10_000, again)), again)
        tw.finish(T0 + 10**9)
    rows = list(read_messages(path))
    assert sum(1 for _, ch, _ in rows if ch.metadata.get("kind") not in ("viz",)) == len(msgs) + 2
    n = int(0.6 * 250)
    for robot in ("ur5", "ur10"):
        stamps = [json.loads(m.data)["entities"][0]["timestamp"] for _, ch, m in rows
                  if ch.topic == "cellguard/two_arm/viz/closest" and json.loads(m.data)["entities"][0]["id"] == f"closest/{robot}"]
        ns = [s["sec"] * 10**9 + s["nsec"] for s in stamps]
        want = [T0 + c * 4 * MS for c in range(0, n, 5)] + ([again] if robot == "ur5" else [])
        assert ns == want, (robot, ns[:8])
    frames = [json.loads(m.data)["transforms"][0]["timestamp"] for _, ch, m in rows if ch.topic == viz_transforms_topic(CELL)]
    assert len(frames) == len(range(0, n, 5)) + 1


# --- the cell's bodies for Foxglove: meshes once, frames every joint cycle -----------------------


def _pose(tf) -> np.ndarray:
    """A published foxglove.FrameTransform as the 4x4 child2parent."""
    t, r = tf["translation"], tf["rotation"]
    return quat_matrix((t["x"], t["y"], t["z"]), (r["x"], r["y"], r["z"], r["w"]))


def _read_bodies(path, cell):
    """(SceneUpdate messages on the bodies topic, [(FrameTransforms message, its JSON)], {(robot, cycle): JointState}) by mcap's own reader."""
    scenes, frames, joints = [], [], {}
    with open(path, "rb") as f:
        for schema, ch, m in make_reader(f).iter_messages(log_time_order=False):
            if ch.topic == viz_bodies_topic(cell.name):
                assert schema.name == "foxglove.SceneUpdate" and ch.metadata["kind"] == "viz"
                scenes.append(json.loads(m.data))
            elif ch.topic == viz_transforms_topic(cell.name):
                assert schema.name == "foxglove.FrameTransforms" and ch.metadata["kind"] == "viz" and ch.message_encoding == "json"
                frames.append((m, json.loads(m.data)))
            elif ch.metadata.get("kind") == "joints" and ch.schema_id:
                for js in decode(m.data, CellJoints).robots:
                    joints[(js.robot, js.cycle)] = js
    return scenes, frames, joints


def _check_frames(cell, models, frames, joints, tol=1e-9):
    """Every FrameTransforms is body_poses of its cycle's joints; returns the cycles seen."""
    cycles = []
    for m, d in frames:
        tfs = {t["child_frame_id"]: t for t in d["transforms"]}
        assert {t["parent_frame_id"] for t in d["transforms"]} == {"cell"}
        stamps = {t["child_frame_id"].partition("/")[0]: t["timestamp"]["sec"] * 10**9 + t["timestamp"]["nsec"] for t in d["transforms"]}
        # the cycle: the one whose joints carry these stamps
        cycle = next(c for (r, c), js in joints.items() if r == cell.robots[0].id and js.stamp_ns == stamps[r])
        q = {r.id: joints[(r.id, cycle)].positions for r in cell.robots}
        for r in cell.robots:
            assert stamps[r.id] == joints[(r.id, cycle)].stamp_ns
        want = body_poses(cell, models, q)
        assert set(tfs) == {body_frame(n) for n in want}
        for name, T in want.items():
            assert np.abs(_pose(tfs[body_frame(name)]) - T).max() <= tol, name
        assert m.publish_time == max(joints[(r.id, cycle)].stamp_ns for r in cell.robots)
        cycles.append(cycle)
    return cycles


def test_a_cell_joints_whose_robots_disagree_with_it_is_recorded_raw_and_never_drawn(tmp_path, cell):
    good = json.loads(encode(cell_joints(3, T0 + 12 * MS)))
    spoilt = {"cycle": dict(good, robots=[good["robots"][0], dict(good["robots"][1], cycle=4)]),
              "cell": dict(good, robots=[dict(good["robots"][0], cell="elsewhere"), good["robots"][1]]),
              "schema_version": dict(good, robots=[good["robots"][0], dict(good["robots"][1], schema_version=3)]),
              "twice": dict(good, robots=[good["robots"][0], good["robots"][0]])}
    jk = keys.joints(CELL)
    path = tmp_path / "s.mcap"
    with open(path, "wb") as f:
        tw = TraceWriter(f, bodies=cell)
        problems = [tw.write(jk, json.dumps(d).encode(), T0 + i) for i, d in enumerate(spoilt.values())]
        assert tw.write(jk, encode(cell_joints(5, T0 + 20 * MS)), T0 + 10) is None
        tw.finish(T0 + 20)
    assert [p is not None and p.startswith(f"{jk}: CellJoints: ") for p in problems] == [True] * 4, problems
    assert "robots[1] (ur10): cycle 4" in problems[0] and "robots[1]: robot 'ur5' named twice" in problems[3]
    assert tw.raw == {"undecodable": 4}
    scenes, frames, joints = _read_bodies(path, cell)
    assert len(frames) == 1 and set(joints) == {("ur5", 5), ("ur10", 5)}  # the spoilt cycles made no view
    with open(path, "rb") as f:
        chans = {(ch.topic, ch.metadata.get("cellguard")) for _, ch, _ in make_reader(f).iter_messages() if ch.metadata.get("kind") == "joints"}
    assert chans == {(jk, "raw"), (jk, None)}


def test_bodies_once_and_their_frames_every_cycle_read_back_by_mcap(tmp_path, cell):
    from services.common.bodies import body_meshes, models_of

    models = models_of(cell)
    meshes = body_meshes(cell, models)
    msgs = run_messages(0.2)
    n = 50
    wrong_count = JointState(cell=CELL, robot="ur5", cycle=n, stamp_ns=T0 + n * 4 * MS, received_ns=T0, positions=(0.1,) * 5,
                             velocities=(0.0,) * 6, override=1.0, state="RUN")
    jk, t = keys.joints(CELL), T0 + 10**9
    late = [
        # cycle 50: 5 values for ur5's 6 joints (a valid CellJoints all the same)
        (jk, encode(cell_joints(n, 0, wrong_count, joint("ur10", n, T0 + n * 4 * MS))), t),
        (jk, b"{not json", t + 2),
        (jk, encode(cell_joints(n + 1, T0 + (n + 1) * 4 * MS)), t + 3),
    ]
    path = tmp_path / "b.mcap"
    with open(path, "wb") as f:
        tw = TraceWriter(f, viz=(0.02, 0.45), bodies=cell)  # add_bodies not called: the first whole cycle writes them first
        for k, p, t in msgs + late:
            tw.write(k, p, t)
        tw.finish(T0 + 2 * 10**9)
    assert tw.bodies.skipped == 1 and tw.raw == {"undecodable": 1}  # 5 joint values: no view of that cycle, recorded all the same

    scenes, frames, joints = _read_bodies(path, cell)
    # the meshes once, before any frame, one entity per body in its own frame, every triangle of its mesh
    assert len(scenes) == 1
    ents = {e["frame_id"]: e for e in scenes[0]["entities"]}
    assert list(ents) == [body_frame(b) for b in meshes] and "ur10/tool" in ents and "obstacle/block" in ents
    for name, mesh in meshes.items():
        e = ents[body_frame(name)]
        assert e["frame_locked"] is True and e["lifetime"] == {"sec": 0, "nsec": 0} and e["id"] == f"body/{body_frame(name)}"
        (tri,) = e["triangles"]
        assert len(tri["indices"]) == 3 * len(mesh.faces) and tri["indices"] == mesh.faces.reshape(-1).tolist()
        pts = np.array([(p["x"], p["y"], p["z"]) for p in tri["points"]])
        assert pts.shape == mesh.vertices.shape and np.abs(pts - mesh.vertices).max() <= 1e-6
    assert ents["ur10/tool"]["triangles"][0]["color"] != ents["ur10/wrist_3_link"]["triangles"][0]["color"]

    # a FrameTransforms per whole cycle: 0..49 and 51 (cycle 50's ur5 joints are malformed)
    cycles = _check_frames(cell, models, frames, joints)
    assert cycles == list(range(n)) + [n + 1]

    # the torch, independently of body_poses: the published ur10/tool frame applied to the tool mesh puts it
    # where the flange pose times the tool pose does
    spec = cell.robot("ur10")
    torch = meshes["ur10:tool"].vertices
    ents_pts = np.array([(p["x"], p["y"], p["z"]) for p in ents["ur10/tool"]["triangles"][0]["points"]])
    for m, d in frames[::10]:
        tf = next(t for t in d["transforms"] if t["child_frame_id"] == "ur10/tool")
        stamp = tf["timestamp"]["sec"] * 10**9 + tf["timestamp"]["nsec"]
        js = next(j for (r, _), j in joints.items() if r == "ur10" and j.stamp_ns == stamp)
        T = _pose(tf)
        ref = models["ur10"].fk(js.positions)[spec.tool.link] @ spec.tool.pose
        assert np.abs((torch @ T[:3, :3].T + T[:3, 3]) - (torch @ ref[:3, :3].T + ref[:3, 3])).max() <= 1e-9
        assert np.abs((ents_pts @ T[:3, :3].T + T[:3, 3]) - (torch @ ref[:3, :3].T + ref[:3, 3])).max() <= 1e-6
        # and it sticks out of the flange along the flange's axis (+y of wrist_3_link for the UR)
        flange = models["ur10"].fk(js.positions)["wrist_3_link"]
        out = (torch @ T[:3, :3].T + T[:3, 3] - flange[:3, 3]) @ flange[:3, 1]
        assert out.min() > 0.09 and out.max() > 0.3


def test_a_dynamic_obstacle_frame_follows_its_pose_messages(tmp_path):
    from services.common.bodies import models_of
    from services.common.cell import load_cell as load
    from conftest import PANEL

    panel = load(PANEL)
    q0 = panel.robots[0].program.waypoints[0].q
    clamp = next(o for o in panel.obstacles if o.id == "clamp")

    def js(c):
        return encode(CellJoints(cell="panel", cycle=c, robots=(
            JointState(cell="panel", robot="xarm7", cycle=c, stamp_ns=T0 + c * MS, received_ns=T0, positions=tuple(q0),
                       velocities=(0.0,) * 7, override=1.0, state="RUN"),)))

    def pose(position, orientation=(0.0, 0.0, 0.0, 1.0), obstacle="clamp"):
        return encode(ObstaclePose(cell="panel", obstacle=obstacle, stamp_ns=T0, position=position, orientation=orientation))

    jk, ck = keys.joints("panel"), keys.obstacle_pose("panel", "clamp")
    seq = [
        (jk, js(0), T0),
        (ck, pose((0.37, 0.0, 0.47), (0.0, 0.0, 0.6, 0.8)), T0 + 1),
        (jk, js(1), T0 + 2),
        (ck, pose((0.1, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0)), T0 + 3),  # no rotation: skipped
        (keys.obstacle_pose("panel", "panel"), pose((9.0, 9.0, 9.0), obstacle="panel"), T0 + 4),  # a static obstacle
        (jk, js(2), T0 + 5),
    ]
    path = tmp_path / "p.mcap"
    with open(path, "wb") as f:
        tw = TraceWriter(f, bodies=panel)
        tw.add_bodies(T0)
        for k, p, t in seq:
            tw.write(k, p, t)
        tw.finish(T0 + 10)
    scenes, frames, joints = _read_bodies(path, panel)
    assert len(scenes) == 1 and len(frames) == 3
    clamp_at = [_pose(next(t for t in d["transforms"] if t["child_frame_id"] == "obstacle/clamp")) for _, d in frames]
    panel_at = [_pose(next(t for t in d["transforms"] if t["child_frame_id"] == "obstacle/panel")) for _, d in frames]
    moved = quat_matrix((0.37, 0.0, 0.47), (0.0, 0.0, 0.6, 0.8))
    assert np.abs(clamp_at[0] - clamp.pose).max() <= 1e-9  # no pose yet: where the cell puts it
    assert np.abs(clamp_at[1] - moved).max() <= 1e-9 and np.abs(clamp_at[2] - moved).max() <= 1e-9  # a zero quaternion is no pose
    assert all(np.abs(T - panel.obstacle("panel").pose).max() <= 1e-9 for T in panel_at)  # static: poses on its key are not its
    assert tw.bodies.skipped == 1
    tool = body_poses(panel, models_of(panel), {"xarm7": q0})["xarm7:tool"]
    assert all(np.abs(_pose(next(t for t in d["transforms"] if t["child_frame_id"] == "xarm7/tool")) - tool).max() <= 1e-9 for _, d in frames)


def test_a_cut_file_reads_up_to_its_last_complete_chunk(tmp_path):
    msgs = run_messages(0.4)
    path = tmp_path / "whole.mcap"
    flushed_at: list[tuple[int, int]] = []  # (file size after a flush, messages written by then)

    with open(path, "wb") as f:
        tw = TraceWriter(f)
        for i, (k, p, t) in enumerate(msgs):
            tw.write(k, p, t)
            if i % 40 == 39:
                tw.flush(t)
                flushed_at.append((f.tell(), i + 1))
        tw.finish(T0)
    data = path.read_bytes()
    expected = [(k, p) for k, p, _ in msgs]

    cuts = sorted(set(range(0, len(data), max(1, len(data) // 150))) | {len(data) - 1, flushed_at[3][0], flushed_at[3][0] + 1})
    standard_failed = 0
    for cut in cuts:
        part = data[:cut]
        if cut < 8:
            with pytest.raises(TraceError):
                list(read_messages(io.BytesIO(part)))
            continue
        got = [(ch.topic, m.data) for _, ch, m in read_messages(io.BytesIO(part))]
        assert got == expected[: len(got)], f"cut at {cut}: not a prefix"
        safe = max((n for size, n in flushed_at if size <= cut), default=0)
        assert len(got) >= safe, f"cut at {cut}: {len(got)} messages, {safe} were flushed before it"
        assert not read_info(io.BytesIO(part)).complete
        try:
            sum(1 for _ in make_reader(io.BytesIO(part)).iter_messages())
        except Exception:
            standard_failed += 1
    # Why read_messages exists: the standard reader looks for the footer first.
    assert standard_failed > 0


def test_flushes_only_when_the_oldest_sample_is_due(tmp_path):
    with open(tmp_path / "f.mcap", "wb") as f:
        tw = TraceWriter(f, flush_interval_ns=250 * MS)
        assert not tw.tick(0)
        tw.write(keys.joints(CELL), encode(cell_joints(1, T0)), T0)
        size = f.tell()
        assert not tw.tick(100 * MS)
        assert f.tell() == size  # the chunk is still in memory
        assert tw.tick(260 * MS)
        assert f.tell() > size
        assert not tw.tick(600 * MS)  # nothing new
        tw.finish(600 * MS)


def test_not_an_mcap_file_is_a_clear_error(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello world, not mcap")
    with pytest.raises(TraceError, match="not an MCAP file"):
        list(read_messages(p))
    with pytest.raises(TraceError, match="cannot open"):
        read_info(tmp_path / "missing.mcap")


# --- the process --------------------------------------------------------------------------------


def _cycles_by_topic(rows):
    seqs: dict[str, list[int]] = defaultdict(list)
    times: dict[str, list[int]] = defaultdict(list)
    payloads: dict[str, dict[int, bytes]] = defaultdict(dict)
    for _, ch, m in rows:
        kind = ch.metadata.get("kind")
        if kind in ("joints", "sim_truth"):
            d = json.loads(m.data)
            for n in [d["cycle"]] if kind == "joints" else [t["tick"] for t in d["ticks"]]:
                seqs[ch.topic].append(n)
                times[ch.topic].append(m.log_time)
                payloads[ch.topic][n] = m.data
    return seqs, times, payloads


SETTLE_NS = 1_000_000_000


def _missing(seq, times, settle_ns=SETTLE_NS) -> set[int]:
    """Cycles absent from a topic once a recorder has had it for settle_ns (up to the last one it got).

    While a peer joins, Zenoh may move a route (router path to direct link) and drop a few samples
    under heavy load; that happens before the recorder, so the first second is not judged.
    """
    kept = [n for n, t in zip(seq, times) if t - times[0] >= settle_ns]
    return set(range(kept[0], kept[-1] + 1)) - set(kept) if kept else set()


def test_record_a_real_run_then_sigterm_and_kill9(spawn, router, zsession, tmp_path):
    from conftest import free_port, wait_for

    port = free_port()
    spawn(["sim", TWO_ARM, "--port", port, "--truth", "--connect", router], name="sim", ready=True)
    # every topic of two_arm at 500 Hz: joints polled at 500 Hz, truth at the sim's 500 Hz tick
    gw = spawn(["gateway", TWO_ARM, "--controller", f"127.0.0.1:{port}", "--rate", "500", "--connect", router], name="gateway")
    a_path, b_path = tmp_path / "a.mcap", tmp_path / "b.mcap"
    rec_a = spawn(["record", TWO_ARM, "-o", a_path, "--connect", router], name="rec-a")
    rec_b = spawn(["record", TWO_ARM, "-o", b_path, "--connect", router], name="rec-b")
    gw.wait_ready()
    rec_a.wait_ready()
    rec_b.wait_ready()
    seen = []  # the test's own clock at each cycle's joints on the bus
    sub = zsession.declare_subscriber(keys.joints(CELL), lambda s: seen.append(time.monotonic()))
    wait_for(lambda: seen and seen[-1] - seen[0] >= 3.0, "3 s of joint states on the bus")

    kill_ns = time.time_ns()
    rec_b.kill9()
    n = len(seen)
    wait_for(lambda: len(seen) - n >= 150, "A to record on past B's kill")  # 0.3 s at 500 Hz
    sub.undeclare()
    assert rec_a.stop() == 0
    out = rec_a.output()
    assert "recorder: " in out and "joints" in out and "sim_truth" in out, out

    # A finished properly: the standard reader reads it, with its summary
    with open(a_path, "rb") as f:
        r = make_reader(f)
        rows = list(r.iter_messages())
        summary = r.get_summary()
    assert summary is not None and summary.statistics.message_count == len(rows)
    seqs, times, payloads = _cycles_by_topic(rows)
    jt, tr = keys.joints(CELL), keys.sim_truth(CELL)
    assert set(seqs) >= {jt, tr}, sorted(seqs)
    for topic, nominal in ((jt, 500), (tr, 500)):
        span = (times[topic][-1] - times[topic][0]) / 1e9
        assert span > 2.5, (topic, span)
        rate = (len(seqs[topic]) - 1) / span
        assert 0.6 * nominal < rate < 1.2 * nominal, (topic, rate)
    info = read_info(a_path)
    assert info.complete and info.cell_text == open(TWO_ARM).read()
    assert set(info.metadata) >= {"cellguard", "cellguard.files", "cellguard.summary"}
    assert info.metadata["cellguard.summary"]["messages"] == str(len(rows))
    assert {s.name for s in info.schemas.values()} >= {"CellJoints", "SimTruth"}
    alive = {c.topic for c in info.channels.values() if c.metadata.get("kind") == "alive"}
    assert any("/alive/gateway/" in t for t in alive) and any("/alive/sim/" in t for t in alive), alive

    # the cell's bodies for Foxglove: the meshes once before any frame, the frames of whole joint cycles at 50 Hz
    from services.common.bodies import models_of

    cell = load_cell(TWO_ARM)
    scenes = [m for _, ch, m in rows if ch.topic == viz_bodies_topic(CELL)]
    frames = [(m, json.loads(m.data)) for _, ch, m in rows if ch.topic == viz_transforms_topic(CELL)]
    cycles = [decode(m.data, CellJoints) for _, ch, m in rows if ch.metadata.get("kind") == "joints"]
    assert all([js.robot for js in cj.robots] == ["ur5", "ur10"] for cj in cycles)  # every cycle whole, in the cell's order
    joints = {(js.robot, js.cycle): js for cj in cycles for js in cj.robots}
    whole = {c for (r, c) in joints if r == "ur5" and ("ur10", c) in joints}
    assert len(scenes) == 1 and frames and scenes[0].log_time <= min(m.log_time for m, _ in frames)
    # at the recorder's default view rate (50 Hz) of 500 Hz cycles: every tenth, by the cycles' stamps
    span = (max(joints[("ur5", c)].stamp_ns for c in whole) - min(joints[("ur5", c)].stamp_ns for c in whole)) / 1e9
    assert 0.95 * 50 * span <= len(frames) <= 50 * span + 2, (len(frames), span)
    _check_frames(cell, models_of(cell), frames[:: max(1, len(frames) // 25)], joints)

    # B was killed: no footer, yet everything up to its last flush reads back, same bytes as A got
    b_info = read_info(b_path)
    assert not b_info.complete
    b_rows = list(read_messages(b_path))
    b_seqs, b_times, b_payloads = _cycles_by_topic(b_rows)
    last = max(m.log_time for _, _, m in b_rows)
    assert last >= kill_ns - 1_000_000_000, f"lost {(kill_ns - last) / 1e9:.2f} s before the kill"
    for topic in (jt, tr):
        have_a, have_b = set(seqs[topic]), set(b_seqs[topic])
        miss_a, miss_b = _missing(seqs[topic], times[topic]), _missing(b_seqs[topic], b_times[topic])
        # a cycle one recorder lost while the other got it was the recorder's loss
        assert not miss_a & have_b and not miss_b & have_a, (topic, sorted(miss_a & have_b), sorted(miss_b & have_a))
        # one neither got was never sent (the publisher skipped or dropped it): rare, if ever
        assert len((miss_a - have_b) | (miss_b - have_a)) <= 0.01 * len(have_a), (topic, sorted(miss_a | miss_b)[:20])
        common = have_b & have_a
        assert len(common) > 0.8 * len(b_payloads[topic])
        assert all(b_payloads[topic][n] == payloads[topic][n] for n in common)


def test_recorder_refuses_to_overwrite_and_bad_cell_in_one_line(spawn, tmp_path):
    existing = tmp_path / "old.mcap"
    existing.write_bytes(b"precious")
    p = spawn(["record", TWO_ARM, "-o", existing])
    assert p.p.wait(30) == 2
    assert "exists" in p.output() and existing.read_bytes() == b"precious"
    bad = tmp_path / "bad.yaml"
    bad.write_text("cell: x\nrobots: 3\n")
    q = spawn(["record", bad, "-o", tmp_path / "n.mcap"])
    assert q.p.wait(30) == 2
    lines = q.output().strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "robots" in lines[0]
    assert not (tmp_path / "n.mcap").exists()
    if os.path.exists("/dev/full"):
        full = spawn(["record", TWO_ARM, "-o", "/dev/full", "--force"])
        assert full.p.wait(30) == 1
        lines = full.output().strip().splitlines()
        assert len(lines) == 1 and "No space left" in lines[0], lines


def test_samples_lost_on_the_way_are_recovered_and_what_is_beyond_recovery_is_counted(spawn, router, zsession, tmp_path):
    """The recorder stopped (SIGSTOP) while a cellguard publisher goes on: what piles up beyond the sockets' and Zenoh's
    buffers is dropped on the way (congestion control DROP). Once it runs again, it fetches the newest
    RECOVERY_SAMPLES of them from the publisher's cache; the older ones it counts as lost and names. (Without the
    recovery, here, the trace lacked the stall's last ~420 samples; with it, ~160 older ones.)"""
    import re
    import signal

    from conftest import wait_for
    from protocol.messages import Resume
    from services.common.zenoh_io import RECOVERY_SAMPLES, Outbox

    path = tmp_path / "t.mcap"
    rec = spawn(["record", TWO_ARM, "-o", path, "--no-viz", "--connect", router], name="rec", ready=True)
    key = f"cellguard/{CELL}/test/blob"  # no cellguard key: recorded raw, as it came
    out = Outbox(zsession)
    blob = "x" * 60_000  # 60 kB a sample (a message may have 64 KiB)
    sent = []

    def put(n: int, pause: float) -> None:
        out.put(key, Resume(cell=CELL, robot="ur5", stamp_ns=n, source=blob))
        sent.append(n)
        time.sleep(pause)

    time.sleep(1.0)  # the recorder's subscription known to this session
    for n in range(20):
        put(n, 0.01)
    os.kill(rec.p.pid, signal.SIGSTOP)
    for n in range(20, 20 + 3 * RECOVERY_SAMPLES):  # 46 MB while it stands: more than the buffers on the way hold
        put(n, 0.002)
    os.kill(rec.p.pid, signal.SIGCONT)
    for n in range(len(sent), len(sent) + 20):
        put(n, 0.01)

    def recorded() -> list[int]:  # the file as far as it is flushed (every 0.25 s)
        return sorted(json.loads(m.data)["stamp_ns"] for _, ch, m in read_messages(path) if ch.topic == key)

    # samples come in order, a gap said before what follows it: once the last is in the file, every loss is counted
    wait_for(lambda: sent[-1] in recorded(), "the last sample in the trace")
    out.close()
    assert rec.stop() == 0
    log = rec.output()
    got = recorded()
    assert len(got) == len(set(got)), "a sample written twice"
    m = re.search(r", (\d+) lost, in ", log)
    assert m, log[-2000:]
    lost = int(m.group(1))
    missing = sorted(set(sent) - set(got))
    # the stall lost samples for real, the count says how many the trace lacks, and each one lacking was older
    # than the cache: the newest RECOVERY_SAMPLES were fetched again
    assert lost > 0 and "lost beyond recovery" in log, log[-2000:]
    assert len(got) + lost == len(sent), (len(got), lost, len(sent))
    assert max(missing) < len(sent) - RECOVERY_SAMPLES // 2, (missing[:5], missing[-5:], len(sent))
