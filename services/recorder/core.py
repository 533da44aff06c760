"""Recording without a clock: samples to MCAP records, the provenance a trace embeds, and a reader that survives a cut file."""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import struct
import xml.etree.ElementTree as ET
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Iterable, Iterator

import msgspec
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer

from protocol import keys
from protocol.errors import ProtocolError
from protocol.messages import ENCODING, SCHEMA_VERSION, TYPE_OF_KIND, decode, json_schema

# NOTES.md: zstd 64 KiB chunks gave the best size and read speed.
CHUNK_SIZE = 64 * 1024
# A chunk still being built is lost with the process; forcing it out this often bounds a kill -9 loss.
FLUSH_INTERVAL_NS = 250_000_000
SCHEMA_ENCODING = "jsonschema"
PROFILE = "cellguard"
MAGIC = b"\x89MCAP0\r\n"

# Metadata record names and the cell attachment's media type (read back by read_info).
META_CELL = "cellguard"
META_FILES = "cellguard.files"
META_SUMMARY = "cellguard.summary"
CELL_MEDIA_TYPE = "application/yaml"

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

# Records longer than this are treated as corruption when recovering a cut file.
_RECORD_LIMIT = 1 << 31


def software_version() -> str:
    """The installed cellguard version, or the source tree's when it runs uninstalled."""
    import importlib.metadata as md

    try:
        return md.version("cellguard")
    except md.PackageNotFoundError:
        pass
    try:
        import tomllib

        data = tomllib.loads((Path(__file__).resolve().parents[2] / "pyproject.toml").read_text())
        return str(data["project"]["version"]) + "+source"
    except (OSError, KeyError, ValueError):
        return "unknown"


def git_commit() -> str | None:
    """The commit of the checkout these sources come from, read from .git without running git."""
    root = Path(__file__).resolve().parents[2] / ".git"
    try:
        head = (root / "HEAD").read_text().strip()
        if not head.startswith("ref: "):
            return head
        ref = head[5:]
        p = root / ref
        if p.is_file():
            return p.read_text().strip()
        for line in (root / "packed-refs").read_text().splitlines():
            if line.endswith(" " + ref):
                return line.split()[0]
    except OSError:
        pass
    return None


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


# ----------------------------------------------------------------------------- provenance


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def urdf_meshes(urdf: str, geometry: str) -> list[str]:
    """Mesh files a URDF's ``collision`` or ``visual`` elements reference, resolved to paths (missing ones too)."""
    from services.common.cell import PACKAGE_PREFIX, resolve_package

    out: list[str] = []
    tree = ET.parse(urdf)
    for el in tree.getroot().iter(geometry):
        for mesh in el.iter("mesh"):
            name = mesh.get("filename")
            if not name:
                continue
            if name.startswith(PACKAGE_PREFIX):
                try:
                    path = resolve_package(name)
                except FileNotFoundError:
                    path = name
            elif name.startswith("file://"):
                path = name[len("file://"):]
            else:
                path = name if os.path.isabs(name) else os.path.join(os.path.dirname(urdf), name)
            path = os.path.normpath(path)
            if path not in out:
                out.append(path)
    return out


def cell_files(cell) -> dict[str, str]:
    """Every file the cell uses (URDFs, the meshes of the geometry each robot uses, tool and obstacle meshes) -> sha256 hex.

    A file that cannot be read is listed with the reason instead of a hash, so the trace says it.
    """
    paths: list[str] = []
    for r in cell.robots:
        paths.append(r.urdf)
        try:
            paths += urdf_meshes(r.urdf, r.geometry)
        except (OSError, ET.ParseError) as exc:
            paths.append(f"{r.urdf} (meshes unreadable: {exc})")
        if r.tool is not None:
            paths.append(r.tool.mesh)
    for o in cell.obstacles:
        if o.mesh:
            paths.append(o.mesh)
    out: dict[str, str] = {}
    for p in paths:
        if p in out:
            continue
        try:
            out[p] = sha256_file(p)
        except OSError as exc:
            out[p] = f"unreadable: {exc.strerror or exc}"
    return out


@dataclass(frozen=True)
class Provenance:
    """What a trace says about how it was made; written as metadata and the cell file as an attachment."""

    cell_name: str
    cell_file: str
    cell_text: str
    files: dict[str, str]
    version: str
    command: str
    host: str
    started_ns: int
    commit: str | None = None
    bundle: bytes = b""  # the cell with its non-package files (services.common.cellshare), so a trace replays alone

    @property
    def attachment_name(self) -> str:
        return os.path.basename(self.cell_file) or f"{self.cell_name}.yaml"

    def metadata(self) -> dict[str, str]:
        m = {
            "cell": self.cell_name,
            "cell_file": self.cell_file,
            "cell_attachment": self.attachment_name,
            "cell_sha256": hashlib.sha256(self.cell_text.encode()).hexdigest(),
            "version": self.version,
            "command": self.command,
            "host": self.host,
            "started_ns": str(self.started_ns),
            "schema_version": str(SCHEMA_VERSION),
            "message_encoding": ENCODING,
        }
        if self.commit:
            m["git_commit"] = self.commit
        return m


BUNDLE_ATTACHMENT = "cell-bundle.json"
BUNDLE_MEDIA_TYPE = "application/json"


def _bundle(cell) -> bytes:
    from services.common.cellshare import bundle

    try:
        return bundle(cell)
    except OSError:
        return b""


def trace_cell(path: str):
    """The cell a trace was recorded with, rebuilt from its bundle attachment (no original files needed)."""
    from services.common.cell import CellError
    from services.common.cellshare import unbundle

    info = read_info(path)
    for a in info.attachments:
        if a.name == BUNDLE_ATTACHMENT:
            return unbundle(a.data)
    raise CellError(f"{path}: the trace holds no {BUNDLE_ATTACHMENT} attachment (recorded by an older cellguard?)")


def make_provenance(cell, argv: Iterable[str], host: str, started_ns: int) -> Provenance:
    import shlex

    return Provenance(
        cell_name=cell.name,
        cell_file=str(cell.path),
        cell_text=cell.source,
        files=cell_files(cell),
        version=software_version(),
        command=shlex.join(list(argv)),
        host=host,
        started_ns=started_ns,
        commit=git_commit(),
        bundle=_bundle(cell),
    )


# The 3D view (services.common.foxglove_view), named here too for the writer's callers.
from services.common.foxglove_view import (  # noqa: E402,F401
    CELL_FRAME,
    FRAME_TRANSFORMS,
    SCENE_UPDATE,
    CellBodies,
    body_frame,
    closest_scene,
    frame_transforms_schema,
    pose_row,
    scene_update_schema,
    viz_bodies_topic,
    viz_topic,
    viz_transforms_topic,
)


# ----------------------------------------------------------------------------- writing

# Every sample is checked against its type, but without decode()'s walk for non-finite numbers,
# which is ~85% of decode's cost (6.7 of 7.5 us a JointState): a recorder keeps bytes, it acts on no value.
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
    if msg.schema_version != SCHEMA_VERSION:
        raise ProtocolError(f"{cls.__name__}: unknown schema_version {msg.schema_version} (this build speaks {SCHEMA_VERSION})")
    return msg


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
    message's ``stamp_ns`` (else the receive time). Time is always an argument.

    :param stream: a binary stream opened for writing (the file stays readable up to the last flush).
    :param flush_interval_ns: longest a received sample may wait in memory before it is on the stream.
    :param viz: ``(d_min, d_max)`` of the cell's policy to add a 3D view of each Closest (see closest_scene), or None.
    :param bodies: the cell, to add its bodies: their meshes once on viz_bodies_topic, their frames every
        joint cycle on viz_transforms_topic (see CellBodies); or None.
    """

    def __init__(self, stream: IO[bytes], *, chunk_size: int = CHUNK_SIZE, flush_interval_ns: int = FLUSH_INTERVAL_NS,
                 library: str | None = None, viz: tuple[float, float] | None = None, bodies=None):
        self._stream = stream
        self.viz = viz  # (d_min, d_max): also write a foxglove.SceneUpdate of each Closest on viz_topic(cell)
        self.bodies = CellBodies(bodies) if bodies is not None else None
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
                stamp = msg.stamp_ns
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
                self._add_frames(msg, log_ns)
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
        summary = {"messages": str(self.total), "stopped_ns": str(now_ns)}
        summary.update({f"kind.{k}": str(v) for k, v in sorted(self.counts.items())})
        summary.update({f"raw.{k}": str(v) for k, v in sorted(self.raw.items())})
        self._w.add_metadata(META_SUMMARY, summary)
        self._w.finish()
        self._stream.flush()

    def summary_line(self) -> str:
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(self.counts.items())) or "none"
        raw = f"; raw: {self.raw['unknown']} unknown-key, {self.raw['undecodable']} undecodable" if self.raw else ""
        return f"{self.total} messages ({kinds}){raw}"


# ----------------------------------------------------------------------------- reading


class TraceError(Exception):
    """A file that is not a readable MCAP trace at all (not merely cut short)."""


@dataclass
class TraceInfo:
    """Everything but the messages: header, schemas, channels, metadata, attachments, counts, and whether the file is whole."""

    path: str
    complete: bool = False  # footer present: finished cleanly
    stop_reason: str = ""  # why a cut file's reading stopped
    profile: str = ""
    library: str = ""
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: list[Attachment] = field(default_factory=list)
    message_count: int = 0
    topic_counts: Counter = field(default_factory=Counter)
    first_log_ns: int | None = None
    last_log_ns: int | None = None

    @property
    def cell_text(self) -> str | None:
        """The cell YAML the run used (its attachment), or None."""
        name = self.metadata.get(META_CELL, {}).get("cell_attachment")
        for a in self.attachments:
            if a.name == name or (name is None and a.media_type == CELL_MEDIA_TYPE):
                return a.data.decode("utf-8", "replace")
        return None

    @property
    def cell_name(self) -> str | None:
        return self.metadata.get(META_CELL, {}).get("cell")


class _Scan:
    """Walks an MCAP file record by record, stopping quietly at the first incomplete or corrupt record."""

    def __init__(self, f: IO[bytes]):
        self.f = f
        self.complete = False
        self.stop_reason = ""
        if f.read(len(MAGIC)) != MAGIC:
            raise TraceError("not an MCAP file (bad magic)")

    def records(self, skip_attachments: bool = False) -> Iterator[object]:
        data_end = False
        while True:
            head = self.f.read(9)
            if len(head) < 9:
                self.stop_reason = "file ends without a footer" if not head else "file ends inside a record header"
                return
            opcode, length = struct.unpack("<BQ", head)
            if length > _RECORD_LIMIT:
                self.stop_reason = f"corrupt record (opcode {opcode}, length {length})"
                return
            if skip_attachments and opcode == Opcode.ATTACHMENT:
                here = self.f.tell()
                if self.f.seek(0, io.SEEK_END) < here + length:
                    self.stop_reason = "file ends inside a record"
                    return
                self.f.seek(here + length)
                continue
            body = self.f.read(length)
            if len(body) < length:
                self.stop_reason = "file ends inside a record"
                return
            if data_end and opcode != Opcode.FOOTER:
                continue  # the summary section repeats what the data section held
            try:
                yield from self._parse(opcode, body)
            except (McapError, ValueError, struct.error, UnicodeDecodeError) as exc:
                # zstd errors are ValueErrors; a torn chunk with an intact length is still a stop
                self.stop_reason = f"unreadable record (opcode {opcode}): {exc}"
                return
            if opcode == Opcode.DATA_END:
                data_end = True
            elif opcode == Opcode.FOOTER:
                self.complete = self.f.read(len(MAGIC)) == MAGIC
                self.stop_reason = "" if self.complete else "file ends inside the closing magic"
                return

    @staticmethod
    def _parse(opcode: int, body: bytes) -> Iterator[object]:
        s = ReadDataStream(io.BytesIO(body))
        if opcode == Opcode.CHUNK:
            # Parse the whole chunk before yielding any of it: a bad chunk yields nothing.
            yield from breakup_chunk(Chunk.read(s), validate_crc=True)
        elif opcode == Opcode.MESSAGE:
            yield Message.read(s, len(body))
        elif opcode == Opcode.SCHEMA:
            yield Schema.read(s)
        elif opcode == Opcode.CHANNEL:
            yield Channel.read(s)
        elif opcode == Opcode.METADATA:
            yield Metadata.read(s)
        elif opcode == Opcode.ATTACHMENT:
            yield Attachment.read(s)
        elif opcode == Opcode.HEADER:
            yield Header.read(s)
        elif opcode == Opcode.DATA_END:
            yield DataEnd.read(s)
        elif opcode == Opcode.FOOTER:
            yield Footer.read(s)


def _open(source) -> tuple[IO[bytes], bool]:
    if hasattr(source, "read"):
        return source, False
    try:
        return open(source, "rb"), True
    except OSError as exc:
        raise TraceError(f"cannot open {source}: {exc.strerror or exc}") from None


def read_messages(source, topics: Iterable[str] | None = None) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """Yield ``(schema, channel, message)`` for every message of an MCAP file, in file order.

    Works on finished files and on files cut short (kill -9, full disk): it yields everything
    up to the last complete chunk and stops there without raising. A cellguard recording is
    written by one thread with a monotonic clock, so file order is log-time order.

    :param source: a path or a binary stream positioned at the start of the file.
    :param topics: if given, only messages on these topics.
    :raises TraceError: when the source is not an MCAP file at all.
    """
    f, close = _open(source)
    try:
        wanted = set(topics) if topics is not None else None
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        for rec in _Scan(f).records(skip_attachments=True):
            if isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is None or (wanted is not None and ch.topic not in wanted):
                    continue
                yield schemas.get(ch.schema_id), ch, rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Schema):
                schemas[rec.id] = rec
    finally:
        if close:
            f.close()


def read_info(source) -> TraceInfo:
    """Scan a (possibly cut) MCAP file for everything but the message payloads."""
    f, close = _open(source)
    info = TraceInfo(path=str(getattr(source, "name", source)))
    try:
        scan = _Scan(f)
        for rec in scan.records():
            if isinstance(rec, Message):
                info.message_count += 1
                ch = info.channels.get(rec.channel_id)
                if ch is not None:
                    info.topic_counts[ch.topic] += 1
                if info.first_log_ns is None or rec.log_time < info.first_log_ns:
                    info.first_log_ns = rec.log_time
                if info.last_log_ns is None or rec.log_time > info.last_log_ns:
                    info.last_log_ns = rec.log_time
            elif isinstance(rec, Channel):
                info.channels[rec.id] = rec
            elif isinstance(rec, Schema):
                info.schemas[rec.id] = rec
            elif isinstance(rec, Metadata):
                info.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Attachment):
                info.attachments.append(rec)
            elif isinstance(rec, Header):
                info.profile, info.library = rec.profile, rec.library
        info.complete = scan.complete
        info.stop_reason = scan.stop_reason
    finally:
        if close:
            f.close()
    return info


# ----------------------------------------------------------------------------- logging


def read_channels(source) -> dict[int, Channel]:
    """The channels of a trace: from the summary when the file is whole (fast), else by scanning what is there."""
    f, close = _open(source)
    try:
        if f.seekable():
            f.seek(0, io.SEEK_END)
            size = f.tell()
            if size >= 2 * len(MAGIC):
                f.seek(size - len(MAGIC))
                if f.read(len(MAGIC)) == MAGIC:
                    from mcap.reader import SeekingReader

                    try:
                        f.seek(0)
                        summary = SeekingReader(f).get_summary()
                    except (McapError, ValueError, struct.error):
                        summary = None
                    if summary is not None and summary.channels:
                        return dict(summary.channels)
            f.seek(0)
        channels: dict[int, Channel] = {}
        for rec in _Scan(f).records(skip_attachments=True):
            if isinstance(rec, Channel):
                channels[rec.id] = rec
        return channels
    finally:
        if close:
            f.close()
