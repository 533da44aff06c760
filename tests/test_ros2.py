"""`cellguard ros2`: rmw_zenoh's formats, the bridge's pure step, then a ROS 2 node (zenoh-ros2-sdk) against a running cell."""

from __future__ import annotations

import time

import msgspec
import numpy as np
import pytest

from conftest import TWO_ARM
from protocol import keys
from protocol.messages import CellJoints, JointState, Resume, decode, encode
from services.common.foxglove_view import GREEN, RED
from services.ros2 import rmw_zenoh as rz
from services.ros2.core import EMPTY, JOINT_STATE, MARKER, Ros2Bridge, typestore
from test_recorder import CELL, MS, T0, cell_joints, closest, joint, override

# The ROS 2 definitions of the message types the test's ROS 2 node uses, as a ROS 2 install has them
# (less comments): zenoh-ros2-sdk computes their RIHS01 hashes itself, independently of rosbags.
MSG_FILES = {
    "builtin_interfaces/msg/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/msg/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "sensor_msgs/msg/JointState": "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n",
    "std_msgs/msg/Empty": "",
}
TOPIC_TYPES = {"joint_states": "sensor_msgs/msg/JointState", "closest": "visualization_msgs/msg/Marker",
               "override": "std_msgs/msg/Float64", "state": "std_msgs/msg/String", "resume": "std_msgs/msg/Empty"}


@pytest.fixture(scope="module")
def cell(two_arm):
    return two_arm


@pytest.fixture(scope="module")
def store():
    return typestore()


def test_rmw_zenoh_keys_tokens_and_attachments():
    h = "RIHS01_" + "ab" * 32
    assert rz.topic_key(3, "/cellguard/two_arm/ur5/joint_states", JOINT_STATE, h) == \
        f"3/cellguard/two_arm/ur5/joint_states/sensor_msgs::msg::dds_::JointState_/{h}"
    assert rz.node_token(0, "1f2e", 0, "/", "cellguard_two_arm") == "@ros2_lv/0/1f2e/0/0/NN/%/%/cellguard_two_arm"
    token = rz.endpoint_token(0, "1f2e", 0, 4, rz.PUBLISHER, "/", "n", "/a/b", "std_msgs/msg/String", h)
    assert token == f"@ros2_lv/0/1f2e/0/4/MP/%/%/n/%a%b/std_msgs::msg::dds_::String_/{h}/::,10:,:,:,,"
    assert len(token.split("/")) == 13  # admin space .. qos, as rmw_zenoh's graph cache parses it
    g = rz.gid(token)
    assert len(g) == 16 and g != rz.gid(token.replace("/4/", "/5/"))
    att = rz.attachment(7, 1_700_000_000_123_456_789, g)
    assert len(att) == 8 + 8 + 1 + 16 and rz.parse_attachment(att) == (7, 1_700_000_000_123_456_789, g)
    with pytest.raises(ValueError):
        rz.parse_attachment(att[:-1])
    assert [rz.ros_name(x) for x in ("ur5", "arm-2.left", "7axis")] == ["ur5", "arm_2_left", "_7axis"]


def test_topics_and_types(cell, store):
    b = Ros2Bridge(cell, store)
    got = {t.name: t.ros_type for t in b.published + b.subscribed}
    assert got == {f"/cellguard/two_arm/{r}/{what}": typ for r in ("ur5", "ur10") for what, typ in TOPIC_TYPES.items()}
    assert {t.name for t in b.subscribed} == {"/cellguard/two_arm/ur5/resume", "/cellguard/two_arm/ur10/resume"}
    assert b.type_hash("std_msgs/msg/String") == "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"


def test_joint_states_state_override_and_marker_in_cdr(cell, store):
    b = Ros2Bridge(cell, store)
    t = T0 + 123_456_789
    js = joint("ur5", 4, t)
    # one message a cycle in, each robot's own topics out, in the cell's order
    (j, s, j10, s10) = b.on_sample(keys.joints(CELL), encode(cell_joints(4, t)))
    assert (j.topic, s.topic) == ("/cellguard/two_arm/ur5/joint_states", "/cellguard/two_arm/ur5/state") and j.stamp_ns == t
    assert (j10.topic, s10.topic) == ("/cellguard/two_arm/ur10/joint_states", "/cellguard/two_arm/ur10/state") and j10.stamp_ns == t
    assert list(store.deserialize_cdr(j10.cdr, JOINT_STATE).name) == cell.robot("ur10").joint_names
    m = store.deserialize_cdr(j.cdr, JOINT_STATE)
    assert m.name == cell.robot("ur5").joint_names and list(m.position) == list(js.positions) and list(m.velocity) == list(js.velocities)
    assert (m.header.stamp.sec, m.header.stamp.nanosec) == divmod(t, 10**9) and len(m.effort) == 0
    assert store.deserialize_cdr(s.cdr, "std_msgs/msg/String").data == "RUN"

    (mk,) = b.on_sample(keys.closest(CELL, "ur10"), encode(closest("ur10", 4, t, d=0.3)))
    (o,) = b.on_sample(keys.override(CELL, "ur10"), encode(override("ur10", 4, t + MS, value=0.0)))
    assert store.deserialize_cdr(o.cdr, "std_msgs/msg/Float64").data == 0.0 and o.stamp_ns == t + MS
    (mk2,) = b.on_sample(keys.closest(CELL, "ur10"), encode(closest("ur10", 5, t + 10 * MS, d=0.01)))
    first, held = store.deserialize_cdr(mk.cdr, MARKER), store.deserialize_cdr(mk2.cdr, MARKER)
    assert first.header.frame_id == "cell" and first.type == 5 and [(p.x, p.y, p.z) for p in first.points] == [(0.0, 0.1, 0.2), (0.0, 0.1, 0.5)]
    assert (held.color.r, held.color.g, held.color.b) == pytest.approx(RED, abs=1e-6)  # coloured by the HOLD override
    assert first.id == 1 and first.ns == "cellguard/closest" and first.lifetime.nanosec == 500_000_000
    b.on_sample(keys.override(CELL, "ur10"), encode(override("ur10", 5, t + 11 * MS, value=1.0)))
    green = store.deserialize_cdr(b.on_sample(keys.closest(CELL, "ur10"), encode(closest("ur10", 6, t, d=0.4)))[0].cdr, MARKER)
    assert (green.color.r, green.color.g, green.color.b) == pytest.approx(GREEN, abs=1e-6)


def test_resume_and_refusals(cell, store):
    b = Ros2Bridge(cell, store)
    empty = bytes(store.serialize_cdr(store.types[EMPTY](structure_needs_at_least_one_member=0), EMPTY))
    key, req = b.on_resume("/cellguard/two_arm/ur10/resume", empty, T0, "cellguard-ros2@h-1")
    assert key == keys.resume(CELL, "ur10") and req == Resume(cell=CELL, robot="ur10", stamp_ns=T0, source="cellguard-ros2@h-1")
    assert b.on_resume("/cellguard/two_arm/ur7/resume", empty, T0, "x") is None
    assert b.on_resume("/cellguard/two_arm/ur5/resume", b"\x00", T0, "x") is None  # not CDR
    jk = keys.joints(CELL)
    assert b.on_sample(jk, b"{") == []
    assert b.on_sample(jk, encode(joint("ur5", 1, T0))) == []  # a JointState alone is no CellJoints
    other = CellJoints(cell="other", cycle=1, robots=(msgspec.structs.replace(joint("ur5", 1, T0), cell="other"),))
    assert b.on_sample(jk, encode(other)) == []
    short = msgspec.structs.replace(joint("ur5", 1, T0), positions=(0.0,) * 5)
    # each robot on its own: ur5's joints do not fit it, ur7 is no robot of the cell, ur10's go out
    out = b.on_sample(jk, encode(cell_joints(1, T0, short, joint("ur7", 1, T0), joint("ur10", 1, T0))))
    assert [o.topic for o in out] == ["/cellguard/two_arm/ur10/joint_states", "/cellguard/two_arm/ur10/state"]
    assert b.on_sample(keys.distance(CELL, "ur5", "0of1"), b"{}") == []
    assert b.rejected == 8


def test_a_ros2_node_lists_the_topics_and_receives_the_cells_joint_states(spawn, router, zsession, cell, tmp_path):
    import zenoh
    from zenoh_ros2_sdk import ROS2Publisher, ROS2Subscriber, ZenohSession, get_registry
    from zenoh_ros2_sdk.discovery import get_topic_names_and_types

    from test_distributed import start_controller

    # offline the SDK would git-clone the definitions: it reads these instead (the registry is a process-wide singleton)
    for name, text in MSG_FILES.items():
        path = tmp_path / "msgs" / f"{name}.msg"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    registry = get_registry(str(tmp_path / "msgs"))
    assert registry.messages_dir == tmp_path / "msgs", "another test made the SDK's registry first"
    host, port = router.removeprefix("tcp/").rsplit(":", 1)
    domain = 7

    cells_joints: dict[tuple[str, int], JointState] = {}
    jsub = zsession.declare_subscriber(keys.joints(CELL), zenoh.handlers.FifoChannel(100_000))
    resumes = zsession.declare_subscriber(keys.resume(CELL, "ur5"), zenoh.handlers.FifoChannel(100))
    bridge = spawn(["ros2", TWO_ARM, "--domain", domain, "--connect", router], name="ros2")
    bridge.wait_ready(120)
    start_controller(spawn, router, TWO_ARM)

    # ros2 topic list --show-types, from the liveliness tokens
    want = {f"/cellguard/two_arm/{r}/{what}": [typ] for r in ("ur5", "ur10") for what, typ in TOPIC_TYPES.items()}
    end = time.monotonic() + 60
    while True:
        listed = dict(get_topic_names_and_types(domain_id=domain, router_ip=host, router_port=int(port), timeout=2.0))
        if all(listed.get(t) == typ for t, typ in want.items()) or time.monotonic() > end:
            break
    assert {t: listed.get(t) for t in want} == want, listed

    # and decodes with the types it was given: JointState's nested ones first
    sdk = ZenohSession.get_instance(host, int(port))
    for name in ("builtin_interfaces/msg/Time", "std_msgs/msg/Header"):
        sdk.register_message_type(MSG_FILES[name], name)
    got = []
    sub = ROS2Subscriber(topic="/cellguard/two_arm/ur5/joint_states", msg_type=JOINT_STATE, callback=got.append,
                         msg_definition=MSG_FILES[JOINT_STATE], domain_id=domain, router_ip=host, router_port=int(port))
    pub = ROS2Publisher(topic="/cellguard/two_arm/ur5/resume", msg_type=EMPTY, msg_definition="", domain_id=domain,
                        router_ip=host, router_port=int(port))
    try:
        end = time.monotonic() + 60
        while len(got) < 50 and time.monotonic() < end:
            time.sleep(0.05)
        assert len(got) >= 50, f"{len(got)} JointState from the bridge; its output:\n{bridge.output()}"
        # the bridge's subscription sees a ROS 2 publisher: an Empty there is one Resume for the decider
        req = None
        end = time.monotonic() + 30
        while req is None and time.monotonic() < end:
            pub.publish()
            time.sleep(0.2)
            if (s := resumes.try_recv()) is not None:
                req = decode(s.payload.to_bytes(), Resume)
        assert req is not None and req.robot == "ur5" and req.source.startswith("cellguard-ros2@"), bridge.output()
    finally:
        sub.close()
        pub.close()
    while (s := jsub.try_recv()) is not None:
        for js in decode(s.payload.to_bytes(), CellJoints).robots:
            cells_joints[(js.robot, js.stamp_ns)] = js
    jsub.undeclare()
    resumes.undeclare()

    names = cell.robot("ur5").joint_names
    checked = 0
    for m in got:
        stamp = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
        js = cells_joints[("ur5", stamp)]  # every ROS 2 message is one of the cell's, by its stamp
        assert list(m.name) == names
        assert np.array_equal(m.position, np.array(js.positions)) and np.array_equal(m.velocity, np.array(js.velocities))
        checked += 1
    assert checked == len(got) >= 50
    assert bridge.stop() == 0, bridge.output()
    assert "ros2 bridge stopped" in bridge.output()
