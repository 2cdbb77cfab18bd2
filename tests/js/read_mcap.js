// Reads a twomass run file with the independent TypeScript MCAP reader (@mcap/core), as Foxglove does,
// and prints what it found as JSON: summary, metadata, attachments, and every sample decoded by protobufjs
// from the file's own schema (values as the hex of their float64 bits, so that the comparison is exact).
"use strict";
const fs = require("fs");
const { McapIndexedReader, McapStreamReader } = require("@mcap/core");
const zstd = require("@foxglove/wasm-zstd");
const protobuf = require("protobufjs");
const descriptor = require("protobufjs/ext/descriptor");

function bits(x) {
  const dv = new DataView(new ArrayBuffer(8));
  dv.setFloat64(0, x, true);
  return dv.getBigUint64(0, true).toString(16);
}

(async () => {
  await zstd.isLoaded;
  const decompressHandlers = { zstd: (buf, size) => zstd.decompress(buf, Number(size)) };
  const data = fs.readFileSync(process.argv[2]);
  const readable = {
    size: async () => BigInt(data.length),
    read: async (offset, length) => data.subarray(Number(offset), Number(offset + length)),
  };
  const indexed = await McapIndexedReader.Initialize({ readable, decompressHandlers });
  const out = {
    chunkIndexes: indexed.chunkIndexes.length,
    channels: [...indexed.channelsById.values()].map((c) => ({ topic: c.topic, messageEncoding: c.messageEncoding })),
    schemas: [...indexed.schemasById.values()].map((s) => ({ name: s.name, encoding: s.encoding })),
    messageCount: indexed.statistics ? Number(indexed.statistics.messageCount) : null,
    metadata: {},
    attachments: [],
    samples: {},
    logTimes: [],
    status: [],
  };
  for await (const m of indexed.readMetadata({ name: "run" })) out.metadata = Object.fromEntries(m.metadata);
  for await (const a of indexed.readAttachments()) out.attachments.push(a.name);
  // Foxglove reads a file without chunk indexes sequentially: the stream reader
  const stream = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  stream.append(data);
  const schemas = new Map(), channels = new Map(), types = new Map();
  let rec;
  while ((rec = stream.nextRecord())) {
    if (rec.type === "Schema") schemas.set(rec.id, rec);
    else if (rec.type === "Channel") channels.set(rec.id, rec);
    else if (rec.type === "Message") {
      const ch = channels.get(rec.channelId);
      if (ch.messageEncoding === "protobuf") {
        if (!types.has(ch.schemaId)) {
          const set = descriptor.FileDescriptorSet.decode(schemas.get(ch.schemaId).data);
          types.set(ch.schemaId, protobuf.Root.fromDescriptor(set).lookupType(schemas.get(ch.schemaId).name));
        }
        const msg = types.get(ch.schemaId).decode(rec.data);
        for (const f of types.get(ch.schemaId).fieldsArray) (out.samples[f.name] ??= []).push(bits(msg[f.name]));
        out.logTimes.push(rec.logTime.toString());
      } else if (ch.messageEncoding === "json") {
        out.status.push(JSON.parse(new TextDecoder().decode(rec.data)));
      }
    }
  }
  out.done = stream.done();
  process.stdout.write(JSON.stringify(out));
})().catch((err) => {
  process.stderr.write(String(err && err.stack ? err.stack : err) + "\n");
  process.exit(1);
});
