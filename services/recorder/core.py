"""Recording without a clock: Zenoh samples to MCAP records, with the provenance a trace embeds and its 3D view."""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import dataclass
from typing import IO

import msgspec
from mcap.writer import CompressionType, Writer

from protocol import keys
from protocol.errors import ProtocolError
from protocol.messages import ENCODING, TYPE_OF_KIND, CellJoints, check_version, decode, json_schema
from services.common.foxglove_view import (
    FRAME_TRANSFORMS,
    SCENE_UPDATE,
    CellBodies,
    closest_scene,
    frame_transforms_schema,
    scene_update_schema,
    viz_bodies_topic,
    viz_topic,
    viz_transforms_topic,
)
from services.common.trace import BUNDLE_ATTACHMENT, BUNDLE_MEDIA_TYPE, CELL_MEDIA_TYPE, META_CELL, META_FILES, META_SUMMARY
from services.recorder.provenance import Provenance, software_version

# NOTES.md: zstd 64 KiB chunks gave the best size and read speed.
CHUNK_SIZE = 64 * 1024
# A chunk still being built is lost with the process; forcing it out this often bounds a kill -9 loss.
FLUSH_INTERVAL_NS = 250_000_000
SCHEMA_ENCODING = "jsonschema"
PROFILE = "cellguard"

# Liveliness changes are not Zenoh samples; the recorder keeps them on their alive key under this schema.
LIVELINESS_SCHEMA = "cellguard.Liveliness"
_LIVELINESS_JSON = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": LIVELINESS_SCHEMA,
    "description": "a liveliness token appeared (alive true) or went away (alive false); recorded, never replayed",
    "type": "object",
    "properties": {"alive": {"type": "boolean"}},
    "required": ["alive"],
}
_ALIVE = {True: b'{"alive":true}', False: b'{"alive":false}'}


def mcap_schema(cls) -> bytes:
    """``json_schema(cls)`` with the root ``$ref`` resolved in place, as viewers such as Foxglove want an object at the root."""
    schema = json_schema(cls)
    ref = schema.get("$ref", "")
    defs = schema.get("$defs", {})
    name = ref.rpartition("/")[2]
    if ref.startswith("#/$defs/") and name in defs:
        root = dict(defs[name])
        rest = {k: v for k, v in defs.items() if k != name}
        out = {k: v for k, v in schema.items() if k not in ("$ref", "$defs")}
        out.update(root)
        if rest:
            out["$defs"] = rest
        schema = out
    return json.dumps(schema, sort_keys=True).encode()


# Every sample is checked against its type, but without decode()'s walk for non-finite numbers,
# which is ~85% of decode's cost (6.7 of 7.5 us a JointState); CellJoints' element checks (its __post_init__) run in any decoder: a recorder keeps bytes, it acts on no value.
_typed = {cls: msgspec.json.Decoder(cls) for cls in set(TYPE_OF_KIND.values())}


def _checked(payload: bytes, cls):
    """The payload decoded as ``cls``; anything else raises decode()'s ProtocolError."""
    try:
        msg = _typed[cls].decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError):
        msg = None
    if msg is None:
        decode(payload, cls)  # slow path, only for bad input: raises the contract's own message
        raise ProtocolError(f"{cls.__name__}: does not decode")
    check_version(cls, msg.schema_version)
    return msg


def _stamp(msg) -> int:
    """A message's publish time: its stamp_ns; a CellJoints's, its robots' (one controller reply's, and it has one at least)."""
    return msg.robots[0].stamp_ns if type(msg) is CellJoints else msg.stamp_ns


@dataclass
class _Channel:
    id: int
    kind: str
    cls: type | None  # message type to validate against; None: raw bytes
    sequence: int = 0


class TraceWriter:
    """Writes Zenoh samples to an MCAP stream as they are: topic = key, payload bytes untouched.

    Each key gets one channel with the JSON schema of its message type; a sample on a key of no
    known kind, or one that does not decode, goes to a schemaless channel of the same topic
    (metadata ``cellguard: raw``) and is counted. Log time = receive time; publish time = the
    message's ``stamp_ns`` (a CellJoints's: its robots' controller stamp; else the receive time). Time is always an argument.

    :param stream: a binary stream opened for writing (the file stays readable up to the last flush).
    :param flush_interval_ns: longest a received sample may wait in memory before it is on the stream.
    :param viz: ``(d_min, d_max)`` of the cell's policy to add a 3D view of each Closest (see closest_scene), or None.
    :param bodies: the cell, to add its bodies: their meshes once on viz_bodies_topic, their frames every
        joint cycle on viz_transforms_topic (see CellBodies); or None.
    :param viz_period_ns: the 3D view's period: a robot's closest segment, and the bodies' frames, at most once per
        period by their messages' stamps (0: every Closest, every whole joint cycle). The messages themselves are all
        recorded; the view is for eyes, and deriving it every 4 ms cycle cost the recorder about a third of its CPU.
    """

    def __init__(self, stream: IO[bytes], *, chunk_size: int = CHUNK_SIZE, flush_interval_ns: int = FLUSH_INTERVAL_NS,
                 library: str | None = None, viz: tuple[float, float] | None = None, bodies=None, viz_period_ns: int = 0):
        self._stream = stream
        self.viz = viz  # (d_min, d_max): also write a foxglove.SceneUpdate of each Closest on viz_topic(cell)
        self.viz_period_ns = viz_period_ns
        self._next_scene: dict[str, int] = {}  # robot -> earliest stamp of its next closest scene
        self.bodies = CellBodies(bodies, period_ns=viz_period_ns) if bodies is not None else None
        self._bodies_written = False
        self._w = Writer(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library=library or f"cellguard/{software_version()}")
        self.flush_interval_ns = flush_interval_ns
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str, bool], _Channel] = {}
        self._kinds: dict[str, str] = {}
        self.counts: Counter[str] = Counter()  # messages written per key kind ("unknown" for foreign keys)
        self.raw: Counter[str] = Counter()  # of which written raw, by reason: "unknown" key, "undecodable"
        self.total = 0
        self.lost = 0  # samples the recorder missed and could not get again (set by its shell; in the summary)
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        self._dirty = False
        self._last_flush_ns: int | None = None
        self._finished = False

    # provenance

    def add_provenance(self, prov: Provenance, now_ns: int) -> None:
        self._w.add_metadata(META_CELL, prov.metadata())
        self._w.add_metadata(META_FILES, dict(prov.files))
        self._w.add_attachment(create_time=now_ns, log_time=now_ns, name=prov.attachment_name, media_type=CELL_MEDIA_TYPE,
                               data=prov.cell_text.encode())
        if prov.bundle:
            self._w.add_attachment(create_time=now_ns, log_time=now_ns, name=BUNDLE_ATTACHMENT, media_type=BUNDLE_MEDIA_TYPE,
                                   data=prov.bundle)
        self._stream.flush()

    # samples

    def write(self, key: str, payload: bytes, log_ns: int, encoding: str = ENCODING) -> str | None:
        """Write one sample; returns None, or the problem with it (the sample is written anyway, raw)."""
        problem = None
        ch = self._channels.get((key, encoding, False))
        if ch is None:
            ch = self._open(key, encoding, typed=True)
        stamp = log_ns
        msg = None
        if ch.cls is not None:
            try:
                msg = _checked(payload, ch.cls)
                stamp = _stamp(msg)
            except ProtocolError as exc:
                problem = f"{key}: {exc}"
                self.raw["undecodable"] += 1
                ch = self._channels.get((key, encoding, True)) or self._open(key, encoding, typed=False)
        else:
            self.raw["unknown"] += 1
            problem = f"{key}: not a message key of the cellguard contract" if ch.kind == "unknown" else f"{key}: no message type for kind {ch.kind!r}"
        self._add(ch, log_ns, stamp, payload)
        if msg is not None and msg.cell != key.split("/", 2)[1]:
            msg = None  # another cell's message on this cell's key: recorded as it came, never drawn
        if msg is not None and self.viz is not None and ch.kind == "closest":
            self._add_viz(msg, log_ns)
        if msg is not None and self.bodies is not None:
            if ch.kind == "joints":
                for js in msg.robots:  # the cycle's frames once its last robot is in
                    self._add_frames(js, log_ns)
            elif ch.kind == "obstacle_pose":
                self.bodies.obstacle(msg)
        return problem

    def add_bodies(self, now_ns: int) -> None:
        """Write the cell's bodies (their meshes, once per trace) unless this trace has them already."""
        if self.bodies is None or self._bodies_written:
            return
        self._bodies_written = True
        ch = self._viz_channel(viz_bodies_topic(self.bodies.cell.name), SCENE_UPDATE, scene_update_schema, "bodies of the cell")
        self._add(ch, now_ns, now_ns, self.bodies.scene(now_ns))

    def _add_frames(self, msg, log_ns: int) -> None:
        done = self.bodies.joints(msg)
        if done is None:
            return
        self.add_bodies(log_ns)
        ch = self._viz_channel(viz_transforms_topic(self.bodies.cell.name), FRAME_TRANSFORMS, frame_transforms_schema,
                               "derived from joints")
        self._add(ch, log_ns, done[0], done[1])

    def _viz_channel(self, topic: str, schema: str, schema_json, source: str) -> _Channel:
        ch = self._channels.get((topic, "viz", False))
        if ch is None:
            sid = self._schema(schema, lambda: json.dumps(schema_json(), sort_keys=True).encode())
            cid = self._w.register_channel(topic, ENCODING, sid, {"kind": "viz", "cellguard": source})
            ch = self._channels[(topic, "viz", False)] = _Channel(cid, "viz", None)
        return ch

    def _add_viz(self, msg, log_ns: int) -> None:
        if not all(math.isfinite(x) for x in (msg.distance, *msg.point, *msg.other_point)):
            return
        due = self._next_scene.get(msg.robot)
        if due is not None and due - self.viz_period_ns <= msg.stamp_ns < due:
            return
        self._next_scene[msg.robot] = msg.stamp_ns + self.viz_period_ns
        ch = self._viz_channel(viz_topic(msg.cell), SCENE_UPDATE, scene_update_schema, "derived from closest")
        self._add(ch, log_ns, msg.stamp_ns, closest_scene(msg, *self.viz))

    def write_liveliness(self, key: str, alive: bool, log_ns: int) -> None:
        ch = self._channels.get((key, "liveliness", False))
        if ch is None:
            sid = self._schema(LIVELINESS_SCHEMA, lambda: json.dumps(_LIVELINESS_JSON, sort_keys=True).encode())
            cid = self._w.register_channel(key, ENCODING, sid, {"kind": "alive", "cellguard": "liveliness"})
            ch = self._channels[(key, "liveliness", False)] = _Channel(cid, "alive", None)
        self._add(ch, log_ns, log_ns, _ALIVE[bool(alive)])

    def _add(self, ch: _Channel, log_ns: int, publish_ns: int, data: bytes) -> None:
        ch.sequence = (ch.sequence + 1) & 0xFFFFFFFF
        self._w.add_message(ch.id, log_time=log_ns, data=data, publish_time=publish_ns, sequence=ch.sequence)
        self.counts[ch.kind] += 1
        self.total += 1
        if self.first_ns is None:
            self.first_ns = log_ns
        self.last_ns = log_ns
        self._dirty = True

    def _kind(self, key: str) -> str:
        kind = self._kinds.get(key)
        if kind is None:
            try:
                kind = keys.parse(key).kind
            except ProtocolError:
                kind = "unknown"
            self._kinds[key] = kind
        return kind

    def _open(self, key: str, encoding: str, typed: bool) -> _Channel:
        kind = self._kind(key)
        cls = TYPE_OF_KIND.get(kind) if typed else None
        meta = {"kind": kind, "zenoh_encoding": encoding}
        if cls is not None:
            sid = self._schema(cls.__name__, lambda: mcap_schema(cls))
            cid = self._w.register_channel(key, ENCODING, sid, meta)
        else:
            # JSON is self-describing; anything else keeps the encoding it came with.
            meta["cellguard"] = "raw"
            cid = self._w.register_channel(key, encoding or ENCODING, 0, meta)
        ch = _Channel(cid, kind, cls)
        # (key, encoding, raw): a key with no message type has only its raw channel, found under both
        self._channels[(key, encoding, cls is None)] = ch
        if typed and cls is None:
            self._channels[(key, encoding, False)] = ch
        return ch

    def _schema(self, name: str, data) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._schemas[name] = self._w.register_schema(name, SCHEMA_ENCODING, data())
        return sid

    # flushing

    def tick(self, now_ns: int) -> bool:
        """Flush when the oldest unflushed sample may be older than the interval; True when it flushed."""
        if self._last_flush_ns is None:
            self._last_flush_ns = now_ns
        if self._dirty and now_ns - self._last_flush_ns >= self.flush_interval_ns:
            self.flush(now_ns)
            return True
        return False

    def flush(self, now_ns: int) -> None:
        """End the chunk in progress and push everything to the OS: a kill now loses nothing written so far."""
        self._w.flush()
        self._dirty = False
        self._last_flush_ns = now_ns

    def finish(self, now_ns: int) -> None:
        """Write the counts, the summary section and the footer; the file is then complete."""
        if self._finished:
            return
        self._finished = True
        summary = {"messages": str(self.total), "stopped_ns": str(now_ns), "lost": str(self.lost)}
        summary.update({f"kind.{k}": str(v) for k, v in sorted(self.counts.items())})
        summary.update({f"raw.{k}": str(v) for k, v in sorted(self.raw.items())})
        self._w.add_metadata(META_SUMMARY, summary)
        self._w.finish()
        self._stream.flush()

    def summary_line(self) -> str:
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(self.counts.items())) or "none"
        raw = f"; raw: {self.raw['unknown']} unknown-key, {self.raw['undecodable']} undecodable" if self.raw else ""
        return f"{self.total} messages ({kinds}){raw}, {self.lost} lost"
