"""Reads a recording with the official mcap Python packages and prints, as
JSON, what a viewer needs of it: the transform tree (parent -> child), the
frame_id of every message, whether each frame is reachable from `enu`,
each camera's first CameraCalibration, poses and fixes decoded, messages
whose publish_time is after their log_time, the log-time range, and the
metadata. With a calibration file (OpenCV YAML) it adds its K, D, R and P
read by OpenCV's own FileStorage, to compare with."""
import json
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def matrix(fs, key):
    node = fs.getNode(key)
    if node.empty():
        return None
    return [float(v) for v in node.mat().flatten()]


def main(path, calibration=None):
    out = {"tree": [], "frames": {}, "calibrations": {}, "late_publish": 0, "log_time": [None, None],
           "metadata": {}, "poses": {}, "fixes": {}, "channels": {}}
    decoders = DecoderFactory()
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[decoders])
        for schema, channel, message in reader.iter_messages():
            out["channels"][channel.topic] = {"schema": schema.name, "metadata": dict(channel.metadata)}
            if message.publish_time > message.log_time:
                out["late_publish"] += 1
            lo, hi = out["log_time"]
            out["log_time"] = [message.log_time if lo is None else min(lo, message.log_time),
                               message.log_time if hi is None else max(hi, message.log_time)]
            if channel.message_encoding != "protobuf":
                continue
            decoded = decoders.decoder_for("protobuf", schema)(message.data)
            transforms = []
            if schema.name == "foxglove.FrameTransform":
                transforms = [decoded]
            elif schema.name == "foxglove.FrameTransforms":
                transforms = list(decoded.transforms)
            for t in transforms:
                edge = [t.parent_frame_id, t.child_frame_id]
                if edge not in out["tree"]:
                    out["tree"].append(edge)
            frame = getattr(decoded, "frame_id", None)
            if frame is not None:
                topics = out["frames"].setdefault(frame, [])
                if channel.topic not in topics:
                    topics.append(channel.topic)
            if schema.name == "foxglove.CameraCalibration" and channel.topic not in out["calibrations"]:
                out["calibrations"][channel.topic] = {
                    "frame_id": decoded.frame_id, "width": decoded.width, "height": decoded.height,
                    "K": list(decoded.K), "D": list(decoded.D), "R": list(decoded.R), "P": list(decoded.P),
                    "distortion_model": decoded.distortion_model,
                }
            if schema.name == "foxglove.PoseInFrame":
                p = decoded.pose
                out["poses"].setdefault(channel.topic, []).append({
                    "stamp": decoded.timestamp.seconds * 1_000_000_000 + decoded.timestamp.nanos,
                    "frame_id": decoded.frame_id,
                    "position": [p.position.x, p.position.y, p.position.z],
                    "orientation": [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w],
                })
            if schema.name == "foxglove.LocationFix":
                out["fixes"].setdefault(channel.topic, []).append({
                    "latitude": decoded.latitude, "longitude": decoded.longitude,
                    "heading": decoded.heading if decoded.HasField("heading") else None,
                })
        for record in reader.iter_metadata():
            out["metadata"][record.name] = dict(record.metadata)
    # Reachability from enu through the transforms.
    reach = {"enu"}
    changed = True
    while changed:
        changed = False
        for parent, child in out["tree"]:
            if parent in reach and child not in reach:
                reach.add(child)
                changed = True
    out["unreachable"] = sorted(f for f in out["frames"] if f not in reach)
    if calibration:
        import cv2
        fs = cv2.FileStorage(calibration, cv2.FILE_STORAGE_READ)
        out["opencv"] = {k: matrix(fs, k) for k in ["M1", "D1", "M2", "D2", "R1", "R2", "P1", "P2"]}
    print(json.dumps(out))


if __name__ == "__main__":
    main(*sys.argv[1:])
