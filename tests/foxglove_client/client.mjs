// An independent Foxglove WebSocket client for the live view's tests: Foxglove's own protocol
// library (@foxglove/ws-protocol), protobufjs for the channels' protobuf schemas, no Python.
//
//   node client.mjs ws://127.0.0.1:8765 '{"watch_s": 3, "calls": [{"service": "/clutch", "request": {"engaged": false}}]}'
//
// Subscribes to every channel the server advertises (or `subscribe`: a list of topics), decodes
// every message by its channel's schema (protobuf: the FileDescriptorSet; json: JSON.parse), then
// calls the services in order, each awaited, and prints one JSON summary: per channel its schema,
// message count, decode errors and the frames it references (FrameTransforms' child frames,
// SceneUpdate entities' frame_id, and the states their metadata gave); every call's answer or failure.
import wsProtocol from "@foxglove/ws-protocol";
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;

const [url, planText] = process.argv.slice(2);
const plan = JSON.parse(planText ?? "{}");
const watchMs = (plan.watch_s ?? 2) * 1000;
// The Foxglove SDK's server speaks "foxglove.sdk.v1", the same protocol as ws-protocol's
// "foxglove.websocket.v1" under a new name; the client (>= 0.7.5) leaves the name to the socket.
const ws = new WebSocket(url, ["foxglove.sdk.v1"]);
const client = new FoxgloveClient({ ws });

const channels = new Map(); // id -> {topic, encoding, schemaName, decode, count, errors, frames}
const bySubscription = new Map();
const services = new Map(); // name -> service
const pending = new Map(); // callId -> resolve
let serverInfo = null;

function decoderFor(ch) {
  if (ch.encoding === "json") {
    const text = new TextDecoder();
    return (bytes) => JSON.parse(text.decode(bytes));
  }
  if (ch.encoding === "protobuf") {
    const set = descriptor.FileDescriptorSet.decode(Buffer.from(ch.schema, "base64"));
    const type = protobuf.Root.fromDescriptor(set).lookupType(ch.schemaName);
    return (bytes) => type.toObject(type.decode(bytes), { longs: Number, defaults: true });
  }
  throw new Error(`unknown encoding ${ch.encoding}`);
}

function framesOf(schemaName, msg) {
  if (schemaName === "foxglove.FrameTransforms") return msg.transforms.map((t) => ({ parent: t.parent_frame_id ?? t.parentFrameId, child: t.child_frame_id ?? t.childFrameId }));
  if (schemaName === "foxglove.SceneUpdate") {
    return msg.entities.map((e) => ({ entity: e.frame_id ?? e.frameId, id: e.id, state: e.metadata.find((m) => m.key === "state")?.value }));
  }
  return [];
}

client.on("serverInfo", (info) => { serverInfo = info; });
client.on("advertise", (list) => {
  for (const ch of list) {
    const entry = { topic: ch.topic, encoding: ch.encoding, schemaName: ch.schemaName, count: 0, errors: 0,
      bytes: 0, frames: new Set(), states: {}, parents: new Set(), children: new Set(), last: null };
    try { entry.decode = decoderFor(ch); } catch (e) { entry.schemaError = String(e); }
    channels.set(ch.id, entry);
    if (plan.subscribe === undefined || plan.subscribe.includes(ch.topic)) {
      bySubscription.set(client.subscribe(ch.id), entry);
    }
  }
});
client.on("advertiseServices", (list) => { for (const s of list) services.set(s.name, s); });
client.on("message", ({ subscriptionId, data }) => {
  const entry = bySubscription.get(subscriptionId);
  if (!entry) return;
  entry.count += 1;
  entry.bytes += data.byteLength;
  try {
    const msg = entry.decode(new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
    for (const f of framesOf(entry.schemaName, msg)) {
      if (f.entity !== undefined) entry.frames.add(f.entity);
      if (f.state !== undefined) (entry.states[f.id] ??= new Set()).add(f.state);
      if (f.child !== undefined) { entry.children.add(f.child); entry.parents.add(f.parent); }
    }
    if (plan.keep_last) entry.last = msg;
  } catch (e) {
    entry.errors += 1;
    entry.firstError ??= String(e);
  }
});
client.on("serviceCallResponse", ({ callId, encoding, data }) => {
  const text = new TextDecoder().decode(new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
  pending.get(callId)?.({ ok: true, encoding, response: encoding === "json" ? JSON.parse(text) : text });
});
client.on("serviceCallFailure", ({ callId, message }) => { pending.get(callId)?.({ ok: false, message }); });

const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
let callId = 0;
async function call(name, request, timeoutMs) {
  const service = services.get(name);
  if (!service) return { ok: false, message: `no service ${name}` };
  const id = ++callId;
  const t0 = performance.now();
  const answer = new Promise((resolve) => pending.set(id, resolve));
  const payload = typeof request === "string" ? request : JSON.stringify(request ?? {});
  client.sendServiceCallRequest({ serviceId: service.id, callId: id, encoding: "json",
    data: new TextEncoder().encode(payload) });
  const result = await Promise.race([answer, sleep(timeoutMs).then(() => ({ ok: false, message: "timeout" }))]);
  return { service: name, ms: performance.now() - t0, ...result };
}

const opened = await Promise.race([new Promise((r) => ws.on("open", () => r(true))), sleep(10000).then(() => false)]);
if (!opened) { console.log(JSON.stringify({ error: "could not connect" })); process.exit(1); }
if (plan.hostile === "stall") {
  // subscribes to everything (on advertise), then never reads again: the server's queue for it fills
  await sleep(500);
  ws._socket.pause();
} else if (plan.hostile === "garbage") {
  // what no client should send: binary junk, text that is not JSON, unknown ops, bad ids, a huge list
  const junk = [Buffer.from([0xff, 0x00, 0x13, 0x37]), "{not json", JSON.stringify({ op: "no-such-op" }),
    JSON.stringify({ op: "subscribe", subscriptions: [{ id: 1, channelId: 999999 }] }),
    JSON.stringify({ op: "subscribe", subscriptions: Array.from({ length: 5000 }, (_, i) => ({ id: 1e6 + i, channelId: i })) }),
    JSON.stringify({ op: "unsubscribe", subscriptionIds: [-1, "x"] }), Buffer.alloc(1 << 20, 7),
    JSON.stringify({ op: "advertise", channels: [{ id: 1, topic: "/x", encoding: "json", schemaName: "x" }] })];
  for (let i = 0; i < (plan.garbage_rounds ?? 20); i++) {
    for (const j of junk) { try { ws.send(j); } catch (e) { /* the server may have hung up: fine */ } }
    await sleep(20);
  }
}
await sleep(watchMs);
const calls = [];
for (const c of plan.calls ?? []) {
  calls.push(await call(c.service, c.request, (c.timeout_s ?? 5) * 1000));
  if (c.then_wait_s) await sleep(c.then_wait_s * 1000);
}
const out = {
  serverInfo,
  services: [...services.values()].map((s) => ({ name: s.name, type: s.type, request: s.request?.schemaName, response: s.response?.schemaName })),
  channels: [...channels.values()].map((e) => ({ topic: e.topic, encoding: e.encoding, schemaName: e.schemaName, count: e.count,
    bytes: e.bytes, errors: e.errors, firstError: e.firstError, schemaError: e.schemaError, frames: [...e.frames], states: Object.fromEntries(Object.entries(e.states).map(([k, v]) => [k, [...v]])),
    parents: [...e.parents], children: [...e.children], last: e.last })),
  calls,
};
console.log(JSON.stringify(out));
client.close();
process.exit(0);
