// Reads an MCAP file with @mcap/core's indexed reader (the standard TypeScript reader) and
// prints one JSON object: header, per-topic message encodings, schema encodings and counts.
// zstd chunks are decompressed with fzstd (pure JavaScript); msgpack messages are decoded
// with @msgpack/msgpack and their "points" and array lengths reported.
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { decode } from "@msgpack/msgpack";
import { decompress } from "fzstd";

const path = process.argv[2];
const handle = await open(path, "r");
const readable = {
  size: async () => BigInt((await handle.stat()).size),
  read: async (offset, length) => {
    const buffer = new Uint8Array(Number(length));
    await handle.read(buffer, 0, Number(length), Number(offset));
    return buffer;
  },
};
const reader = await McapIndexedReader.Initialize({
  readable,
  decompressHandlers: { zstd: (data, size) => decompress(data, new Uint8Array(Number(size))) },
});
const channels = {};
for (const channel of reader.channelsById.values()) {
  const schema = reader.schemasById.get(channel.schemaId);
  channels[channel.topic] = {
    messageEncoding: channel.messageEncoding,
    schemaEncoding: schema ? schema.encoding : null,
    schemaName: schema ? schema.name : null,
    count: 0,
  };
}
const firstJson = {};
const msgpackShapes = {};
for await (const message of reader.readMessages()) {
  const channel = reader.channelsById.get(message.channelId);
  const entry = channels[channel.topic];
  entry.count += 1;
  if (channel.messageEncoding === "json" && !(channel.topic in firstJson)) {
    firstJson[channel.topic] = Object.keys(JSON.parse(new TextDecoder().decode(message.data))).sort();
  }
  if (channel.messageEncoding === "msgpack") {
    const record = decode(message.data);
    (msgpackShapes[channel.topic] ??= []).push({
      points: record.points, t: record.t.length, x: record.x.map((column) => column.length), r: record.r.length,
    });
  }
}
const metadata = [];
for await (const record of reader.readMetadata()) {
  metadata.push(record.name);
}
await handle.close();
console.log(JSON.stringify({
  profile: reader.header.profile,
  library: reader.header.library,
  chunks: reader.chunkIndexes.length,
  compression: [...new Set(reader.chunkIndexes.map((c) => c.compression))],
  channels,
  firstJsonKeys: firstJson,
  msgpackShapes,
  metadata,
}));
