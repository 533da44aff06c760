// Reads an MCAP trace with @mcap/core, the TypeScript library Foxglove reads traces with, and prints
// what it found as one JSON object: usage `node read_trace.mjs TRACE.mcap`.
//
// Both of its readers: the indexed one (summary, chunk indexes; what Foxglove opens a local file
// with) and the stream one (every record from the start, as for a file without a summary). Chunks
// are zstd, decompressed by @foxglove/wasm-zstd, the decompressor Foxglove itself uses.
import { open, readFile } from "node:fs/promises";

import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import zstd from "@foxglove/wasm-zstd";

const path = process.argv[2];
if (!path) {
  console.error("usage: node read_trace.mjs TRACE.mcap");
  process.exit(2);
}

await zstd.isLoaded;
const decompressHandlers = { zstd: (data, size) => zstd.decompress(data, Number(size)) };

const schemaOf = (schemas, id) => {
  const s = schemas.get(id);
  return s ? { name: s.name, encoding: s.encoding, bytes: s.data.byteLength } : null;
};

// --- indexed reader
const handle = await open(path, "r");
const reader = await McapIndexedReader.Initialize({ readable: new FileHandleReadable(handle), decompressHandlers });
const channels = [];
for (const ch of reader.channelsById.values()) {
  channels.push({
    id: ch.id,
    topic: ch.topic,
    message_encoding: ch.messageEncoding,
    metadata: Object.fromEntries(ch.metadata),
    schema: ch.schemaId === 0 ? null : schemaOf(reader.schemasById, ch.schemaId),
  });
}
const byChannel = new Map(channels.map((c) => [c.id, c]));
const counts = {};
const first = {}; // topic -> the first message's JSON, for the viz topics
let lastLog = -1n;
let ordered = true;
for await (const m of reader.readMessages({ validateCrcs: true })) {
  const ch = byChannel.get(m.channelId);
  counts[ch.topic] = (counts[ch.topic] ?? 0) + 1;
  if (m.logTime < lastLog) ordered = false;
  lastLog = m.logTime;
  if (ch.metadata.kind === "viz" && !(ch.topic in first)) {
    first[ch.topic] = JSON.parse(new TextDecoder().decode(m.data));
  }
}
const statistics = {};
for (const [id, n] of reader.statistics?.channelMessageCounts ?? []) {
  const topic = byChannel.get(id).topic;
  statistics[topic] = (statistics[topic] ?? 0) + Number(n);
}
const metadata = {};
for await (const m of reader.readMetadata()) metadata[m.name] = Object.fromEntries(m.metadata);
const attachments = [];
for await (const a of reader.readAttachments()) attachments.push({ name: a.name, media_type: a.mediaType, bytes: a.data.byteLength });
await handle.close();

// --- stream reader: the same file record by record
const stream = new McapStreamReader({ decompressHandlers, validateCrcs: true });
stream.append(await readFile(path));
const streamSchemas = new Map();
const streamChannels = new Map();
const streamCounts = {};
let footer = false;
for (let rec; (rec = stream.nextRecord()); ) {
  if (rec.type === "Schema") streamSchemas.set(rec.id, rec);
  else if (rec.type === "Channel") streamChannels.set(rec.id, rec);
  else if (rec.type === "Message") {
    const topic = streamChannels.get(rec.channelId).topic;
    streamCounts[topic] = (streamCounts[topic] ?? 0) + 1;
  } else if (rec.type === "Footer") footer = true;
}

console.log(JSON.stringify({
  header: reader.header,
  channels,
  counts,
  statistics,
  log_time_ordered: ordered,
  first_viz: first,
  metadata,
  attachments,
  stream: { counts: streamCounts, channels: streamChannels.size, schemas: streamSchemas.size, footer, done: stream.done() },
}));
