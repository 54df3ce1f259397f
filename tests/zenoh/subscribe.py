"""Zenoh's own Python client reads what `zenoh.publish` sends, without flow.

Usage: subscribe.py ENDPOINT PREFIX SECONDS

Connects to ENDPOINT (scouting off), subscribes to PREFIX/**, and prints one
JSON line per decoded sample: its key, the schema its encoding names, flow's
envelope (the attachment), and what the payload holds (an image's size,
encoding and pixels in base64; a pose's position and orientation).
Prints {"ready": true} once subscribed, and stops after SECONDS or at the
publisher's end, which it acknowledges as flow's subscriber does.
"""

import base64
import json
import sys
import time

import zenoh
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage


def describe(schema, payload):
    if schema == "foxglove.RawImage":
        image = RawImage()
        image.ParseFromString(payload)
        return {
            "width": image.width,
            "height": image.height,
            "encoding": image.encoding,
            "step": image.step,
            "data": base64.b64encode(image.data).decode(),
            "stamp_ns": image.timestamp.seconds * 1_000_000_000 + image.timestamp.nanos,
        }
    if schema == "foxglove.PoseInFrame":
        pose = PoseInFrame()
        pose.ParseFromString(payload)
        p, q = pose.pose.position, pose.pose.orientation
        return {"frame_id": pose.frame_id, "position": [p.x, p.y, p.z], "orientation": [q.x, q.y, q.z, q.w]}
    return json.loads(payload)


def main():
    endpoint, prefix, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    ended = []

    def on_sample(sample):
        encoding = str(sample.encoding)
        schema = encoding.split(";", 1)[1] if ";" in encoding else ""
        attachment = sample.attachment
        line = {
            "key": str(sample.key_expr),
            "encoding": encoding,
            "envelope": json.loads(attachment.to_bytes()) if attachment is not None else None,
            "payload": describe(schema, sample.payload.to_bytes()),
        }
        print(json.dumps(line), flush=True)
        if str(sample.key_expr).endswith("/end"):
            # Acknowledge the end, as zenoh.subscribe does: the publisher may close.
            publisher = json.loads(sample.payload.to_bytes())["publisher"]
            ended.append(publisher)

    with zenoh.open(config) as session:
        session.declare_subscriber(f"{prefix}/**", on_sample)
        print(json.dumps({"ready": True}), flush=True)
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and not ended:
            time.sleep(0.05)
        if ended:
            session.put(f"{prefix}/ack/{ended[0]}", b"")
            time.sleep(0.2)


if __name__ == "__main__":
    main()
