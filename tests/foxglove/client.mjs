// A Foxglove WebSocket client built on Foxglove's own @foxglove/ws-protocol:
// connects to URL (retrying until the server is up), subscribes to every
// channel advertised, decodes each message with the schema the server
// advertised (protobuf FileDescriptorSets through protobufjs, JSON), and
// after MS milliseconds prints a JSON summary. Raw images' pixels are
// written to DIR/<topic>.raw (slashes as _) for the test to compare.
// With --stall it subscribes to everything and then reads nothing (the
// socket paused), as a viewer that hangs: scripts/bench-live measures that.
// With --until-close it prints as soon as the server closes the connection
// (the run ended), MS being only the longest it waits: what it saw then is
// all the run sent, however slow the machine.
//
//   node client.mjs ws://127.0.0.1:8765 MS [DIR] [--stall] [--until-close]
import { writeFileSync } from "node:fs";
import { join } from "node:path";

import wsProtocol from "@foxglove/ws-protocol";
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;
const SDK_SUBPROTOCOL = "foxglove.sdk.v1";
const flags = ["--stall", "--until-close"];
const stall = process.argv.includes("--stall");
const untilClose = process.argv.includes("--until-close");
const [url, ms = "3000", dir] = process.argv.slice(2).filter((a) => !flags.includes(a));
const summary = { advertised: [], topics: {}, tree: {}, first_message_ms: null };
const started = Date.now();
const channels = new Map();
const subscriptions = new Map();

function decoderFor(channel) {
  if (channel.encoding === "json") {
    const text = new TextDecoder();
    return (data) => JSON.parse(text.decode(data));
  }
  if (channel.encoding === "protobuf") {
    const bytes = Buffer.from(channel.schema, "base64");
    const root = protobuf.Root.fromDescriptor(descriptor.FileDescriptorSet.decode(bytes));
    const type = root.lookupType(channel.schemaName);
    return (data) => type.toObject(type.decode(data), { longs: Number, defaults: true });
  }
  throw new Error(`${channel.topic}: unknown encoding ${channel.encoding}`);
}

// protobufjs keeps the schema's snake_case field names.
const frameOf = (m) => m.frame_id ?? m.frameId;
const nanos = (t) => (t ? Number(t.sec ?? t.seconds ?? 0) * 1e9 + Number(t.nsec ?? t.nanos ?? 0) : null);

function record(channel, message) {
  const topic = (summary.topics[channel.topic] ??= { schema: channel.schemaName, count: 0 });
  topic.count += 1;
  summary.first_message_ms ??= Date.now() - started;
  switch (channel.schemaName) {
    case "foxglove.RawImage":
    case "foxglove.CompressedImage": {
      const data = Buffer.from(message.data);
      topic.last = {
        stamp: nanos(message.timestamp),
        frame_id: frameOf(message),
        width: message.width,
        height: message.height,
        encoding: message.encoding,
        format: message.format,
        bytes: data.length,
      };
      if (dir) writeFileSync(join(dir, channel.topic.replaceAll("/", "_") + ".raw"), data);
      break;
    }
    case "foxglove.PoseInFrame": {
      const p = message.pose;
      topic.last = {
        stamp: nanos(message.timestamp),
        frame_id: frameOf(message),
        position: [p.position.x, p.position.y, p.position.z],
        orientation: [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w],
      };
      topic.track ??= [];
      if (topic.track.length < 100000) topic.track.push([p.position.x, p.position.y]);
      break;
    }
    case "foxglove.FrameTransforms":
      for (const t of message.transforms) {
        summary.tree[`${t.parent_frame_id ?? t.parentFrameId}>${t.child_frame_id ?? t.childFrameId}`] = {
          translation: [t.translation.x, t.translation.y, t.translation.z],
          rotation: [t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w],
        };
      }
      topic.last = { transforms: message.transforms.length };
      break;
    case "foxglove.LocationFix":
      if (message.heading != null) topic.max_heading = Math.max(topic.max_heading ?? -Infinity, message.heading);
      topic.last = { latitude: message.latitude, longitude: message.longitude, frame_id: frameOf(message) };
      break;
    case "foxglove.CameraCalibration":
      topic.last = { frame_id: frameOf(message), K: message.K, P: message.P, width: message.width };
      break;
    case "flow.Metrics":
      // A run's last periods can be idle: the busiest each node ever was.
      topic.max_in_hz ??= {};
      for (const node of message.nodes) topic.max_in_hz[node.name] = Math.max(topic.max_in_hz[node.name] ?? 0, node.in_hz);
      topic.last = message;
      break;
    default:
      topic.last = message;
  }
}

function connect() {
  // Foxglove's SDK server names ws-protocol v1 `foxglove.sdk.v1`; the client speaks it as it is.
  const ws = new WebSocket(url, [SDK_SUBPROTOCOL, FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
  const client = new FoxgloveClient({ ws });
  client.on("error", () => {});
  client.on("close", () => {
    if (summary.advertised.length === 0 && Date.now() - started < Number(ms)) setTimeout(connect, 100);
    else if (untilClose) finish();
  });
  client.on("advertise", (advertised) => {
    for (const channel of advertised) {
      summary.advertised.push(channel.topic);
      channels.set(channel.id, { ...channel, decode: decoderFor(channel) });
      subscriptions.set(client.subscribe(channel.id), channel.id);
    }
    if (stall) setTimeout(() => ws.pause(), 200);
  });
  client.on("message", ({ subscriptionId, data }) => {
    const channel = channels.get(subscriptions.get(subscriptionId));
    if (!channel) return;
    const bytes = new Uint8Array(data.buffer, data.byteOffset, data.byteLength);
    try {
      record(channel, channel.decode(bytes));
    } catch (error) {
      summary.errors = [...(summary.errors ?? []), `${channel.topic}: ${error.message}`];
    }
  });
  return ws;
}

function finish() {
  process.stdout.write(JSON.stringify(summary));
  process.exit(summary.errors ? 1 : 0);
}

connect();
setTimeout(finish, Number(ms));
