'use strict';
// Reads MCAP files with Foxglove's own TypeScript stack, as Foxglove reads a local file:
// @mcap/core's indexed reader (summary CRC, chunk CRCs on) with @mcap/support's decompressors,
// every message decoded by @foxglove/rosmsg2-serialization from its channel's ros2msg schema
// (parsed by @foxglove/rosmsg). A second, sequential pass with @mcap/core's stream reader
// (chunk CRCs on) parses every record of the file and counts the messages again.
//
//   node read_bag.js FILE.mcap [...]   prints one JSON object per file, one per line:
//   {"file", "messages", "stream_messages", "topics": {topic: {"type", "count"}},
//    "statistics": {topic: count} | null, "error_count", "errors": [first 20],
//    "trailing": {topic: count}, "versions": {package: version}}
// A message counts as an error if it does not decode, and as trailing if the decoder
// stopped before its last byte (lastReadByteLength() < the message length).
const fs = require('fs');
const path = require('path');
const { McapIndexedReader, McapStreamReader } = require('@mcap/core');
const { loadDecompressHandlers } = require('@mcap/support');
const { parse } = require('@foxglove/rosmsg');
const { MessageReader } = require('@foxglove/rosmsg2-serialization');

const MAX_ERRORS = 20;

function versions() {
  const out = {};
  for (const name of ['@mcap/core', '@mcap/support', '@foxglove/rosmsg',
    '@foxglove/rosmsg2-serialization', '@foxglove/cdr']) {
    const dir = path.dirname(require.resolve(name));
    let d = dir;
    while (!fs.existsSync(path.join(d, 'package.json')) ||
           JSON.parse(fs.readFileSync(path.join(d, 'package.json'))).name !== name) {
      d = path.dirname(d);
      if (d === path.dirname(d)) {
        break;
      }
    }
    out[name] = JSON.parse(fs.readFileSync(path.join(d, 'package.json'))).version;
  }
  return out;
}

class FileReadable {
  constructor(fd, size) {
    this.fd = fd;
    this.bytes = BigInt(size);
  }

  async size() {
    return this.bytes;
  }

  async read(offset, length) {
    const buf = Buffer.alloc(Number(length));
    const n = fs.readSync(this.fd, buf, 0, Number(length), Number(offset));
    if (n !== Number(length)) {
      throw new Error(`short read at ${offset}: ${n} of ${length} bytes`);
    }
    return new Uint8Array(buf.buffer, buf.byteOffset, n);
  }
}

async function readFile(file, decompressHandlers) {
  const result = {
    file, messages: 0, stream_messages: 0, topics: {}, statistics: null, error_count: 0,
    errors: [], trailing: {},
  };
  const fail = (text) => {
    result.error_count += 1;
    if (result.errors.length < MAX_ERRORS) {
      result.errors.push(text);
    }
  };
  const fd = fs.openSync(file, 'r');
  try {
    const reader = await McapIndexedReader.Initialize({
      readable: new FileReadable(fd, fs.fstatSync(fd).size), decompressHandlers,
    });
    const decoders = new Map();
    for (const [id, channel] of reader.channelsById) {
      const schema = reader.schemasById.get(channel.schemaId);
      result.topics[channel.topic] = { type: schema ? schema.name : null, count: 0 };
      try {
        if (!schema || schema.encoding !== 'ros2msg' || channel.messageEncoding !== 'cdr') {
          throw new Error(`schema encoding ${schema && schema.encoding}, message encoding ` +
                          `${channel.messageEncoding}`);
        }
        const text = new TextDecoder().decode(schema.data);
        decoders.set(id, new MessageReader(parse(text, { ros2: true })));
      } catch (err) {
        fail(`${channel.topic}: no decoder: ${err.message}`);
      }
    }
    if (reader.statistics) {
      result.statistics = {};
      for (const [id, count] of reader.statistics.channelMessageCounts) {
        result.statistics[reader.channelsById.get(id).topic] = Number(count);
      }
    }
    for await (const msg of reader.readMessages({ validateCrcs: true })) {
      result.messages += 1;
      const topic = reader.channelsById.get(msg.channelId).topic;
      result.topics[topic].count += 1;
      const decoder = decoders.get(msg.channelId);
      if (!decoder) {
        fail(`${topic}: message ${msg.sequence} not decoded (no decoder)`);
        continue;
      }
      try {
        decoder.readMessage(msg.data);
        if (decoder.lastReadByteLength() !== msg.data.byteLength) {
          result.trailing[topic] = (result.trailing[topic] || 0) + 1;
          if (result.trailing[topic] === 1) {
            fail(`${topic}: message ${msg.sequence}: ${msg.data.byteLength} bytes, decoder ` +
                 `read ${decoder.lastReadByteLength()}`);
          }
        }
      } catch (err) {
        fail(`${topic}: message ${msg.sequence}: ${err.message}`);
      }
    }
  } finally {
    fs.closeSync(fd);
  }
  const stream = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  stream.append(fs.readFileSync(file));
  for (let rec; (rec = stream.nextRecord());) {
    if (rec.type === 'Message') {
      result.stream_messages += 1;
    }
  }
  if (!stream.done()) {
    fail(`stream reader: file incomplete (${stream.bytesRemaining()} bytes left)`);
  }
  return result;
}

async function main() {
  const files = process.argv.slice(2);
  if (files.length === 0) {
    process.stderr.write('usage: node read_bag.js FILE.mcap [...]\n');
    return 2;
  }
  const decompressHandlers = await loadDecompressHandlers();
  const ver = versions();
  for (const file of files) {
    let result;
    try {
      result = await readFile(file, decompressHandlers);
    } catch (err) {
      result = { file, error_count: 1, errors: [`reader: ${err.message}`] };
    }
    result.versions = ver;
    process.stdout.write(JSON.stringify(result) + '\n');
  }
  return 0;
}

main().then((code) => { process.exitCode = code; }, (err) => {
  process.stderr.write(`read_bag.js: ${err.stack || err}\n`);
  process.exitCode = 1;
});
