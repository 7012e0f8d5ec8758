// The test client of tests/foxglove.rs: a client the project did not write
// (@foxglove/ws-protocol's FoxgloveClient over the `ws` package), decoding /msm/sample with
// the schema the bridge advertises (@foxglove/rosmsg + @foxglove/rosmsg-serialization).
//
//   node client.js URL SUBPROTOCOL SECONDS OUT.jsonl [SET_PARAM_JSON]
//
// Writes one JSON line per decoded sample to OUT.jsonl and prints one JSON summary line on
// stdout: the subprotocol the server answered, the advertised channels, the sample count,
// the last /msm/status message, the events seen, and, with SET_PARAM_JSON
// ({"name":..., "value":...}), the server's status messages and parameter values after
// a setParameters of it.
"use strict";

const fs = require("fs");
const WebSocket = require("ws");
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const { parse: parseMessageDefinition } = require("@foxglove/rosmsg");
const { MessageReader } = require("@foxglove/rosmsg-serialization");

const [url, subprotocol, secondsArg, outPath, setParamArg] = process.argv.slice(2);
const seconds = Number(secondsArg);
if (!url || !subprotocol || !(seconds > 0) || !outPath) {
  console.error("usage: node client.js URL SUBPROTOCOL SECONDS OUT.jsonl [SET_PARAM_JSON]");
  process.exit(2);
}
const setParam = setParamArg ? JSON.parse(setParamArg) : undefined;

const ws = new WebSocket(url, [subprotocol]);
const client = new FoxgloveClient({ ws });
const out = fs.createWriteStream(outPath);
const summary = {
  subprotocol: null,
  serverInfo: null,
  channels: [],
  samples: 0,
  firstSampleAt: null,
  lastSampleAt: null,
  status: null,
  events: [],
  statusMessages: [],
  parameterReplies: [],
  errors: [],
};
const readers = new Map(); // subscription id -> { topic, decode }
let sampleSub = null;

function finish(code) {
  out.end(() => {
    process.stdout.write(JSON.stringify(summary) + "\n");
    process.exit(code);
  });
}

const hardStop = setTimeout(() => {
  summary.errors.push("timed out");
  finish(1);
}, (seconds + 30) * 1000);

ws.on("open", () => {
  summary.subprotocol = ws.protocol;
});
client.on("error", (e) => summary.errors.push(String(e && e.message ? e.message : e)));
client.on("close", () => {
  if (summary.samples === 0) {
    summary.errors.push("closed before any sample");
    clearTimeout(hardStop);
    finish(1);
  }
});
client.on("serverInfo", (info) => {
  summary.serverInfo = info;
});
client.on("status", (s) => summary.statusMessages.push(s));
client.on("parameterValues", (p) => summary.parameterReplies.push(p));

client.on("advertise", (channels) => {
  for (const ch of channels) {
    summary.channels.push({
      id: ch.id,
      topic: ch.topic,
      encoding: ch.encoding,
      schemaName: ch.schemaName,
      schemaEncoding: ch.schemaEncoding,
    });
    let decode;
    if (ch.encoding === "ros1" && ch.schemaEncoding === "ros1msg") {
      const reader = new MessageReader(parseMessageDefinition(ch.schema));
      decode = (data) => reader.readMessage(data);
    } else if (ch.encoding === "json") {
      const text = new TextDecoder();
      decode = (data) => JSON.parse(text.decode(data));
    } else {
      continue;
    }
    const id = client.subscribe(ch.id);
    readers.set(id, { topic: ch.topic, decode });
    if (ch.topic === "/msm/sample") {
      sampleSub = id;
    }
  }
  if (sampleSub === null) {
    summary.errors.push("no /msm/sample channel advertised");
    clearTimeout(hardStop);
    finish(1);
    return;
  }
  setTimeout(afterSampling, seconds * 1000);
});

client.on("message", ({ subscriptionId, timestamp, data }) => {
  const r = readers.get(subscriptionId);
  if (!r) {
    return;
  }
  const view = new Uint8Array(data.buffer, data.byteOffset, data.byteLength);
  const msg = r.decode(view);
  if (r.topic === "/msm/sample") {
    const ts = timestamp.toString();
    summary.samples += 1;
    summary.firstSampleAt ??= ts;
    summary.lastSampleAt = ts;
    out.write(
      JSON.stringify({
        seq: msg.seq.toString(),
        t: msg.t,
        mode: msg.mode,
        reference: msg.reference,
        position: msg.position,
        position_filtered: msg.position_filtered,
        error: msg.error,
        u_ff: msg.u_ff,
        u_pi: msg.u_pi,
        current: msg.current,
        flags: msg.flags,
        wake_latency_us: msg.wake_latency_us,
        cycle_time_us: msg.cycle_time_us,
        timestamp_ns: ts,
      }) + "\n",
    );
  } else if (r.topic === "/msm/status") {
    summary.status = msg;
  } else if (r.topic === "/msm/event") {
    summary.events.push(msg);
  }
});

function afterSampling() {
  client.unsubscribe(sampleSub);
  readers.delete(sampleSub);
  if (!setParam) {
    clearTimeout(hardStop);
    // One more status so the summary holds the bridge's counters after sampling.
    setTimeout(() => finish(0), 600);
    return;
  }
  client.setParameters([setParam], "set-1");
  // The bridge answers a setParameters with an id by parameterValues (and a status);
  // wait for it, then a status period more.
  const waitReply = setInterval(() => {
    if (summary.parameterReplies.some((p) => p.id === "set-1")) {
      clearInterval(waitReply);
      clearTimeout(hardStop);
      setTimeout(() => finish(0), 600);
    }
  }, 20);
}
