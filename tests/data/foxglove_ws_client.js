// A Foxglove client as the classic tools build it: @foxglove/ws-protocol's FoxgloveClient on the
// `ws` package, offering its default subprotocol. Prints one JSON line per event the test checks.
// usage: node foxglove_ws_client.js ws://127.0.0.1:PORT TOPIC
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");

const [url, topic] = process.argv.slice(2);
const out = (o) => process.stdout.write(JSON.stringify(o) + "\n");
const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const timer = setTimeout(() => { out({ event: "timeout" }); process.exit(2); }, 20000);
const subs = new Map();

ws.on("unexpected-response", (_req, res) => { out({ event: "http", status: res.statusCode }); process.exit(3); });
client.on("error", (e) => { out({ event: "error", message: String(e && e.message || e) }); process.exit(1); });
client.on("serverInfo", (info) => out({ event: "serverInfo", name: info.name, subprotocol: ws.protocol,
  offered: FoxgloveClient.SUPPORTED_SUBPROTOCOL }));
client.on("advertise", (channels) => {
  for (const ch of channels) {
    if (ch.topic === topic && !subs.size) subs.set(client.subscribe(ch.id), ch);
  }
  out({ event: "advertise", topics: channels.map((c) => c.topic) });
});
client.on("message", ({ subscriptionId, data }) => {
  const ch = subs.get(subscriptionId);
  if (!ch) return;
  const text = ch.encoding === "json" ? new TextDecoder().decode(data) : null;
  out({ event: "message", topic: ch.topic, encoding: ch.encoding, bytes: data.byteLength, json: text && JSON.parse(text) });
  clearTimeout(timer);
  client.close();
  process.exit(0);
});
