// A Foxglove WebSocket client that is not this project's code: @foxglove/ws-protocol's FoxgloveClient
// over the `ws` package, under Node. hil_tests/test_live_views.py runs it against `exhil foxglove`.
//
//   node foxglove_client.mjs --url ws://127.0.0.1:PORT --machine bench --out result.json
//                            [--timeout 120] [--stall] [--late S] [--ready FILE]
//
// It subscribes to every channel the server advertises (also those advertised later), checks each
// schema (a JSON Schema: every message of the channel against it; protobuf: the schema decodes as a
// FileDescriptorSet that names the channel's type, and every message decodes with it), and from the
// joints' messages recomputes RMSE per cylinder over the ticks of the last dig cycle (phase 2), as
// exhil_lib.metrics does. The world -> boom transform of each FrameTransforms message is compared with
// the plant's joint angle of the same log time. It stops once the gateway's `end` event has come (and
// 1.5 s more), or at --timeout, and writes what it found as JSON. --stall also opens a second
// connection that subscribes to everything and then never reads (its socket paused): a stalled viewer.
// --late S opens a third one S s into the run: a viewer that joins late (what it gets, how soon).
import fs from "node:fs";
import pkg from "@foxglove/ws-protocol";
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";
import WebSocket from "ws";

const { FoxgloveClient } = pkg;
const SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"];   // foxglove-sdk 0.30 accepts only the first

const args = Object.fromEntries(process.argv.slice(2).reduce((acc, a, i, all) => {
  if (a.startsWith("--")) acc.push([a.slice(2), all[i + 1] && !all[i + 1].startsWith("--") ? all[i + 1] : true]);
  return acc;
}, []));
const url = args.url;
const machine = args.machine ?? "bench";
const timeoutS = Number(args.timeout ?? 120);
const prefix = `excavator/${machine}`;

const channels = new Map();        // id -> {channel, messages, invalid, problems, decode}
const bySub = new Map();           // subscription id -> channel id
const joints = [];                 // [tick, phase, cycle_seq, error[3]]
const plantAngles = new Map();     // log time (ns, string) -> joint_angle[0]
const tfChecks = { compared: 0, worst: 0, unmatched: 0 };
const arrivals = { scene: [], tf: [], joints: [] };
let endSeenAt = null;
let errors = [];

function typeOk(value, type) {
  const types = Array.isArray(type) ? type : [type];
  return types.some((t) => {
    if (t === "null") return value === null;
    if (t === "number") return typeof value === "number";
    if (t === "integer") return Number.isInteger(value);
    if (t === "string") return typeof value === "string";
    if (t === "boolean") return typeof value === "boolean";
    if (t === "array") return Array.isArray(value);
    if (t === "object") return value !== null && typeof value === "object" && !Array.isArray(value);
    return true;
  });
}

// a JSON Schema's checks that this project's schemas use: type, properties, required, items, min/maxItems
function validate(value, sch, path = "") {
  const problems = [];
  if (sch.type !== undefined && !typeOk(value, sch.type)) return [`${path || "message"}: ${JSON.stringify(value)?.slice(0, 40)} is not ${sch.type}`];
  if (sch.required) for (const k of sch.required) if (!(k in value)) problems.push(`${path}.${k} missing`);
  if (sch.properties && value && typeof value === "object")
    for (const [k, sub] of Object.entries(sch.properties)) if (k in value) problems.push(...validate(value[k], sub, `${path}.${k}`));
  if (Array.isArray(value)) {
    if (sch.minItems !== undefined && value.length < sch.minItems) problems.push(`${path}: ${value.length} items < ${sch.minItems}`);
    if (sch.maxItems !== undefined && value.length > sch.maxItems) problems.push(`${path}: ${value.length} items > ${sch.maxItems}`);
    if (sch.items) value.forEach((v, i) => problems.push(...validate(v, sch.items, `${path}[${i}]`)));
  }
  return problems;
}

function prepare(ch) {
  const entry = { channel: ch, messages: 0, invalid: 0, problems: [], schemaProblems: [], decode: null, firstAt: null };
  try {
    if (ch.schemaEncoding === "jsonschema") {
      const sch = JSON.parse(ch.schema);
      if (sch.type !== "object" || typeof sch.title !== "string") entry.schemaProblems.push("not an object schema with a title");
      if (sch.title !== ch.schemaName) entry.schemaProblems.push(`title ${sch.title} is not the schema name ${ch.schemaName}`);
      entry.decode = (bytes) => {
        const msg = JSON.parse(new TextDecoder().decode(bytes));
        return { msg, problems: validate(msg, sch) };
      };
      entry.jsonSchema = sch;
    } else if (ch.schemaEncoding === "protobuf") {
      const fds = descriptor.FileDescriptorSet.decode(Buffer.from(ch.schema, "base64"));
      const root = protobuf.Root.fromDescriptor(fds);
      const type = root.lookupType(ch.schemaName);
      entry.decode = (bytes) => ({ msg: type.toObject(type.decode(bytes), { longs: String, defaults: true }), problems: [] });
    } else {
      entry.schemaProblems.push(`unknown schema encoding ${ch.schemaEncoding}`);
    }
  } catch (e) {
    entry.schemaProblems.push(`schema does not parse: ${e.message}`);
  }
  return entry;
}

function onMessage({ subscriptionId, timestamp, data }) {
  const entry = channels.get(bySub.get(subscriptionId));
  if (!entry) return;
  entry.messages += 1;
  const now = performance.now();
  if (entry.firstAt === null) entry.firstAt = now;
  let decoded;
  try {
    decoded = entry.decode(new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
  } catch (e) {
    entry.invalid += 1;
    if (entry.problems.length < 5) entry.problems.push(`does not decode: ${e.message}`);
    return;
  }
  if (decoded.problems.length) {
    entry.invalid += 1;
    if (entry.problems.length < 5) entry.problems.push(...decoded.problems.slice(0, 3));
  }
  const topic = entry.channel.topic;
  const m = decoded.msg;
  if (topic === `${prefix}/gateway/joints`) {
    joints.push([m.tick, m.phase, m.cycle_seq, m.error, m.t]);
    arrivals.joints.push(now);
  } else if (topic === `${prefix}/plant/state`) {
    plantAngles.set(timestamp.toString(), m.joint_angle[0]);
  } else if (topic === `${prefix}/view/tf`) {
    arrivals.tf.push(now);
    const boom = m.transforms.find((t) => (t.child_frame_id ?? t.childFrameId) === "boom");
    const theta = plantAngles.get(timestamp.toString());
    if (boom && theta !== undefined) {
      const angle = -2 * Math.asin(boom.rotation.y);
      tfChecks.compared += 1;
      tfChecks.worst = Math.max(tfChecks.worst, Math.abs(angle - theta));
    } else {
      tfChecks.unmatched += 1;
    }
  } else if (topic === `${prefix}/view/scene`) {
    arrivals.scene.push(now);
    entry.entities = m.entities.map((e) => e.id);
  } else if (topic === `${prefix}/gateway/events` && m.kind === "end") {
    endSeenAt = now;
  }
}

function connect(onOpen) {
  const ws = new WebSocket(url, SUBPROTOCOLS);
  const client = new FoxgloveClient({ ws });
  client.on("error", (e) => errors.push(String(e?.message ?? e)));
  client.on("open", () => onOpen?.(ws, client));
  return { ws, client };
}

const { client } = connect();
client.on("advertise", (list) => {
  for (const ch of list) {
    if (channels.has(ch.id)) continue;
    channels.set(ch.id, prepare(ch));
    bySub.set(client.subscribe(ch.id), ch.id);
  }
});
client.on("message", onMessage);

let stalled = null;
if (args.stall) {
  stalled = { subscribed: 0, opened: false };
  const s = connect((ws) => { stalled.opened = true; });
  s.client.on("advertise", (list) => {
    for (const ch of list) { s.client.subscribe(ch.id); stalled.subscribed += 1; }
    // subscribed to what is there: from now on read nothing (the server's queue for it fills)
    setTimeout(() => { try { s.ws._socket?.pause(); stalled.paused = true; } catch (e) { errors.push(String(e)); } }, 200);
  });
}

// --late S: a third viewer joins S s after the gateway's first tick; what it gets first on each state
// channel, and how soon after it subscribed (the bridge logs a state channel's last message again)
let late = null;
if (args.late) {
  late = { joinedAfterS: Number(args.late), firstMs: {}, subscribedAt: null };
  const waitForRun = setInterval(() => {
    if (joints.length === 0) return;
    clearInterval(waitForRun);
    setTimeout(() => {
      const l = connect();
      const subs = new Map();
      l.client.on("advertise", (list) => {
        late.subscribedAt = performance.now();
        for (const ch of list) subs.set(l.client.subscribe(ch.id), ch.topic);
      });
      l.client.on("message", ({ subscriptionId }) => {
        const topic = subs.get(subscriptionId);
        if (topic !== undefined && !(topic in late.firstMs)) late.firstMs[topic] = performance.now() - late.subscribedAt;
      });
    }, late.joinedAfterS * 1000);
  }, 50);
}

if (args.ready) client.on("open", () => fs.writeFileSync(args.ready, "ready\n"));

function rate(times) {
  if (times.length < 2) return 0;
  return (times.length - 1) / ((times[times.length - 1] - times[0]) / 1000);
}

function finish(why) {
  joints.sort((a, b) => a[0] - b[0]);
  let gaps = 0, duplicates = 0, largestGap = 0;
  for (let i = 1; i < joints.length; i++) {
    const d = joints[i][0] - joints[i - 1][0];
    if (d === 0) duplicates += 1;
    else if (d > 1) { gaps += 1; largestGap = Math.max(largestGap, d - 1); }
  }
  // the last dig cycle: the last run of phase 2 with one cycle sequence
  let end = joints.length - 1;
  while (end >= 0 && joints[end][1] !== 2) end--;
  let start = end;
  while (start > 0 && joints[start - 1][1] === 2 && joints[start - 1][2] === joints[end][2] && joints[start][0] - joints[start - 1][0] === 1) start--;
  const rmse = [0, 0, 0];
  const n = end >= 0 ? end - start + 1 : 0;
  for (let i = start; n && i <= end; i++) for (let j = 0; j < 3; j++) rmse[j] += (joints[i][3][j] * 1000) ** 2;
  for (let j = 0; j < 3; j++) rmse[j] = n ? Math.sqrt(rmse[j] / n) : null;
  // ten seconds of the cycle: their ticks in order, none missing
  const out = {
    why,
    errors,
    channels: [...channels.values()].map((e) => ({
      topic: e.channel.topic, encoding: e.channel.encoding, schemaName: e.channel.schemaName,
      schemaEncoding: e.channel.schemaEncoding, schemaProblems: e.schemaProblems, messages: e.messages,
      invalid: e.invalid, problems: e.problems, properties: e.jsonSchema ? Object.keys(e.jsonSchema.properties ?? {}) : null,
      entities: e.entities ?? null,
    })),
    joints: { rows: joints.length, first_tick: joints[0]?.[0] ?? null, last_tick: joints.at(-1)?.[0] ?? null,
      first_t: joints[0]?.[4] ?? null, last_t: joints.at(-1)?.[4] ?? null,
      gaps, largest_gap: largestGap, duplicates, cycle_rows: n,
      cycle_first_tick: n ? joints[start][0] : null, cycle_last_tick: n ? joints[end][0] : null,
      rmse_mm: rmse, average_rmse_mm: n ? (rmse[0] + rmse[1] + rmse[2]) / 3 : null },
    rates_per_s: { joints: rate(arrivals.joints), tf: rate(arrivals.tf), scene: rate(arrivals.scene) },
    tf_vs_plant: tfChecks,
    stalled,
    late,
  };
  fs.writeFileSync(args.out, JSON.stringify(out, null, 1));
  process.exit(0);
}

const started = performance.now();
const timer = setInterval(() => {
  if (endSeenAt !== null && performance.now() - endSeenAt > 1500) { clearInterval(timer); finish("end"); }
  else if (performance.now() - started > timeoutS * 1000) { clearInterval(timer); finish("timeout"); }
}, 100);
process.on("SIGTERM", () => finish("sigterm"));
