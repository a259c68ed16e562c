// Test client of the pbc_formation Foxglove server, built on Foxglove's own npm libraries
// (@foxglove/ws-protocol with ws, @foxglove/rosmsg, @foxglove/rosmsg2-serialization).
//
//   node client.js '<plan JSON>'     (NODE_PATH = the node_modules of package-lock.json)
//
// Plan: {url, expectTopics: [...], decode: [...], minMessages, timeoutMs, holdMs,
//        set: [{name, value}, ...], subscribe: [...] (optional: only these topics)}. Connects offering both subprotocols (foxglove-sdk 0.30
// accepts foxglove.sdk.v1 only, this client's library names foxglove.websocket.v1), waits for
// the expected topics to be advertised, subscribes to every channel, decodes minMessages of
// each `decode` topic with the advertised ros2msg schema (and keeps the last one), lists the parameters, applies each
// `set` (reply, statuses, readback), stays subscribed holdMs more, and prints one JSON
// report on stdout. Every wait is bounded by timeoutMs; a failed wait ends the run with the
// report so far and `error` set (exit status 1).
'use strict';

const { FoxgloveClient } = require('@foxglove/ws-protocol');
const { parse } = require('@foxglove/rosmsg');
const { MessageReader } = require('@foxglove/rosmsg2-serialization');
const WebSocket = require('ws');

const plan = JSON.parse(process.argv[2]);
const timeoutMs = plan.timeoutMs || 20000;
const report = {
  subprotocol: null, serverInfo: null, channels: [], counts: {}, decoded: {},
  parameters: null, sets: [], statuses: [], error: null, last: {},
};
const channels = new Map();     // channel id -> channel
const subscriptions = new Map(); // subscription id -> channel
const readers = new Map();      // topic -> MessageReader
const waiters = [];

function jsonable(key, value) {
  if (typeof value === 'bigint') { return Number(value); }
  if (ArrayBuffer.isView(value)) { return Array.from(value); }
  return value;
}

function finish(code) {
  process.stdout.write(JSON.stringify(report, jsonable) + '\n');
  process.exit(code);
}

function fail(message) {
  report.error = message;
  finish(1);
}

function waitFor(what, predicate) {
  return new Promise((resolve) => {
    const timer = setTimeout(() => fail(`timeout (${timeoutMs} ms) waiting for ${what}`),
      timeoutMs);
    const entry = { predicate, done: () => { clearTimeout(timer); resolve(); } };
    if (predicate()) { entry.done(); return; }
    waiters.push(entry);
  });
}

function poke() {
  for (let i = waiters.length - 1; i >= 0; i--) {
    if (waiters[i].predicate()) { waiters.splice(i, 1)[0].done(); }
  }
}

const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

const ws = new WebSocket(plan.url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL, 'foxglove.sdk.v1']);
const client = new FoxgloveClient({ ws });
const replies = new Map();      // request id -> parameters

client.on('error', (err) => fail(`client error: ${err && err.message}`));
client.on('close', () => { if (report.error === null && !report.closing) { fail('closed'); } });
client.on('open', () => { report.subprotocol = ws.protocol; poke(); });
client.on('serverInfo', (info) => {
  report.serverInfo = { name: info.name, capabilities: info.capabilities };
  poke();
});
client.on('status', (status) => { report.statuses.push(status); poke(); });
client.on('advertise', (list) => {
  for (const ch of list) {
    channels.set(ch.id, ch);
    report.channels.push({ topic: ch.topic, encoding: ch.encoding, schemaName: ch.schemaName,
      schemaEncoding: ch.schemaEncoding });
  }
  poke();
});
client.on('parameterValues', (event) => { replies.set(event.id, event.parameters); poke(); });
client.on('message', ({ subscriptionId, data }) => {
  const ch = subscriptions.get(subscriptionId);
  if (!ch) { return; }
  report.counts[ch.topic] = (report.counts[ch.topic] || 0) + 1;
  const reader = readers.get(ch.topic);
  if (reader) {
    let entry;
    try {
      const value = reader.readMessage(new Uint8Array(data.buffer, data.byteOffset,
        data.byteLength));
      const read = reader.lastReadByteLength();
      const tail = Buffer.from(data.buffer, data.byteOffset + read, data.byteLength - read);
      entry = { bytes: data.byteLength, read, trailing: reader.lastReadHadTrailingBytes(),
        tail: tail.toString('hex'), value };
    } catch (err) {
      entry = { bytes: data.byteLength, error: String(err) };
    }
    const list = report.decoded[ch.topic];
    if (list.length < plan.minMessages) { list.push(entry); }
    report.last[ch.topic] = entry;
  }
  poke();
});

async function request(id, send) {
  send();
  await waitFor(`parameterValues ${id}`, () => replies.has(id));
  return replies.get(id);
}

async function main() {
  await waitFor('serverInfo', () => report.serverInfo !== null);
  const topics = () => new Set([...channels.values()].map((c) => c.topic));
  await waitFor(`advertisement of ${plan.expectTopics}`,
    () => plan.expectTopics.every((t) => topics().has(t)));
  for (const ch of channels.values()) {
    if (plan.subscribe && !plan.subscribe.includes(ch.topic)) { continue; }
    if (plan.decode.includes(ch.topic)) {
      readers.set(ch.topic, new MessageReader(parse(ch.schema, { ros2: true })));
      report.decoded[ch.topic] = [];
    }
    subscriptions.set(client.subscribe(ch.id), ch);
  }
  await waitFor(`${plan.minMessages} messages of ${plan.decode}`,
    () => plan.decode.every((t) => (report.decoded[t] || []).length >= plan.minMessages));
  if (plan.parameters !== false) {
    report.parameters = await request('list', () => client.getParameters([], 'list'));
  }
  let n = 0;
  for (const item of plan.set || []) {
    const id = `set${n++}`;
    const before = report.statuses.length;
    const reply = await request(id, () => client.setParameters([item], id));
    await sleep(200);    // a status sent with the reply
    const readback = await request(`get${id}`, () => client.getParameters([item.name],
      `get${id}`));
    report.sets.push({ ...item, reply, readback, statuses: report.statuses.slice(before) });
  }
  await sleep(plan.holdMs || 0);
  report.closing = true;
  ws.close();
  finish(0);
}

main().catch((err) => fail(String(err && err.stack)));
