"""The live Foxglove view as a pure step: a cell's samples in, Foxglove messages out, stamped from the messages.

The same JSON messages as a trace's (services.common.foxglove_view), on the same topics: the Zenoh
key of the cell's joints (one CellJoints a cycle), each closest, override and obstacle pose (with its message type's JSON schema, so
Foxglove's Plot and State Transitions panels list every field), the bodies' meshes, every whole
joint cycle's frames, each robot's closest segment coloured by its override, and a foxglove.Log of
holds, releases and controller state changes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from protocol import keys
from protocol.errors import ProtocolError
from protocol.messages import CellJoints, Closest, JointState, ObstaclePose, Override, decode
from services.common.foxglove_view import (
    FRAME_TRANSFORMS,
    LOG,
    SCENE_UPDATE,
    CellBodies,
    closest_scene,
    frame_transforms_schema,
    log_line,
    log_schema,
    override_rgb,
    scene_update_schema,
)

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
_FORWARDED = {"joints": CellJoints, "closest": Closest, "override": Override, "obstacle_pose": ObstaclePose}


@dataclass(frozen=True)
class Out:
    """One message for Foxglove: its topic, its JSON, and its log time (the stamp of the message it comes from), ns."""

    topic: str
    data: bytes
    log_ns: int


@dataclass(frozen=True)
class Topic:
    topic: str
    schema_name: str
    schema: bytes  # JSON schema


class Bridge:
    """Folds a cell's joints, closest, overrides and obstacle poses into Foxglove messages.

    :param cell: the cell (its bodies and policy); every topic is known up front (``topics``).
    :param models: robot models to reuse, by robot id (built from the cell otherwise).
    """

    def __init__(self, cell, models=None):
        from services.recorder.core import mcap_schema

        self.cell = cell
        self.bodies = CellBodies(cell, models)
        self.d_min, self.d_max = cell.policy.d_min, cell.policy.d_max
        name = cell.name
        self.bodies_topic, self.transforms_topic = keys.viz_bodies(name), keys.viz_transforms(name)
        self.closest_topic, self.log_topic = keys.viz_closest(name), keys.viz_log(name)
        scene = json.dumps(scene_update_schema(), sort_keys=True).encode()
        topics = [Topic(self.bodies_topic, SCENE_UPDATE, scene),
                  Topic(self.transforms_topic, FRAME_TRANSFORMS, json.dumps(frame_transforms_schema(), sort_keys=True).encode()),
                  Topic(self.closest_topic, SCENE_UPDATE, scene),
                  Topic(self.log_topic, LOG, json.dumps(log_schema(), sort_keys=True).encode())]
        topics.append(Topic(keys.joints(name), CellJoints.__name__, mcap_schema(CellJoints)))
        for r in cell.robots:
            for kind, build in (("closest", keys.closest), ("override", keys.override)):
                cls = _FORWARDED[kind]
                topics.append(Topic(build(name, r.id), cls.__name__, mcap_schema(cls)))
        for o in cell.obstacles:
            if o.dynamic:
                topics.append(Topic(keys.obstacle_pose(name, o.id), ObstaclePose.__name__, mcap_schema(ObstaclePose)))
        self.topics: dict[str, Topic] = {t.topic: t for t in topics}
        self.robots = frozenset(r.id for r in cell.robots)
        self.closest: dict[str, Closest] = {}  # robot -> its latest Closest
        self.override: dict[str, Override] = {}  # robot -> its latest Override
        self.state: dict[str, str] = {}  # robot -> the controller state it last reported
        self.last_stamp_ns: int | None = None
        self.rejected = 0  # samples that were not a message of this cell

    def subscriptions(self) -> list[str]:
        """The key expressions to feed ``on_sample`` from."""
        name = self.cell.name
        return [keys.joints(name), keys.all_closest(name), keys.all_overrides(name), keys.all_obstacle_poses(name)]

    def scene(self, now_ns: int) -> Out:
        """The bodies' meshes, stamped with the newest message seen (``now_ns`` before any): for a client that just subscribed."""
        stamp = self.last_stamp_ns if self.last_stamp_ns is not None else now_ns
        return Out(self.bodies_topic, self.bodies.scene(stamp), stamp)

    def on_sample(self, key: str, payload: bytes) -> list[Out]:
        """The Foxglove messages a sample makes; a sample that is not one of this cell's messages makes none (and counts)."""
        try:
            k = keys.parse(key)
            cls = _FORWARDED.get(k.kind)
            if cls is None or k.cell != self.cell.name:
                raise ProtocolError(f"{key}: not a key the bridge shows")
            msg = decode(payload, cls)
        except ProtocolError:
            self.rejected += 1
            return []
        if k.kind == "joints":
            # forwarded as it came, so whole: a cycle naming a robot the cell does not have is not shown at all
            named_ok = all(js.robot in self.robots for js in msg.robots)
        else:
            named_ok = (msg.obstacle if k.kind == "obstacle_pose" else msg.robot) == (k.obstacle if k.kind == "obstacle_pose" else k.robot)
        if key not in self.topics or msg.cell != k.cell or not named_ok:
            self.rejected += 1  # a robot or obstacle the cell does not have, or a message on another one's key
            return []
        stamp = msg.robots[0].stamp_ns if k.kind == "joints" else msg.stamp_ns  # a cycle's robots share its controller stamp
        self.last_stamp_ns = stamp if self.last_stamp_ns is None else max(self.last_stamp_ns, stamp)
        out = [Out(key, bytes(payload), stamp)]
        if k.kind == "joints":
            for js in msg.robots:
                out += self._joints(js)
        elif k.kind == "closest":
            self.closest[msg.robot] = msg
            out.append(self._segment(msg))
        elif k.kind == "override":
            out += self._override(msg)
        else:
            self.bodies.obstacle(msg)
        return out

    def _joints(self, msg: JointState) -> list[Out]:
        out = []
        frames = self.bodies.joints(msg)
        if frames is not None:
            out.append(Out(self.transforms_topic, frames[1], frames[0]))
        before = self.state.get(msg.robot)
        self.state[msg.robot] = msg.state
        if before is not None and before != msg.state:
            text = f"{msg.robot}: controller {before} -> {msg.state} (cycle {msg.cycle})"
            out.append(Out(self.log_topic, log_line(msg.stamp_ns, "info", text, msg.robot), msg.stamp_ns))
        return out

    def _segment(self, c: Closest) -> Out:
        ov = self.override.get(c.robot)
        rgb = override_rgb(ov.value, ov.hold) if ov is not None else None  # no override yet: by its zone
        return Out(self.closest_topic, closest_scene(c, self.d_min, self.d_max, rgb), c.stamp_ns)

    def _override(self, ov: Override) -> list[Out]:
        before = self.override.get(ov.robot)
        self.override[ov.robot] = ov
        out = []
        c = self.closest.get(ov.robot)
        if c is not None and c.cycle == ov.cycle:
            out.append(self._segment(c))  # the segment of the cycle decided, in the decision's colour
        was_held = before is not None and before.hold
        if ov.hold and not was_held:
            cause = f" to {ov.cause}" if ov.cause else ""
            text = (f"{ov.robot} HOLD ({ov.reason}): {ov.distance:.3f} m{cause}, d_min {ov.d_min:.3f} m, "
                    f"policy {ov.policy}, cycle {ov.cycle}")
            out.append(Out(self.log_topic, log_line(ov.stamp_ns, "warning", text, ov.robot), ov.stamp_ns))
        elif was_held and not ov.hold:
            text = f"{ov.robot} released ({ov.reason}): override {ov.value:.2f} at {ov.distance:.3f} m, cycle {ov.cycle}"
            out.append(Out(self.log_topic, log_line(ov.stamp_ns, "info", text, ov.robot), ov.stamp_ns))
        return out
