// The client side of scripts/foxglove-bench: N FoxgloveClients (@foxglove/ws-protocol over
// ws) subscribed to /msm/sample for SECONDS; prints one JSON line: per client the samples,
// seq gaps, and the sample-to-client latency (receive wall time - the message timestamp,
// which is the daemon's log time of the sample; same machine, same clock).
//
//   node bench.js URL CLIENTS SECONDS
"use strict";

const WebSocket = require("ws");
const { FoxgloveClient } = require("@foxglove/ws-protocol");

const [url, clientsArg, secondsArg] = process.argv.slice(2);
const clients = Number(clientsArg);
const seconds = Number(secondsArg);
if (!url || !(clients > 0) || !(seconds > 0)) {
  console.error("usage: node bench.js URL CLIENTS SECONDS");
  process.exit(2);
}

const nowNs = () => BigInt(Math.round((performance.timeOrigin + performance.now()) * 1e6));
const results = [];
let open = 0;

for (let i = 0; i < clients; i++) {
  const r = { samples: 0, gaps: 0, lost: 0, latencies_us: [] };
  results.push(r);
  const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
  const client = new FoxgloveClient({ ws });
  let sub = null;
  let last = null;
  let start = null;
  client.on("error", (e) => console.error(`client ${i}: ${e.message ?? e}`));
  client.on("advertise", (channels) => {
    const ch = channels.find((c) => c.topic === "/msm/sample");
    sub = client.subscribe(ch.id);
    open += 1;
  });
  client.on("message", ({ subscriptionId, timestamp, data }) => {
    if (subscriptionId !== sub) {
      return;
    }
    const now = nowNs();
    start ??= now;
    // Skip the first second: connection and subscription set-up.
    if (now - start < 1_000_000_000n) {
      return;
    }
    const view = new DataView(data.buffer, data.byteOffset, data.byteLength);
    const seq = view.getBigUint64(0, true);
    if (last !== null && seq !== last + 1n) {
      r.gaps += 1;
      r.lost += Number(seq - last - 1n);
    }
    last = seq;
    r.samples += 1;
    r.latencies_us.push(Number(now - timestamp) / 1000);
  });
}

setTimeout(() => {
  const pct = (a, p) => a[Math.min(a.length - 1, Math.floor((p / 100) * a.length))];
  const out = results.map((r) => {
    const a = r.latencies_us.sort((x, y) => x - y);
    return {
      samples: r.samples,
      gaps: r.gaps,
      lost: r.lost,
      latency_us: a.length ? { p50: pct(a, 50), p99: pct(a, 99), max: a[a.length - 1] } : null,
    };
  });
  process.stdout.write(JSON.stringify({ clients: open, seconds: seconds - 1, results: out }) + "\n");
  process.exit(0);
}, seconds * 1000);
