// Summarise an MCAP with @mcap/core, the TypeScript reader Foxglove is built on, for
// tests/ingest/test_writer.py. Usage: node mcap_ts_summary.mjs NODE_MODULES_DIR FILE.mcap
// Prints one JSON document: header, statistics, channels with their schemas, per-topic
// (log_time, sha256 of data) of every message from the indexed reader (CRCs checked), the
// record counts of a linear pass with the stream reader, metadata and attachments.
import { createHash } from "node:crypto";
import { open, readFile } from "node:fs/promises";
import { createRequire } from "node:module";
import path from "node:path";

const [modulesDir, file] = process.argv.slice(2);
const require = createRequire(path.join(path.resolve(modulesDir), "index.js"));
const { McapIndexedReader, McapStreamReader } = require("@mcap/core");
const zstd = require("@foxglove/wasm-zstd");

await zstd.isLoaded;
const decompressHandlers = {
  zstd: (buffer, size) => new Uint8Array(zstd.decompress(buffer, Number(size))),
};
const sha256 = (bytes) => createHash("sha256").update(bytes).digest("hex");
const text = (bytes) => new TextDecoder("utf-8", { fatal: true }).decode(bytes);

const handle = await open(file, "r");
const readable = {
  size: async () => BigInt((await handle.stat()).size),
  read: async (offset, length) => {
    const buffer = new Uint8Array(Number(length));
    const { bytesRead } = await handle.read(buffer, 0, buffer.length, Number(offset));
    if (bytesRead !== buffer.length) throw new Error(`short read at ${offset}`);
    return buffer;
  },
};
const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });

const channels = {};
const topicOf = new Map();
for (const [id, channel] of reader.channelsById) {
  const schema = reader.schemasById.get(channel.schemaId);
  topicOf.set(id, channel.topic);
  channels[channel.topic] = {
    message_encoding: channel.messageEncoding,
    metadata: Object.fromEntries(channel.metadata),
    schema_name: schema.name,
    schema_encoding: schema.encoding,
    schema_data: text(schema.data),
  };
}
const messages = {};
for await (const m of reader.readMessages({ validateCrcs: true })) {
  (messages[topicOf.get(m.channelId)] ??= []).push([m.logTime.toString(), sha256(m.data)]);
}
const metadata = {};
for await (const record of reader.readMetadata()) {
  metadata[record.name] = Object.fromEntries(record.metadata);
}
const attachments = {};
for await (const a of reader.readAttachments({ validateCrcs: true })) {
  attachments[a.name] = {
    media_type: a.mediaType,
    log_time: a.logTime.toString(),
    create_time: a.createTime.toString(),
    sha256: sha256(a.data),
  };
}
await handle.close();

// The linear path (what a streaming consumer sees), independent of the summary section.
const stream = new McapStreamReader({ decompressHandlers, validateCrcs: true });
stream.append(await readFile(file));
const records = {};
for (let record; (record = stream.nextRecord()); ) {
  records[record.type] = (records[record.type] ?? 0) + 1;
}
if (!stream.done()) throw new Error("the stream reader did not reach a valid footer");

const stats = reader.statistics;
console.log(JSON.stringify({
  header: reader.header,
  statistics: stats && {
    message_count: stats.messageCount.toString(),
    channel_message_counts: Object.fromEntries(
      [...stats.channelMessageCounts].map(([id, n]) => [topicOf.get(id), n.toString()])),
    attachment_count: stats.attachmentCount,
    metadata_count: stats.metadataCount,
  },
  channels,
  messages,
  stream_records: records,
  metadata,
  attachments,
}));
