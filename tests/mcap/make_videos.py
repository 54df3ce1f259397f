"""Writes a flow recording's stereo pairs as videos with OpenCV's VideoWriter
(FFmpeg), as two webcams recorded to files would be: left.avi and
right.avi (Motion JPEG), one side-by-side video (sbs.avi), and times.csv with
each pair's capture times.

    make_videos.py IN.mcap OUT_DIR FPS"""
import sys
from pathlib import Path

import cv2
import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

TOPICS = ["/camera/left/image", "/camera/right/image"]


def main(source, out_dir, fps):
    out_dir, fps = Path(out_dir), float(fps)
    pairs = {}
    with open(source, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, raw in reader.iter_decoded_messages(topics=TOPICS):
            gray = np.frombuffer(raw.data, np.uint8).reshape(raw.height, raw.step)[:, : raw.width]
            stamp = raw.timestamp.seconds * 10**9 + raw.timestamp.nanos
            side = TOPICS.index(channel.topic)
            pairs.setdefault(side, []).append((stamp, gray.copy()))
    left, right = pairs[0], pairs[1]
    height, width = left[0][1].shape
    fourcc = cv2.VideoWriter_fourcc(*"MJPG")
    writers = {
        "left": cv2.VideoWriter(str(out_dir / "left.avi"), fourcc, fps, (width, height)),
        "right": cv2.VideoWriter(str(out_dir / "right.avi"), fourcc, fps, (width, height)),
        "sbs": cv2.VideoWriter(str(out_dir / "sbs.avi"), fourcc, fps, (2 * width, height)),
    }
    with open(out_dir / "times.csv", "w") as times:
        times.write("# left_ns,right_ns\n")
        for (t_left, l), (t_right, r) in zip(left, right):
            writers["left"].write(cv2.cvtColor(l, cv2.COLOR_GRAY2BGR))
            writers["right"].write(cv2.cvtColor(r, cv2.COLOR_GRAY2BGR))
            writers["sbs"].write(cv2.cvtColor(np.hstack([l, r]), cv2.COLOR_GRAY2BGR))
            times.write(f"{t_left},{t_right}\n")
    for writer in writers.values():
        writer.release()


if __name__ == "__main__":
    main(*sys.argv[1:4])
