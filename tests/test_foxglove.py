"""`cellguard foxglove`: the bridge's pure step, then the live server against a real running cell, read by a WebSocket client."""

from __future__ import annotations

import json
import struct
import time
from collections import defaultdict

import msgspec
import numpy as np
import pytest

from conftest import TWO_ARM, free_port
from protocol import keys
from protocol.messages import CellJoints, JointState, decode, encode
from services.common.bodies import body_poses
from services.common.cell import quat_matrix
from services.common.foxglove_view import GREEN, LOG_LEVELS, RED, override_rgb, zone_rgb
from services.foxglove.core import Bridge
from test_recorder import CELL, MS, T0, cell_joints, closest, joint, obstacle, override

SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]  # the protocol's name, and the one foxglove-sdk 0.30 answers to


@pytest.fixture(scope="module")
def cell(two_arm):
    return two_arm


@pytest.fixture(scope="module")
def bridge_models(cell):
    return Bridge(cell).bodies.models


def _rgb(scene: bytes) -> tuple[float, float, float]:
    (e,) = json.loads(scene)["entities"]
    c = e["lines"][0]["color"]
    return c["r"], c["g"], c["b"]


def test_topics_are_the_keys_and_the_viz_topics_with_their_schemas(cell, bridge_models):
    b = Bridge(cell, bridge_models)
    t = b.topics
    assert t[keys.joints(CELL)].schema_name == "CellJoints"
    assert json.loads(t[keys.joints(CELL)].schema)["properties"]["robots"]["items"]["$ref"] == "#/$defs/JointState"
    for r in ("ur5", "ur10"):
        assert t[keys.override(CELL, r)].schema_name == "Override"
        assert t[keys.closest(CELL, r)].schema_name == "Closest"
        assert json.loads(t[keys.override(CELL, r)].schema)["properties"]["d_max"]["type"] == "number"
    assert t[keys.viz_bodies(CELL)].schema_name == "foxglove.SceneUpdate" == t[keys.viz_closest(CELL)].schema_name
    assert t[keys.viz_transforms(CELL)].schema_name == "foxglove.FrameTransforms"
    assert t[keys.viz_log(CELL)].schema_name == "foxglove.Log"
    assert set(b.subscriptions()) == {keys.joints(CELL), keys.all_closest(CELL), keys.all_overrides(CELL), keys.all_obstacle_poses(CELL)}


def test_stamps_come_from_the_messages_and_frames_from_the_whole_cycle(cell, bridge_models):
    b = Bridge(cell, bridge_models)
    t = T0 + 7 * MS
    jk = keys.joints(CELL)
    out = b.on_sample(jk, encode(cell_joints(3, t, robots=("ur5",))))
    assert [(o.topic, o.log_ns) for o in out] == [(jk, t)]  # the cycle is not whole yet
    out = b.on_sample(jk, encode(cell_joints(3, t + 5, robots=("ur10",))))
    assert [(o.topic, o.log_ns) for o in out] == [(jk, t + 5), (keys.viz_transforms(CELL), t + 5)]
    tfs = {f["child_frame_id"]: f for f in json.loads(out[1].data)["transforms"]}
    assert tfs["ur5/tool"]["timestamp"] == {"sec": t // 10**9, "nsec": t % 10**9} and tfs["ur5/tool"]["parent_frame_id"] == "cell"
    want = body_poses(cell, bridge_models, {"ur5": joint("ur5", 3, t).positions, "ur10": joint("ur10", 3, t).positions})
    tf = tfs["ur10/tool"]
    got = quat_matrix(tuple(tf["translation"][k] for k in "xyz"), tuple(tf["rotation"][k] for k in "xyzw"))
    assert np.abs(got - want["ur10:tool"]).max() <= 1e-9
    # the meshes for a new subscriber carry the newest stamp seen, not the bridge's clock
    scene = b.scene(now_ns=123)
    assert scene.topic == keys.viz_bodies(CELL) and scene.log_ns == t + 5
    assert {e["frame_id"] for e in json.loads(scene.data)["entities"]} == set(tfs)
    # as the gateway puts it: the whole cycle in one message, its frames with it
    out = b.on_sample(jk, encode(cell_joints(4, t + 4 * MS)))
    assert [(o.topic, o.log_ns) for o in out] == [(jk, t + 4 * MS), (keys.viz_transforms(CELL), t + 4 * MS)]
    assert out[0].data == encode(cell_joints(4, t + 4 * MS))  # forwarded as it came


def test_the_segment_takes_its_overrides_colour_and_holds_are_logged(cell, bridge_models):
    b = Bridge(cell, bridge_models)
    t = T0
    (_, seg) = b.on_sample(keys.closest(CELL, "ur5"), encode(closest("ur5", 1, t, d=0.30)))
    assert seg.topic == keys.viz_closest(CELL) and seg.log_ns == t
    assert _rgb(seg.data) == pytest.approx(zone_rgb(0.30, cell.policy.d_min, cell.policy.d_max))  # no override yet: by zone
    out = b.on_sample(keys.override(CELL, "ur5"), encode(override("ur5", 1, t + MS, value=1.0)))
    assert [o.topic for o in out] == [keys.override(CELL, "ur5"), keys.viz_closest(CELL)]
    assert _rgb(out[1].data) == pytest.approx(GREEN) and out[1].log_ns == t  # the segment of cycle 1, in its decision's colour
    (_, seg) = b.on_sample(keys.closest(CELL, "ur5"), encode(closest("ur5", 2, t + 10 * MS, d=0.05)))
    assert _rgb(seg.data) == pytest.approx(GREEN)  # until its own override comes: the latest one
    out = b.on_sample(keys.override(CELL, "ur5"), encode(override("ur5", 2, t + 11 * MS, value=0.0)))
    assert [o.topic for o in out] == [keys.override(CELL, "ur5"), keys.viz_closest(CELL), keys.viz_log(CELL)]
    assert _rgb(out[1].data) == pytest.approx(RED)
    log = json.loads(out[2].data)
    assert log["level"] == LOG_LEVELS["warning"] and log["name"] == "ur5" and log["message"].startswith("ur5 HOLD (warning)")
    assert log["timestamp"] == {"sec": (t + 11 * MS) // 10**9, "nsec": (t + 11 * MS) % 10**9} and out[2].log_ns == t + 11 * MS
    assert [o.topic for o in b.on_sample(keys.override(CELL, "ur5"), encode(override("ur5", 3, t + 21 * MS, value=0.0)))] == [
        keys.override(CELL, "ur5")]  # still held: logged once
    out = b.on_sample(keys.override(CELL, "ur5"), encode(override("ur5", 4, t + 31 * MS, value=0.3)))
    assert json.loads(out[-1].data)["message"].startswith("ur5 released") and json.loads(out[-1].data)["level"] == LOG_LEVELS["info"]
    assert override_rgb(0.5, False) != override_rgb(0.5, True) == RED


def test_controller_state_changes_are_logged_and_bad_samples_refused(cell, bridge_models):
    b = Bridge(cell, bridge_models)
    jk = keys.joints(CELL)
    b.on_sample(jk, encode(cell_joints(1, T0)))
    held = msgspec.structs.replace(joint("ur5", 2, T0 + 4 * MS), state="HOLD")
    out = b.on_sample(jk, encode(cell_joints(2, 0, held, joint("ur10", 2, T0 + 4 * MS))))
    assert [json.loads(o.data)["message"] for o in out if o.topic == keys.viz_log(CELL)] == ["ur5: controller RUN -> HOLD (cycle 2)"]
    assert b.on_sample(jk, b"{not json") == []
    other = CellJoints(cell="other", cycle=3, robots=(msgspec.structs.replace(joint("ur5", 3, T0), cell="other"),))
    assert b.on_sample(jk, encode(other)) == []  # another cell's joints on this cell's key
    assert b.on_sample(jk, encode(cell_joints(3, T0, robots=("ur5", "ur7")))) == []  # no such robot: not shown at all
    twice = json.loads(encode(cell_joints(3, T0, robots=("ur5",))))
    twice["robots"] *= 2
    assert b.on_sample(jk, json.dumps(twice).encode()) == []  # a robot named twice does not decode
    assert b.on_sample(keys.distance(CELL, "ur5", "0of1"), b"{}") == []  # not shown
    assert b.on_sample(keys.obstacle_pose(CELL, "clamp"), encode(obstacle(T0))) == []  # two_arm has no dynamic clamp
    assert b.rejected == 6


# --- the live server -----------------------------------------------------------------------------


class FoxgloveClient:
    """A client of Foxglove's WebSocket protocol: serverInfo and advertise in, subscribe out, binary messageData in."""

    def __init__(self, ws):
        self.ws = ws  # a websockets connection, opened with SUBPROTOCOLS
        self.info = None
        self.channels: dict[str, dict] = {}  # topic -> advertised channel
        self.topic_of: dict[int, str] = {}  # subscription id -> topic
        self.got: dict[str, list[tuple[int, bytes]]] = defaultdict(list)  # topic -> [(timestamp ns, payload)]

    def pump(self, until, timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        while not until():
            left = end - time.monotonic()
            assert left > 0, f"no {what} within {timeout} s; advertised: {sorted(self.channels)}; got: {dict((k, len(v)) for k, v in self.got.items())}"
            try:
                frame = self.ws.recv(timeout=min(left, 1.0))
            except TimeoutError:
                continue
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "serverInfo":
                    self.info = msg
                elif msg["op"] == "advertise":
                    self.channels.update({c["topic"]: c for c in msg["channels"]})
            elif frame[0] == 0x01:  # messageData: opcode, subscription id (u32 LE), timestamp (u64 LE, ns), payload
                sub, stamp = struct.unpack_from("<IQ", frame, 1)
                self.got[self.topic_of[sub]].append((stamp, bytes(frame[13:])))

    def subscribe(self, *topics: str) -> None:
        subs = []
        for topic in topics:
            sid = len(self.topic_of) + 1
            self.topic_of[sid] = topic
            subs.append({"id": sid, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))


def test_the_bridge_serves_a_running_cell_to_a_foxglove_client(spawn, router, zsession, cell):
    import zenoh

    from test_distributed import start_pipeline

    joints: dict[tuple[str, int], JointState] = {}  # (robot, stamp_ns) -> JointState, everything the gateway published
    sub = zsession.declare_subscriber(keys.joints(CELL), zenoh.handlers.FifoChannel(100_000))
    port = free_port()
    bridge = spawn(["foxglove", TWO_ARM, "--port", port, "--connect", router], name="foxglove")
    bridge.wait_ready(120)
    start_pipeline(spawn, router, TWO_ARM, ["ur5", "ur10"])
    spawn(["decider", TWO_ARM, "--connect", router], name="decider", ready=True)

    from websockets.sync.client import connect

    with connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, max_size=None, open_timeout=60) as ws:
        fox = FoxgloveClient(ws)
        assert ws.subprotocol in SUBPROTOCOLS
        scene_topics = (keys.viz_bodies(CELL), keys.viz_transforms(CELL), keys.viz_closest(CELL))
        plots = (keys.closest(CELL, "ur10"), keys.override(CELL, "ur10"), keys.joints(CELL))
        fox.pump(lambda: fox.info and all(t in fox.channels for t in scene_topics + plots + (keys.viz_log(CELL),)), 60, "advertise")
        assert fox.channels[keys.viz_transforms(CELL)]["schemaName"] == "foxglove.FrameTransforms"
        assert fox.channels[keys.viz_bodies(CELL)]["schemaName"] == "foxglove.SceneUpdate"
        assert all(fox.channels[t]["encoding"] == "json" and fox.channels[t]["schemaEncoding"] == "jsonschema" for t in scene_topics)
        fox.subscribe(*scene_topics, *plots)
        fox.pump(lambda: len(fox.got[keys.viz_transforms(CELL)]) >= 50 and fox.got[keys.viz_bodies(CELL)]
                 and fox.got[keys.viz_closest(CELL)] and all(fox.got[t] for t in plots), 90, "scene, transforms, segment and plots")
    while (s := sub.try_recv()) is not None:
        for js in decode(s.payload.to_bytes(), CellJoints).robots:
            joints[(js.robot, js.stamp_ns)] = js
    sub.undeclare()

    # the bodies: one entity per body, in its own frame, sent when the client subscribed
    (_, data), *_ = fox.got[keys.viz_bodies(CELL)]
    frames = {e["frame_id"] for e in json.loads(data)["entities"]}
    assert {"ur5/tool", "ur10/tool", "ur10/wrist_3_link", "obstacle/block"} <= frames

    # the transforms: every tool frame where the engine puts it for that cycle's joints, to 1e-9
    models = Bridge(cell).bodies.models
    checked = 0
    for stamp, data in fox.got[keys.viz_transforms(CELL)]:
        tfs = {f["child_frame_id"]: f for f in json.loads(data)["transforms"]}
        assert set(tfs) == frames and {f["parent_frame_id"] for f in tfs.values()} == {"cell"}
        at = {r: tfs[f"{r}/tool"]["timestamp"]["sec"] * 10**9 + tfs[f"{r}/tool"]["timestamp"]["nsec"] for r in ("ur5", "ur10")}
        assert stamp == max(at.values())  # the message's time is its joints' stamp, not the bridge's clock
        if any((r, t) not in joints for r, t in at.items()):
            continue  # joints the test session had not subscribed to yet
        q = {r: joints[(r, t)].positions for r, t in at.items()}
        assert joints[("ur5", at["ur5"])].cycle == joints[("ur10", at["ur10"])].cycle
        want = body_poses(cell, models, q)
        for r in ("ur5", "ur10"):
            tf = tfs[f"{r}/tool"]
            got = quat_matrix(tuple(tf["translation"][k] for k in "xyz"), tuple(tf["rotation"][k] for k in "xyzw"))
            assert np.abs(got - want[f"{r}:tool"]).max() <= 1e-9, (r, stamp)
        checked += 1
    assert checked >= 40, checked

    # the plots: the cell's own messages, stamped with their stamp_ns (the joints: their robots')
    for topic in plots:
        for stamp, data in fox.got[topic]:
            d = json.loads(data)
            assert (d["robots"][0]["stamp_ns"] if topic == keys.joints(CELL) else d["stamp_ns"]) == stamp
    seg = json.loads(fox.got[keys.viz_closest(CELL)][-1][1])["entities"][0]
    assert seg["frame_id"] == "cell" and seg["id"] in ("closest/ur5", "closest/ur10")
    assert bridge.alive()
    assert bridge.stop() == 0, bridge.output()
    assert "foxglove bridge stopped" in bridge.output()
