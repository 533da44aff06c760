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
#       names the pair it acted on (``cause``).
SCHEMA_VERSION = 3

# The same name is used as the Zenoh encoding and the MCAP message encoding.
ENCODING = "json"

Vec3 = Annotated[tuple[float, float, float], msgspec.Meta(description="x, y, z in the cell frame, SI units")]
Quat = Annotated[tuple[float, float, float, float], msgspec.Meta(description="unit quaternion x, y, z, w")]
Ns = Annotated[int, msgspec.Meta(ge=0, description="integer nanoseconds")]
Fraction = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
Distance = Annotated[float, msgspec.Meta(ge=0.0, description="metres; 0 means contact")]



class Message(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    schema_version: int = SCHEMA_VERSION
    cell: str


class JointState(Message, frozen=True, kw_only=True):
    """One robot's joints at one gateway cycle."""

    robot: str
    cycle: Ns
    stamp_ns: Ns  # controller time of the sample
    received_ns: Ns  # gateway clock when the reply arrived
    positions: tuple[float, ...]  # rad (or m for prismatic joints)
    velocities: tuple[float, ...]  # rad/s
    override: Fraction  # applied by the controller
    state: str  # the controller's, one of protocol.ascii.STATES


class ObstaclePose(Message, frozen=True, kw_only=True):
    """Pose of a dynamic obstacle in the cell frame."""

    obstacle: str
    stamp_ns: Ns
    position: Vec3
    orientation: Quat = (0.0, 0.0, 0.0, 1.0)
    velocity: Vec3 | None = None  # m/s, linear


class LinkDistance(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    distance: Distance
    other: str


class SelfPair(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """The closest pair of a robot's own links (self-collision), with both witness points' velocities."""

    distance: Distance
    link: str
    other: str  # "<robot>:<link>", the same robot
    point: Vec3
    other_point: Vec3
    point_velocity: Vec3
    other_velocity: Vec3
    approach_speed: float = 0.0  # m/s, positive when the two points close in (set by the aggregator)


class DistanceReport(Message, frozen=True, kw_only=True):
    """A worker's minimum distance for its shard of a robot's links at one cycle."""

    robot: str
    shard: str
    cycle: Ns
    stamp_ns: Ns  # stamp of the joint states it used
    distance: Distance
    link: str
    other: str  # "obstacle:<id>" or "<robot>:<link>"
    point: Vec3
    other_point: Vec3
    # m/s in the cell frame: ``point`` moving with ``link`` (from the joint velocities used), and
    # ``other_point`` with ``other`` (another robot's point velocity, a dynamic obstacle's published
    # velocity, zero for a static obstacle)
    point_velocity: Vec3
    other_velocity: Vec3
    links: dict[str, LinkDistance]
    compute_ns: Ns
    skipped: Annotated[int, msgspec.Meta(ge=0)] = 0  # cycles dropped since the previous report
    unknown: tuple[str, ...] = ()  # robots/obstacles with no recent data: the report is not safe
    inputs: dict[str, int] = {}  # robot -> cycle of the joints used (another robot's may lag ours)
    poses: dict[str, int] = {}  # dynamic obstacle -> stamp_ns of the pose used
    self_pair: SelfPair | None = None  # own links within the self horizon, closest first


class Closest(Message, frozen=True, kw_only=True):
    """The closest link of a robot at one cycle, with witness-point kinematics."""

    robot: str
    cycle: Ns
    stamp_ns: Ns
    distance: Distance
    link: str
    other: str
    point: Vec3
    other_point: Vec3
    point_velocity: Vec3
    other_velocity: Vec3
    approach_speed: float  # m/s along the separation direction, positive when approaching
    link_speed: Annotated[float, msgspec.Meta(ge=0.0)]
    link_accel: float
    link_jerk: float
    complete: bool
    missing: tuple[str, ...] = ()
    self_pair: SelfPair | None = None


class Override(Message, frozen=True, kw_only=True):
    """The decided speed override of a robot."""

    robot: str
    cycle: Ns
    stamp_ns: Ns
    value: Fraction
    hold: bool
    policy: str  # "constant" | "adaptive" | "adaptive_paper" | "off"
    law: str
    distance: Distance
    d_min: Distance
    d_max: Distance
    approaching: bool
    reason: str  # clear | warning | hold | receding | incomplete | stale | deadline | command
    cause: str = ""  # the object of the pair acted on ("obstacle:<id>", "<robot>:<link>"), "" when none


class ControllerCommand(Message, frozen=True, kw_only=True):
    """What the gateway sent to the controller for a robot, why, and how the controller answered."""

    robot: str
    cycle: Ns  # gateway cycle in which it was sent
    stamp_ns: Ns  # when it was sent
    override_cycle: int  # cycle of the Override it carries, -1 when the gateway decided alone
    value: Fraction  # override sent (0 with hold)
    hold: bool
    reason: str  # "override" | "deadline" | "reconnect" | ...
    acked: bool
    rtt_ns: Ns  # command sent -> acknowledgement received
    latency_ns: Ns  # joints of override_cycle received -> command sent (0 when not applicable)
    rejected: Annotated[int, msgspec.Meta(ge=0)] = 0  # overrides refused so far (out of range, stale, malformed)


class Resume(Message, frozen=True, kw_only=True):
    """An operator's request to release a robot's latched HOLD."""

    robot: str
    stamp_ns: Ns  # when it was asked; with source, identifies one request across resends
    source: str  # who asked, e.g. "cellguard-resume@host-1234"


class SimTruth(Message, frozen=True, kw_only=True):
    """Ground-truth joints of every robot at the simulator's own tick."""

    tick: Ns
    stamp_ns: Ns
    robots: dict[str, tuple[float, ...]]
    obstacles: dict[str, tuple[float, ...]] = {}  # scripted obstacle -> x, y, z, qx, qy, qz, qw at the tick


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.__name__: cls for cls in (JointState, ObstaclePose, DistanceReport, Closest, Override, ControllerCommand, Resume, SimTruth)
}

# Key kind (protocol.keys.Key.kind) -> message type carried on it.
TYPE_OF_KIND: dict[str, type[Message]] = {
    "joints": JointState,
    "obstacle_pose": ObstaclePose,
    "distance": DistanceReport,
    "closest": Closest,
    "override": Override,
    "command": ControllerCommand,
    "resume": Resume,
    "sim_truth": SimTruth,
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
    try:
        msg = decoder.decode(payload)
    except msgspec.ValidationError as exc:
        version = _probe_version(payload)
        if version is not None and version != SCHEMA_VERSION:
            raise ProtocolError(f"{cls.__name__}: unknown schema_version {version} (this build speaks {SCHEMA_VERSION})") from None
        raise ProtocolError(f"{cls.__name__}: {exc}") from None
    except msgspec.DecodeError as exc:
        raise ProtocolError(f"{cls.__name__}: payload is not valid JSON ({exc})") from None
    if msg.schema_version != SCHEMA_VERSION:
        raise ProtocolError(f"{cls.__name__}: unknown schema_version {msg.schema_version} (this build speaks {SCHEMA_VERSION})")
    # msgspec rejects NaN/Infinity tokens but accepts huge literals like 1e999 as inf.
    _finite(msg, cls.__name__)
    return msg


def _probe_version(payload: bytes) -> int | None:
    try:
        v = _version_probe.decode(payload).get("schema_version")
    except (msgspec.DecodeError, msgspec.ValidationError, AttributeError):
        return None
    return v if isinstance(v, int) else None


def json_schema(cls: type[Message]) -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of a message type, for MCAP channels."""
    schema = msgspec.json.schema(cls)
    schema.setdefault("$schema", "https://json-schema.org/draft/2020-12/schema")
    schema.setdefault("title", cls.__name__)
    return schema
