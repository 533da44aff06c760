"""Reading cellguard traces: messages, everything but them, and channels, from whole files and files cut short."""

from __future__ import annotations

import io
import struct
from collections import Counter
from dataclasses import dataclass, field
from typing import IO, Iterable, Iterator

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk

MAGIC = b"\x89MCAP0\r\n"

# Metadata record names and the attachments a trace embeds (written by services.recorder, read back here).
META_CELL = "cellguard"
META_FILES = "cellguard.files"
META_SUMMARY = "cellguard.summary"
CELL_MEDIA_TYPE = "application/yaml"
BUNDLE_ATTACHMENT = "cell-bundle.json"
BUNDLE_MEDIA_TYPE = "application/json"

# Records longer than this are treated as corruption when recovering a cut file.
_RECORD_LIMIT = 1 << 31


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


def trace_cell(path: str, info: TraceInfo | None = None):
    """The cell a trace was recorded with, rebuilt from its bundle attachment (no original files needed); ``info``:
    the trace's read_info when the caller has it already."""
    from services.common.cell import CellError
    from services.common.cellshare import unbundle

    info = info or read_info(path)
    for a in info.attachments:
        if a.name == BUNDLE_ATTACHMENT:
            return unbundle(a.data)
    raise CellError(f"{path}: the trace holds no {BUNDLE_ATTACHMENT} attachment (recorded by an older cellguard?)")
