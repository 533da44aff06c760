"""Typed, versioned cellguard messages and their one JSON codec."""

from __future__ import annotations

import math
from typing import Annotated, Any

import msgspec

from protocol.errors import ProtocolError

# SCHEMA_VERSION history:
#   1 - first contract (JointState, ObstaclePose, DistanceReport, Closest, Override,
#       ControllerCommand, Resume, SimTruth).
#   2 - DistanceReport carries the velocities of its two witness points (the worker has the
#       joints it measured with), so the aggregator needs no joint states.
#   3 - self-collision: DistanceReport and Closest carry the robot's closest pair of its own links
#       (``self_pair``, None when every own pair is beyond the engine's self horizon); Override
#       names the pair it acted on (``cause``); DistanceReport and Closest carry the robot's joint
#       positions (``positions``: where it is along its program, for yielding); Override names the
#       decider instance that made it (``decider``: the gateway follows one). Later, with defaults
#       (version-3 traces without them decode as exact): DistanceReport and Closest carry ``exact``
#       and ``gap`` (a query whose time budget ran out reports a proven lower bound); then ``max_speed``
#       and ``max_self_speed`` (the robot's fastest point and own-pair closing speed, for the decider's bound
#       on late data; None in older traces: unknown).
#   4 - one joints message per cycle for every robot: CellJoints on cellguard/<cell>/joints in place of a JointState
#       per robot on cellguard/<cell>/robot/<robot>/joints (each subscriber took N samples a cycle); JointState stays,
#       as the per-robot element of CellJoints. SimTruth carries the consecutive ticks since the last one
#       (``ticks``), a sample every few ticks instead of one per tick. Later, with a default: SelfPair carries its
#       own ``exact``, and the ``exact`` of DistanceReport and Closest speaks of distance and the link minima only
#       (before, an own-pair search cut by the budget marked the whole report inexact: the world pair's proven
#       separation direction was dropped and its full relative speed counted as closing).
SCHEMA_VERSION = 4

# The same name is used as the Zenoh encoding and the MCAP message encoding.
ENCODING = "json"
# The largest payload decode() reads: every message of a cell is a few kB (a report of 50 links ~3 kB);
# anything bigger is refused before any parsing.
MAX_PAYLOAD = 64 * 1024

# The names an Override's policy and law carry: the cell file's policy.kind and policy.law, the decider and the
# command line take these and no others.
POLICIES = ("constant", "adaptive", "adaptive_paper")  # warning zone (1), (2) braking distance, (2) as printed
POLICY_OFF = "off"  # no avoidance, only measuring: every cycle's joints answered with 100 % (a run mode, not a cell's)
LAWS = ("rate_independent", "paper", "linear")
LAW_OFF = "none"  # the law of a policy-off Override

Vec3 = Annotated[tuple[float, float, float], msgspec.Meta(description="x, y, z in the cell frame, SI units")]
Quat = Annotated[tuple[float, float, float, float], msgspec.Meta(description="unit quaternion x, y, z, w")]
Ns = Annotated[int, msgspec.Meta(ge=0, description="integer nanoseconds")]
Fraction = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
Distance = Annotated[float, msgspec.Meta(ge=0.0, description="metres; 0 means contact")]
Cycle = Annotated[int, msgspec.Meta(ge=0, description="the gateway's cycle: one per poll of the controller, the same for every robot")]


def _doc(text: str) -> msgspec.Meta:
    """A field's description: it goes into the type's JSON schema (MCAP channels, the README's tables)."""
    return msgspec.Meta(description=text)


class Message(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    schema_version: Annotated[int, _doc("protocol.messages.SCHEMA_VERSION; another is refused")] = SCHEMA_VERSION
    cell: Annotated[str, _doc("the cell's name (the <cell> of the key)")]


class JointState(Message, frozen=True, kw_only=True):
    """One robot's joints at one gateway cycle: an element of CellJoints, on no key of its own."""

    robot: Annotated[str, _doc("the robot's id")]
    cycle: Cycle
    stamp_ns: Annotated[Ns, _doc("controller time of the sample, ns since the Unix epoch")]
    received_ns: Annotated[Ns, _doc("gateway clock when the reply arrived, ns since the Unix epoch")]
    positions: Annotated[tuple[float, ...], _doc("rad (m for prismatic joints), in the URDF's joint order")]
    velocities: Annotated[tuple[float, ...], _doc("rad/s (m/s), same order")]
    override: Annotated[Fraction, _doc("speed override the controller applies, 0..1")]
    state: Annotated[str, _doc("the controller's: RUN, HOLD, STOPPING, DONE, IDLE or FAULT")]


class CellJoints(Message, frozen=True, kw_only=True):
    """Every robot's joints at one gateway cycle, in one message: the gateway publishes one a cycle."""

    cycle: Cycle
    robots: Annotated[tuple[JointState, ...], _doc("every robot's JointState of this cycle, in the cell's robot order (at least "
                                                    "one); each with this message's cycle, cell and schema_version, no robot twice")]

    def __post_init__(self) -> None:
        # Run by every decoder of the type (and on construction): a message of no robot, or an element that disagrees
        # with the message, is refused as a whole, as a ProtocolError naming the element and the field.
        if not self.robots:
            raise ProtocolError("robots is empty: a cycle's joints name at least one robot")
        seen = set()
        for i, js in enumerate(self.robots):
            for name, want in (("schema_version", self.schema_version), ("cell", self.cell), ("cycle", self.cycle)):
                got = getattr(js, name)
                if got != want:
                    raise ProtocolError(f"robots[{i}] ({js.robot}): {name} {got!r}, the message's is {want!r}")
            if js.robot in seen:
                raise ProtocolError(f"robots[{i}]: robot {js.robot!r} named twice")
            seen.add(js.robot)


class ObstaclePose(Message, frozen=True, kw_only=True):
    """Pose of a dynamic obstacle in the cell frame."""

    obstacle: Annotated[str, _doc("the obstacle's id (the <obstacle> of the key)")]
    stamp_ns: Annotated[Ns, _doc("when the pose was valid, ns since the Unix epoch")]
    position: Vec3
    orientation: Quat = (0.0, 0.0, 0.0, 1.0)
    velocity: Annotated[Vec3 | None, _doc("m/s, linear, in the cell frame")] = None


class LinkDistance(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    distance: Distance
    other: Annotated[str, _doc('the nearest other body: "obstacle:<id>" or "<robot>:<link>"')]


class SelfPair(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """The closest pair of a robot's own links (self-collision), with both witness points' velocities."""

    distance: Distance
    link: Annotated[str, _doc('the robot\'s link (or "tool") holding the minimum')]
    other: Annotated[str, _doc('"<robot>:<link>", the same robot')]
    point: Vec3
    other_point: Vec3
    point_velocity: Annotated[Vec3, _doc("m/s in the cell frame, of point moving with link")]
    other_velocity: Annotated[Vec3, _doc("m/s in the cell frame, of other_point moving with other")]
    approach_speed: Annotated[float, _doc("m/s, positive when the two points close in (set by the aggregator)")] = 0.0
    exact: Annotated[bool, _doc("false: the own-pair search ran out of its time budget, and distance is a proven lower bound "
                                "(never above the true value) from the pair named, the two points fixed to its links")] = True


class DistanceReport(Message, frozen=True, kw_only=True):
    """A worker's minimum distance for its shard of a robot's links at one cycle."""

    robot: Annotated[str, _doc("the robot's id (the <robot> of the key)")]
    shard: Annotated[str, _doc('"<k>of<n>": shard k (0-based) of the robot\'s links split n ways ("0of1": all)')]
    cycle: Cycle
    stamp_ns: Annotated[Ns, _doc("stamp of the joint states it used")]
    distance: Distance
    link: Annotated[str, _doc('the robot\'s link (or "tool") holding the minimum')]
    other: Annotated[str, _doc('"obstacle:<id>" or "<robot>:<link>"')]
    point: Annotated[Vec3, _doc("witness point on link, m in the cell frame")]
    other_point: Annotated[Vec3, _doc("witness point on other, m in the cell frame")]
    point_velocity: Annotated[Vec3, _doc("m/s in the cell frame: point moving with link (from the joint velocities used)")]
    other_velocity: Annotated[Vec3, _doc("m/s in the cell frame: other_point moving with other (another robot's point "
                                         "velocity, a dynamic obstacle's published velocity, zero for a static one)")]
    links: Annotated[dict[str, LinkDistance], _doc("every link of the shard -> its own minimum")]
    compute_ns: Annotated[Ns, _doc("time the distance query took, ns")]
    skipped: Annotated[int, msgspec.Meta(ge=0, description="cycles dropped since the previous report")] = 0
    unknown: Annotated[tuple[str, ...], _doc("robots/obstacles with no recent data: the report is not safe")] = ()
    inputs: Annotated[dict[str, int], _doc("robot -> cycle of the joints used (another robot's may lag ours)")] = {}
    poses: Annotated[dict[str, int], _doc("dynamic obstacle -> stamp_ns of the pose used")] = {}
    self_pair: Annotated[SelfPair | None, _doc("own links within the self horizon, closest first")] = None
    positions: Annotated[tuple[float, ...], _doc("the robot's own joint positions it measured with, rad (m for prismatic)")] = ()
    exact: Annotated[bool, _doc("false: the query's time budget ran out, and distance and the link minima may be proven lower "
                                "bounds (never above the true values); link and other name the pair the bound is from (the "
                                "own pairs say theirs in self_pair.exact)")] = True
    gap: Annotated[float, msgspec.Meta(ge=0.0, description="m: the true minimum lies in [distance, distance + gap]; 0 when exact")] = 0.0
    max_speed: Annotated[Annotated[float, msgspec.Meta(ge=0.0)] | None,
                         _doc("m/s: no point of the robot's bodies moved faster at stamp_ns (from the joint velocities "
                              "and the bodies' bounding spheres); None: unknown")] = None
    max_self_speed: Annotated[Annotated[float, msgspec.Meta(ge=0.0)] | None,
                              _doc("m/s: no pair of the robot's own checked links closed faster at stamp_ns (the joints "
                                   "between them); None: unknown")] = None

    @property
    def all_exact(self) -> bool:
        """Nothing in it is a bound: the distance, the link minima and the own pair all exact."""
        return self.exact and (self.self_pair is None or self.self_pair.exact)


class Closest(Message, frozen=True, kw_only=True):
    """The closest link of a robot at one cycle, with witness-point kinematics."""

    robot: Annotated[str, _doc("the robot's id (the <robot> of the key)")]
    cycle: Cycle
    stamp_ns: Annotated[Ns, _doc("stamp of the joint states the distance is for")]
    distance: Distance
    link: Annotated[str, _doc('the robot\'s link (or "tool") holding the minimum')]
    other: Annotated[str, _doc('"obstacle:<id>" or "<robot>:<link>"')]
    point: Vec3
    other_point: Vec3
    point_velocity: Annotated[Vec3, _doc("m/s in the cell frame")]
    other_velocity: Annotated[Vec3, _doc("m/s in the cell frame")]
    approach_speed: Annotated[float, _doc("m/s along the separation direction, positive when approaching")]
    link_speed: Annotated[float, msgspec.Meta(ge=0.0, description="m/s of the witness point on link")]
    link_accel: Annotated[float, _doc("m/s^2, change of link_speed since the robot's previous cycle")]
    link_jerk: Annotated[float, _doc("m/s^3, change of link_accel since the previous cycle")]
    complete: Annotated[bool, _doc("every shard reported; false: distance 0 and the robot is held")]
    missing: Annotated[tuple[str, ...], _doc('shards that did not report in time, "unknown:<id>" for a body with no recent data')] = ()
    self_pair: Annotated[SelfPair | None, _doc("the closest pair of the robot's own links, when within the self horizon")] = None
    positions: Annotated[tuple[float, ...], _doc("the robot's joint positions of this cycle (where it is along its program)")] = ()
    exact: Annotated[bool, _doc("false: a shard's query ran out of time: distance may be a proven lower bound (never above "
                                "the true value; the own pairs say theirs in self_pair.exact)")] = True
    gap: Annotated[float, msgspec.Meta(ge=0.0, description="m: the true minimum lies in [distance, distance + gap]; 0 when exact")] = 0.0
    max_speed: Annotated[Annotated[float, msgspec.Meta(ge=0.0)] | None,
                         _doc("m/s: no point of the robot's bodies moved faster at stamp_ns (from the joint velocities "
                              "and the bodies' bounding spheres); None: unknown")] = None
    max_self_speed: Annotated[Annotated[float, msgspec.Meta(ge=0.0)] | None,
                              _doc("m/s: no pair of the robot's own checked links closed faster at stamp_ns (the joints "
                                   "between them); None: unknown")] = None

    @property
    def all_exact(self) -> bool:
        """Nothing in it is a bound: the distance, the link minima and the own pair all exact."""
        return self.exact and (self.self_pair is None or self.self_pair.exact)


class Override(Message, frozen=True, kw_only=True):
    """The decided speed override of a robot."""

    robot: Annotated[str, _doc("the robot's id (the <robot> of the key)")]
    cycle: Cycle
    stamp_ns: Annotated[Ns, _doc("the decider's clock when it decided, ns since the Unix epoch")]
    value: Annotated[Fraction, _doc("speed override 0..1 (0 with hold)")]
    hold: Annotated[bool, _doc("the robot must stand (value 0)")]
    policy: Annotated[str, _doc(" | ".join((*POLICIES, POLICY_OFF)))]
    law: Annotated[str, _doc(" | ".join(LAWS) + f" ({LAW_OFF} with policy {POLICY_OFF})")]
    distance: Annotated[Distance, _doc("m, the distance decided on")]
    d_min: Annotated[Distance, _doc("m, HOLD at or under it")]
    d_max: Annotated[Distance, _doc("m, the zone's outer edge used: slowing starts under it")]
    approaching: Annotated[bool, _doc("the pair closes in faster than the 1 mm/s deadband")]
    reason: Annotated[str, _doc("clear | warning | hold | receding | yield | late | incomplete | stale | deadline | command (late, and incomplete without hold: decided on the motion bound)")]
    cause: Annotated[str, _doc('the object of the pair acted on ("obstacle:<id>", "<robot>:<link>"), "" when none')] = ""
    decider: Annotated[str, _doc("the decider instance that made it (host-pid); the gateway follows one and holds on two")] = ""


class ControllerCommand(Message, frozen=True, kw_only=True):
    """What the gateway sent to the controller for a robot, why, and how the controller answered."""

    robot: Annotated[str, _doc("the robot's id (the <robot> of the key)")]
    cycle: Annotated[Cycle, _doc("gateway cycle in which it was sent")]
    stamp_ns: Annotated[Ns, _doc("when it was sent")]
    override_cycle: Annotated[int, _doc("cycle of the Override it carries, -1 when the gateway decided alone")]
    value: Annotated[Fraction, _doc("override sent (0 with hold)")]
    hold: Annotated[bool, _doc("a HOLD was sent")]
    reason: Annotated[str, _doc("override | deadline | reconnect | ...")]
    acked: Annotated[bool, _doc("the controller acknowledged it")]
    rtt_ns: Annotated[Ns, _doc("command sent -> acknowledgement received")]
    latency_ns: Annotated[Ns, _doc("joints of override_cycle received -> command sent (0 when not applicable)")]
    rejected: Annotated[int, msgspec.Meta(ge=0, description="overrides refused so far (out of range, stale, malformed)")] = 0


class Resume(Message, frozen=True, kw_only=True):
    """An operator's request to release a robot's latched HOLD."""

    robot: Annotated[str, _doc("the robot's id (the <robot> of the key)")]
    stamp_ns: Annotated[Ns, _doc("when it was asked; with source, identifies one request across resends")]
    source: Annotated[str, _doc('who asked, e.g. "cellguard-resume@host-1234"')]


class TruthTick(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Ground truth of one simulator tick."""

    tick: Annotated[int, msgspec.Meta(ge=0, description="the simulator's tick number")]
    stamp_ns: Annotated[Ns, _doc("simulator time of the tick, ns since the Unix epoch")]
    robots: Annotated[dict[str, tuple[float, ...]], _doc("robot -> joint positions, rad (m)")]
    obstacles: Annotated[dict[str, tuple[float, ...]], _doc("scripted obstacle -> x, y, z, qx, qy, qz, qw at the tick")] = {}


class SimTruth(Message, frozen=True, kw_only=True):
    """Ground-truth joints of every robot at consecutive simulator ticks, published every few ticks (a sample per
    tick would cost every subscriber a sample per tick)."""

    ticks: Annotated[tuple[TruthTick, ...], msgspec.Meta(min_length=1, description="consecutive ticks, oldest first")]

    @property
    def stamp_ns(self) -> int:
        """The newest tick's time: when the sample was published, as every other message's ``stamp_ns``."""
        return self.ticks[-1].stamp_ns

    def __post_init__(self):
        for a, b in zip(self.ticks, self.ticks[1:]):
            if b.tick != a.tick + 1 or b.stamp_ns < a.stamp_ns:
                raise ValueError(f"ticks must be consecutive and in time order: tick {b.tick} ({b.stamp_ns} ns) "
                                 f"after tick {a.tick} ({a.stamp_ns} ns)")


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.__name__: cls
    for cls in (JointState, CellJoints, ObstaclePose, DistanceReport, Closest, Override, ControllerCommand, Resume, SimTruth)
}

# Key kind (protocol.keys.Key.kind) -> message type carried on it.
TYPE_OF_KIND: dict[str, type[Message]] = {
    "joints": CellJoints,
    "obstacle_pose": ObstaclePose,
    "distance": DistanceReport,
    "closest": Closest,
    "override": Override,
    "command": ControllerCommand,
    "resume": Resume,
    "sim_truth": SimTruth,
}

# Key kinds whose payload is one of Foxglove's well-known schemas (JSON): the 3D view in traces and live, the live log.
FOXGLOVE_OF_KIND: dict[str, str] = {
    "viz_closest": "foxglove.SceneUpdate",
    "viz_bodies": "foxglove.SceneUpdate",
    "viz_transforms": "foxglove.FrameTransforms",
    "viz_log": "foxglove.Log",
}

_encoder = msgspec.json.Encoder()
_decoders = {cls: msgspec.json.Decoder(cls) for cls in MESSAGE_TYPES.values()}
_version_probe = msgspec.json.Decoder(dict[str, Any])


def _all_finite(value: Any) -> bool:
    """True when every number in a message is finite (the common case, checked without building paths)."""
    t = type(value)
    if t is float:
        return _isfinite(value)
    if t is dict:
        value = value.values()
    elif isinstance(value, msgspec.Struct):
        value = _astuple(value)
    elif t is not tuple and t is not list:
        return True
    for v in value:
        if type(v) is float:
            if not _isfinite(v):
                return False
        elif type(v) in _SCALARS:
            continue
        elif not _all_finite(v):
            return False
    return True


def _finite(value: Any, path: str) -> None:
    """Raise a ProtocolError naming the first number that is not finite."""
    if _all_finite(value):
        return
    if isinstance(value, float):
        raise ProtocolError(f"{path} is {value!r}: numbers must be finite")
    if isinstance(value, (tuple, list)):
        for i, v in enumerate(value):
            _finite(v, f"{path}[{i}]")
    elif isinstance(value, dict):
        for k, v in value.items():
            _finite(v, f"{path}.{k}")
    elif isinstance(value, msgspec.Struct):
        for name in value.__struct_fields__:
            _finite(getattr(value, name), f"{path}.{name}")


_isfinite = math.isfinite
_astuple = msgspec.structs.astuple
_SCALARS = (str, int, bool, type(None))


def encode(msg: Message) -> bytes:
    """Encode a message to its wire form; NaN/inf anywhere is a ProtocolError."""
    if not isinstance(msg, Message):
        raise ProtocolError(f"cannot encode {type(msg).__name__}: not a cellguard message")
    _finite(msg, type(msg).__name__)
    return _encoder.encode(msg)


def decode(payload: bytes | bytearray | memoryview | str, cls: type[Message]) -> Message:
    """Decode and validate a payload as ``cls``; any problem raises one ProtocolError."""
    decoder = _decoders.get(cls)
    if decoder is None:
        raise ProtocolError(f"{cls!r} is not a cellguard message type")
    if isinstance(payload, str):
        payload = payload.encode("utf-8", "replace")
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(f"{cls.__name__}: payload of {len(payload)} bytes, more than the {MAX_PAYLOAD} a message may have")
    try:
        msg = decoder.decode(payload)
    except msgspec.ValidationError as exc:
        # a message of another version fails on its fields: say so rather than name the first field
        check_version(cls, _probe_version(payload))
        raise ProtocolError(f"{cls.__name__}: {exc}") from None
    except msgspec.DecodeError as exc:
        raise ProtocolError(f"{cls.__name__}: payload is not valid JSON ({exc})") from None
    check_version(cls, msg.schema_version)
    # msgspec rejects NaN/Infinity tokens but accepts huge literals like 1e999 as inf.
    _finite(msg, cls.__name__)
    return msg


def check_version(cls: type[Message], version: int | None) -> None:
    """Raise the ProtocolError for a ``cls`` message of another schema_version; None (not known) passes."""
    if version is not None and version != SCHEMA_VERSION:
        raise ProtocolError(f"{cls.__name__}: unknown schema_version {version} (this build speaks {SCHEMA_VERSION})")


def _probe_version(payload: bytes) -> int | None:
    try:
        v = _version_probe.decode(payload).get("schema_version")
    except (msgspec.DecodeError, msgspec.ValidationError, AttributeError, RecursionError):
        # RecursionError: deep nesting inside an object (the typed decoder had refused it at once, the probe reads it all)
        return None
    return v if isinstance(v, int) else None


def json_schema(cls: type[Message]) -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of a message type, for MCAP channels."""
    schema = msgspec.json.schema(cls)
    schema.setdefault("$schema", "https://json-schema.org/draft/2020-12/schema")
    schema.setdefault("title", cls.__name__)
    return schema
