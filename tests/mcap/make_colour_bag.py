"""Turns a flow recording's gray stereo pairs into a ROS 2 bag written by the
`rosbags` package (a directory: metadata.yaml and an MCAP file), in the image
encoding a camera driver would use, for testing that flow's vision operators
take what real bags hold.

    make_colour_bag.py IN.mcap OUT_DIR ENCODING

ENCODING is a sensor_msgs/Image encoding (mono8, bgr8, rgb8, bgra8,
yuv422_yuy2, yuv422, bayer_rggb8, ...) or `jpeg` for colour
sensor_msgs/CompressedImage. Gray pixels become their colour equivalents
(R = G = B, neutral chroma, a mosaic sampling them), so an exact conversion
back to gray gives the original pixels."""
import sys

import cv2
import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

TOPICS = {"/camera/left/image": ("/left/image_raw", "left"), "/camera/right/image": ("/right/image_raw", "right")}


def encode(gray, encoding):
    """The pixels of `gray` in `encoding`, and the row step."""
    height, width = gray.shape
    bgr = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
    if encoding == "mono8":
        return gray, width
    if encoding == "bgr8":
        return bgr, width * 3
    if encoding == "rgb8":
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), width * 3
    if encoding == "bgra8":
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA), width * 4
    if encoding in ("yuv422_yuy2", "yuv422"):
        neutral = np.full_like(gray, 128)
        pair = (gray, neutral) if encoding == "yuv422_yuy2" else (neutral, gray)
        return np.stack(pair, axis=-1), width * 2
    if encoding.startswith("bayer_"):
        # Every site samples the gray pixel (a colour camera looking at a gray world).
        return gray.copy(), width
    raise SystemExit(f"unknown encoding {encoding}")


def main(source, out_dir, encoding):
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    image_type = "sensor_msgs/msg/CompressedImage" if encoding == "jpeg" else "sensor_msgs/msg/Image"
    Image = typestore.types[image_type]
    Header = typestore.types["std_msgs/msg/Header"]
    Time = typestore.types["builtin_interfaces/msg/Time"]
    with open(source, "rb") as f, Writer(out_dir, version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {t: writer.add_connection(name, image_type, typestore=typestore) for t, (name, _) in TOPICS.items()}
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, raw in reader.iter_decoded_messages(topics=list(TOPICS)):
            gray = np.frombuffer(raw.data, np.uint8).reshape(raw.height, raw.step)[:, : raw.width]
            stamp = raw.timestamp.seconds * 10**9 + raw.timestamp.nanos
            header = Header(stamp=Time(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id=TOPICS[channel.topic][1])
            if encoding == "jpeg":
                # A colour JPEG, as image_transport's compressed plugin writes it.
                ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
                assert ok
                msg = Image(header=header, format="bgr8; jpeg compressed bgr8", data=jpeg.reshape(-1))
            else:
                pixels, step = encode(np.ascontiguousarray(gray), encoding)
                msg = Image(header=header, height=raw.height, width=raw.width, encoding=encoding, is_bigendian=0,
                            step=step, data=np.ascontiguousarray(pixels).reshape(-1))
            writer.write(connections[channel.topic], message.log_time, typestore.serialize_cdr(msg, image_type))


if __name__ == "__main__":
    main(*sys.argv[1:4])
