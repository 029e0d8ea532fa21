// An independent MCAP reader for the recorder's tests: TypeScript @mcap/core (no Python).
// usage: node read.mjs FILE...   prints one JSON object per file on stdout:
//   {file, profile, library, chunks, messages, metadata: [names], attachments: [names],
//    channels: [{topic, messageEncoding, schemaName, schemaEncoding, messages, jsonInvalid}]}
// Every message is read through the summary's indexes (so the file must be finished and valid);
// messages of "json" channels are parsed with JSON.parse. Exit 1 if any file cannot be read.
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { decompress } from "fzstd";

const decompressHandlers = { zstd: (buffer, size) => decompress(buffer, new Uint8Array(Number(size))) };

async function readFile(path) {
  const handle = await open(path, "r");
  try {
    const readable = {
      size: async () => BigInt((await handle.stat()).size),
      read: async (offset, size) => {
        const buf = new Uint8Array(Number(size));
        const { bytesRead } = await handle.read(buf, 0, Number(size), Number(offset));
        if (bytesRead !== Number(size)) throw new Error(`short read at ${offset}`);
        return buf;
      },
    };
    const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
    const channels = new Map();
    for (const [id, ch] of reader.channelsById) {
      const schema = reader.schemasById.get(ch.schemaId);
      channels.set(id, {
        topic: ch.topic, messageEncoding: ch.messageEncoding,
        schemaName: schema ? schema.name : null, schemaEncoding: schema ? schema.encoding : null,
        messages: 0, jsonInvalid: 0,
      });
    }
    const text = new TextDecoder("utf-8", { fatal: true });
    let messages = 0;
    for await (const msg of reader.readMessages()) {
      const ch = channels.get(msg.channelId);
      ch.messages += 1;
      messages += 1;
      if (ch.messageEncoding === "json") {
        try { JSON.parse(text.decode(msg.data)); } catch { ch.jsonInvalid += 1; }
      }
    }
    const metadata = [...reader.metadataIndexes].map((m) => m.name);
    const attachments = [...reader.attachmentIndexes].map((a) => a.name);
    return {
      file: path, profile: reader.header.profile, library: reader.header.library,
      chunks: reader.chunkIndexes.length, messages, metadata, attachments,
      channels: [...channels.values()],
    };
  } finally {
    await handle.close();
  }
}

let failed = false;
for (const path of process.argv.slice(2)) {
  try {
    console.log(JSON.stringify(await readFile(path)));
  } catch (err) {
    failed = true;
    console.log(JSON.stringify({ file: path, error: String(err && err.message ? err.message : err) }));
  }
}
process.exit(failed ? 1 : 0);
