"""Keys and the message codec: round trips and rejections."""

import json
import math

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import keys
from protocol.errors import ProtocolError
from protocol.messages import (
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    TYPE_OF_KIND,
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
    check_version,
    decode,
    encode,
    json_schema,
)

ids = st.from_regex(r"\A[A-Za-z0-9_.-]{1,20}\Z")


@settings(suppress_health_check=[HealthCheck.too_slow], deadline=None)  # a loaded CI machine draws slowly; not a timing test
@given(cell=ids, robot=ids, shard=ids, obstacle=ids, service=ids, inst=ids)
def test_every_key_round_trips(cell, robot, shard, obstacle, service, inst):
    built = [
        keys.joints(cell),
        keys.distance(cell, robot, shard),
        keys.closest(cell, robot),
        keys.override(cell, robot),
        keys.command(cell, robot),
        keys.obstacle_pose(cell, obstacle),
        keys.sim_truth(cell),
        keys.alive(cell, service, inst),
        keys.cell_description(cell),
        keys.resume(cell, robot),
        keys.viz_closest(cell),
        keys.viz_bodies(cell),
        keys.viz_transforms(cell),
        keys.viz_log(cell),
    ]
    for k in built:
        parsed = keys.parse(k)
        assert parsed.cell == cell
        assert keys.build(parsed) == k
    assert keys.parse(built[1]).shard == shard and keys.parse(built[1]).robot == robot
    assert keys.parse(built[5]).obstacle == obstacle
    assert keys.parse(built[7]).service == service


def test_key_layout_matches_design():
    assert keys.joints("two_arm") == "cellguard/two_arm/joints"
    assert keys.parse("cellguard/two_arm/joints") == keys.Key("two_arm", "joints")
    assert keys.distance("c", "r", "0of2") == "cellguard/c/robot/r/distance/0of2"
    assert keys.closest("c", "r") == "cellguard/c/robot/r/closest"
    assert keys.override("c", "r") == "cellguard/c/robot/r/override"
    assert keys.obstacle_pose("c", "o") == "cellguard/c/obstacle/o/pose"
    assert keys.sim_truth("c") == "cellguard/c/sim/truth"
    assert keys.alive("c", "worker", "h-1") == "cellguard/c/alive/worker/h-1"
    assert keys.cell_description("c") == "cellguard/c/cell"
    assert keys.everything("c") == "cellguard/c/**"


@pytest.mark.parametrize(
    "bad",
    ["", "cellguard", "cellguard/c", "other/c/joints", "cellguard/c/robot/r", "cellguard/c/joints/x",
     "cellguard/c/robot/r/joints",  # the per-robot joints key of schema version 3: gone, one key carries every robot
     "cellguard/*/joints", "cellguard/c/robot/r/distance", "cellguard/c/nope", "cellguard/c d/cell"],
)
def test_unmatched_keys_are_errors_naming_the_key(bad):
    with pytest.raises(ProtocolError) as ei:
        keys.parse(bad)
    assert repr(bad) in str(ei.value)


def test_shard_names_are_built_and_parsed_by_keys():
    assert [keys.shard_name(k, 3) for k in range(3)] == ["0of3", "1of3", "2of3"]
    for k, n in ((0, 1), (1, 2), (11, 12)):
        assert keys.parse_shard_name(keys.shard_name(k, n)) == (k, n)
    assert keys.parse(keys.distance("c", "r", keys.shard_name(1, 2))).shard == "1of2"
    for bad in ["", "0", "of", "1of", "of2", "2of2", "3of2", "01of2", "1of02", "-1of2", "+1of2", "1 of 2", "1of2x", "１of2"]:
        with pytest.raises(ProtocolError, match="invalid shard"):
            keys.parse_shard_name(bad)
    for k, n in ((2, 2), (-1, 2), (0, 0)):
        with pytest.raises(ProtocolError, match="invalid shard"):
            keys.shard_name(k, n)


def test_builders_reject_bad_ids():
    for bad in ["", "a/b", "a*", "x" * 65, "a b", "**"]:
        with pytest.raises(ProtocolError, match="invalid robot id"):
            keys.closest("c", bad)


def joint_state(robot="r", cycle=3, cell="c", **fields) -> JointState:
    f = dict(cell=cell, robot=robot, cycle=cycle, stamp_ns=10, received_ns=11, positions=(0.1, -2.0), velocities=(0.0, 1.5),
             override=0.5, state="RUN")
    return JointState(**(f | fields))


def samples():
    return [
        joint_state(),
        CellJoints(cell="c", cycle=3, robots=(joint_state("r"), joint_state("s", positions=(0.2, 0.3, 0.4), velocities=(0.0,) * 3))),
        ObstaclePose(cell="c", obstacle="o", stamp_ns=5, position=(1.0, 2.0, 3.0), orientation=(0.0, 0.0, 0.0, 1.0), velocity=(0.1, 0.0, 0.0)),
        ObstaclePose(cell="c", obstacle="o", stamp_ns=5, position=(1.0, 2.0, 3.0)),
        DistanceReport(cell="c", robot="r", shard="0of1", cycle=3, stamp_ns=10, distance=0.25, link="l", other="obstacle:o",
                       point=(0.0, 0.0, 0.0), other_point=(0.25, 0.0, 0.0), point_velocity=(0.1, 0.0, 0.0), other_velocity=(0.0, 0.0, 0.0),
                       links={"l": LinkDistance(0.25, "obstacle:o")}, compute_ns=900000),
        Closest(cell="c", robot="r", cycle=3, stamp_ns=10, distance=0.25, link="l", other="obstacle:o", point=(0.0, 0.0, 0.0),
                other_point=(0.25, 0.0, 0.0), point_velocity=(0.1, 0.0, 0.0), other_velocity=(0.0, 0.0, 0.0), approach_speed=0.1,
                link_speed=0.1, link_accel=0.0, link_jerk=0.0, complete=True),
        Override(cell="c", robot="r", cycle=3, stamp_ns=10, value=0.75, hold=False, policy="constant", law="rate_independent",
                 distance=0.25, d_min=0.02, d_max=0.45, approaching=True, reason="warning"),
        ControllerCommand(cell="c", robot="r", cycle=4, stamp_ns=12, override_cycle=3, value=0.75, hold=False, reason="override",
                          acked=True, rtt_ns=100000, latency_ns=200000),
        SimTruth(cell="c", ticks=(TruthTick(tick=9, stamp_ns=10, robots={"r": (0.1, 0.2)}),
                                  TruthTick(tick=10, stamp_ns=12, robots={"r": (0.1, 0.3)}, obstacles={"o": (0, 0, 0, 0, 0, 0, 1.0)}))),
    ]


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_codec_round_trip(msg):
    data = encode(msg)
    assert json.loads(data)["schema_version"] == SCHEMA_VERSION
    assert decode(data, type(msg)) == msg
    assert decode(data.decode(), type(msg)) == msg


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_codec_rejections(msg):
    cls = type(msg)
    good = json.loads(encode(msg))
    cases = {
        "not json": b"{not json",
        "empty": b"",
        "array": b"[1,2]",
        "unknown version": json.dumps({**good, "schema_version": 99}).encode(),
        "missing field": json.dumps({k: v for k, v in good.items() if k != "cell"}).encode(),
        "unknown field": json.dumps({**good, "bogus": 1}).encode(),
        "NaN": encode(msg).replace(b'"stamp_ns":', b'"nan_here":NaN,"stamp_ns":'),
        "inf literal": encode(msg).replace(b'"stamp_ns":', b'"stamp_ns":1e999,"x":'),
        "wrong type": json.dumps({**good, "cell": 5}).encode(),
    }
    for name, payload in cases.items():
        with pytest.raises(ProtocolError) as ei:
            decode(payload, cls)
        assert cls.__name__ in str(ei.value), name
    with pytest.raises(ProtocolError, match="unknown schema_version 99"):
        decode(cases["unknown version"], cls)
    # another version whose fields also differ is named by its version, not by the first field that fails
    older = json.dumps({k: v for k, v in good.items() if k != "cell"} | {"schema_version": SCHEMA_VERSION - 1}).encode()
    with pytest.raises(ProtocolError, match=f"unknown schema_version {SCHEMA_VERSION - 1} \\(this build speaks {SCHEMA_VERSION}\\)"):
        decode(older, cls)


def test_deep_nesting_inside_a_message_is_a_protocol_error():
    # the typed decoder refuses the first wrong type at once; the version probe of its error path must not recurse
    for cls, head in ((Override, b'{"schema_version":4,"cell":'), (CellJoints, b'{"schema_version":4,"cell":"c","cycle":1,"robots":')):
        for tail in (b"", b"]" * 20000 + b"}"):
            with pytest.raises(ProtocolError, match=cls.__name__):
                decode(head + b"[" * 20000 + tail, cls)


def test_the_version_check_is_one_function():
    check_version(Override, SCHEMA_VERSION)
    check_version(Override, None)  # not known: the field checks speak
    with pytest.raises(ProtocolError, match=f"Override: unknown schema_version {SCHEMA_VERSION + 1} \\(this build speaks"):
        check_version(Override, SCHEMA_VERSION + 1)


def test_out_of_range_values_rejected():
    o = json.loads(encode(samples()[6]))
    for bad in ({"value": 1.5}, {"value": -0.1}, {"distance": -1.0}, {"cycle": -1}):
        with pytest.raises(ProtocolError):
            decode(json.dumps({**o, **bad}), Override)


def test_encode_rejects_non_finite():
    m = samples()[0]
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ProtocolError, match="finite"):
            encode(msgspec.structs.replace(m, positions=(0.0, bad)))
    with pytest.raises(ProtocolError):
        encode({"cell": "c"})


@given(st.binary(max_size=300))
@settings(max_examples=300)
def test_decode_never_raises_anything_else(data):
    for cls in MESSAGE_TYPES.values():
        try:
            decode(data, cls)
        except ProtocolError:
            pass


def test_json_schema_per_type_and_kind_map():
    for name, cls in MESSAGE_TYPES.items():
        sch = json_schema(cls)
        assert sch["title"] == name
        json.dumps(sch)
    for kind, cls in TYPE_OF_KIND.items():
        assert kind in keys.KINDS and cls in MESSAGE_TYPES.values()


def test_sim_truth_holds_consecutive_ticks_in_time_order():
    def tick(n, t):
        return TruthTick(tick=n, stamp_ns=t, robots={"r": (0.0,)})

    ok = SimTruth(cell="c", ticks=(tick(4, 10), tick(5, 12), tick(6, 12)))
    assert [t.tick for t in decode(encode(ok), SimTruth).ticks] == [4, 5, 6]
    for ticks in ((tick(4, 10), tick(6, 12)), (tick(4, 10), tick(5, 9)), (tick(5, 10), tick(4, 12))):
        with pytest.raises(ProtocolError, match="ticks must be consecutive and in time order"):
            decode(_raw_truth(ticks), SimTruth)
    with pytest.raises(ProtocolError, match="ticks"):
        decode(b'{"schema_version":4,"cell":"c","ticks":[]}', SimTruth)


def _raw_truth(ticks) -> bytes:
    """A SimTruth payload as a foreign publisher could write it, unchecked."""
    return json.dumps({"schema_version": SCHEMA_VERSION, "cell": "c",
                       "ticks": [{"tick": t.tick, "stamp_ns": t.stamp_ns, "robots": t.robots} for t in ticks]}).encode()


# ----------------------------------------------------------------------------- CellJoints: every robot's joints of a cycle


def cell_joints_payload(**outer) -> dict:
    """A valid two-robot CellJoints as JSON data, to break one part of."""
    good = json.loads(encode(CellJoints(cell="c", cycle=3, robots=(joint_state("r"), joint_state("s")))))
    return good | outer


def test_cell_joints_round_trip_keeps_every_robot_in_order():
    m = CellJoints(cell="c", cycle=7, robots=(joint_state("b", 7), joint_state("a", 7), joint_state("c", 7)))
    back = decode(encode(m), CellJoints)
    assert back == m and [js.robot for js in back.robots] == ["b", "a", "c"]
    assert all(type(js) is JointState for js in back.robots)
    assert TYPE_OF_KIND["joints"] is CellJoints
    # a cycle of no robot is no gateway's (a cell has one at least): refused, and not built
    for empty in ("[]", "[ ]"):
        with pytest.raises(ProtocolError, match="CellJoints: robots is empty"):
            decode(json.dumps(cell_joints_payload()).replace(json.dumps(cell_joints_payload()["robots"]), empty), CellJoints)
    with pytest.raises(ProtocolError, match="robots is empty"):
        CellJoints(cell="c", cycle=0, robots=())


@pytest.mark.parametrize("field, value, said", [
    ("cell", "other", "robots[1] (s): cell 'other', the message's is 'c'"),
    ("cycle", 4, "robots[1] (s): cycle 4, the message's is 3"),
    ("schema_version", SCHEMA_VERSION - 1, f"robots[1] (s): schema_version {SCHEMA_VERSION - 1}, the message's is {SCHEMA_VERSION}"),
    ("robot", "r", "robots[1]: robot 'r' named twice"),
])
def test_cell_joints_with_an_element_that_disagrees_is_refused_naming_it(field, value, said):
    d = cell_joints_payload()
    d["robots"][1][field] = value
    with pytest.raises(ProtocolError) as ei:
        decode(json.dumps(d), CellJoints)
    assert str(ei.value) == f"CellJoints: {said}"
    # nor can one be built: the gateway cannot publish one
    with pytest.raises(ProtocolError, match=said.replace("[", r"\[").replace("]", r"\]").replace("(", r"\(").replace(")", r"\)")):
        CellJoints(cell="c", cycle=3, robots=(joint_state("r"), msgspec.structs.replace(joint_state("s"), **{field: value})))


def test_cell_joints_refuses_a_non_finite_number_in_an_element_naming_where():
    d = cell_joints_payload()
    payload = json.dumps(d).replace('"positions": [0.1, -2.0]', '"positions": [0.1, 1e999]', 1)
    assert payload.count("1e999") == 1
    with pytest.raises(ProtocolError, match=r"CellJoints: .*robots\[0\]\.positions\[1\]"):
        decode(payload, CellJoints)
    with pytest.raises(ProtocolError):
        decode(json.dumps(d).replace('"positions": [0.1, -2.0]', '"positions": [0.1, NaN]', 1), CellJoints)
    with pytest.raises(ProtocolError, match=r"CellJoints\.robots\[1\]\.velocities\[0\] is nan"):
        encode(CellJoints(cell="c", cycle=3, robots=(joint_state("r"), joint_state("s", velocities=(math.nan, 0.0)))))


def test_cell_joints_refuses_a_malformed_element():
    for bad in ({"override": 1.5}, {"state": 3}, {"bogus": 1}, {"cycle": -1}):
        d = cell_joints_payload()
        d["robots"][0] |= bad
        with pytest.raises(ProtocolError, match="CellJoints: .*robots\\[0\\]"):
            decode(json.dumps(d), CellJoints)
    d = cell_joints_payload()
    del d["robots"][0]["positions"]
    with pytest.raises(ProtocolError, match="CellJoints: .*positions"):
        decode(json.dumps(d), CellJoints)
    with pytest.raises(ProtocolError, match="CellJoints"):
        decode(json.dumps(cell_joints_payload(robots={"r": {}})), CellJoints)
    # a single JointState on the joints key, as a version-3 gateway put it, is not a CellJoints
    with pytest.raises(ProtocolError, match="CellJoints"):
        decode(encode(joint_state()), CellJoints)
