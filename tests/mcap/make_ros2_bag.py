"""Writes a small ROS 2 bag as MCAP (CDR messages) with the official mcap-ros2
writer: left/right sensor_msgs/msg/Image, a CompressedImage, Imu and NavSatFix
(one IMU sample without orientation, one fix without a fix), for testing that
flow's mcap.replay reads ROS 2 recordings."""
import io
import struct
import sys
import zlib

from mcap_ros2.writer import Writer

TIME = "builtin_interfaces/Time"
HEADER_DEF = "builtin_interfaces/Time stamp\nstring frame_id"
TIME_DEF = "int32 sec\nuint32 nanosec"
SEP = "=" * 80


def definition(body, deps):
    return body + "".join(f"\n{SEP}\nMSG: {name}\n{text}" for name, text in deps)


IMAGE_DEF = definition(
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data",
    [("std_msgs/Header", HEADER_DEF), (TIME, TIME_DEF)],
)
COMPRESSED_DEF = definition(
    "std_msgs/Header header\nstring format\nuint8[] data", [("std_msgs/Header", HEADER_DEF), (TIME, TIME_DEF)]
)
IMU_DEF = definition(
    "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\n"
    "geometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\n"
    "geometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance",
    [
        ("std_msgs/Header", HEADER_DEF),
        (TIME, TIME_DEF),
        ("geometry_msgs/Quaternion", "float64 x\nfloat64 y\nfloat64 z\nfloat64 w"),
        ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z"),
    ],
)
ROI_DEF = "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify"
CAMERA_INFO_DEF = definition(
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\n"
    "float64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nsensor_msgs/RegionOfInterest roi",
    [("std_msgs/Header", HEADER_DEF), (TIME, TIME_DEF), ("sensor_msgs/RegionOfInterest", ROI_DEF)],
)
NAVSAT_DEF = definition(
    "std_msgs/Header header\nsensor_msgs/NavSatStatus status\nfloat64 latitude\nfloat64 longitude\nfloat64 altitude\n"
    "float64[9] position_covariance\nuint8 position_covariance_type",
    [("std_msgs/Header", HEADER_DEF), (TIME, TIME_DEF), ("sensor_msgs/NavSatStatus", "int8 status\nuint16 service")],
)


def png_gray(width, height, pixels):
    """A minimal 8-bit gray PNG (stdlib only)."""
    raw = b"".join(b"\x00" + pixels[y * width:(y + 1) * width] for y in range(height))
    chunk = lambda kind, data: struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")


def header(t_ns, frame):
    return {"stamp": {"sec": t_ns // 10**9, "nanosec": t_ns % 10**9}, "frame_id": frame}


def main(path):
    width, height = 16, 8
    with open(path, "wb") as f:
        writer = Writer(f)
        image = writer.register_msgdef("sensor_msgs/msg/Image", IMAGE_DEF)
        compressed = writer.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED_DEF)
        imu = writer.register_msgdef("sensor_msgs/msg/Imu", IMU_DEF)
        navsat = writer.register_msgdef("sensor_msgs/msg/NavSatFix", NAVSAT_DEF)
        camera_info = writer.register_msgdef("sensor_msgs/msg/CameraInfo", CAMERA_INFO_DEF)
        start = 1_700_000_000 * 10**9
        # The rectified cameras (image_rect): f = 400 px, principal point (8, 4), baseline 0.1 m.
        for topic, tx in (("/left/camera_info", 0.0), ("/right/camera_info", -40.0)):
            info = {"header": header(start - 1, topic.split("/")[1]), "height": height, "width": width,
                    "distortion_model": "plumb_bob", "d": [0.0] * 5,
                    "k": [400.0, 0, 8.0, 0, 400.0, 4.0, 0, 0, 1], "r": [1.0, 0, 0, 0, 1, 0, 0, 0, 1],
                    "p": [400.0, 0, 8.0, tx, 0, 400.0, 4.0, 0, 0, 0, 1, 0], "binning_x": 0, "binning_y": 0,
                    "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}
            writer.write_message(topic, camera_info, info, log_time=start - 1, publish_time=start - 1)
        for i in range(10):
            t = start + i * 50_000_000
            pixels = bytes((x + y + i) % 256 for y in range(height) for x in range(width))
            for topic, offset, frame in (("/left/image_raw", 0, "left"), ("/right/image_raw", 3_000_000, "right")):
                msg = {"header": header(t + offset, frame), "height": height, "width": width, "encoding": "mono8",
                       "is_bigendian": 0, "step": width, "data": pixels}
                writer.write_message(topic, image, msg, log_time=t + offset, publish_time=t + offset)
            png = {"header": header(t, "mono"), "format": "png", "data": png_gray(width, height, pixels)}
            writer.write_message("/camera/compressed", compressed, png, log_time=t + 1, publish_time=t + 1)
            for k in range(5):
                ti = t + k * 10_000_000 + 2
                sample = {"header": header(ti, "imu"), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                          "orientation_covariance": [0.0] * 9, "angular_velocity": {"x": 0.0, "y": 0.0, "z": 0.1},
                          "angular_velocity_covariance": [0.0] * 9,
                          "linear_acceleration": {"x": 0.1 * k, "y": 0.0, "z": 9.81},
                          "linear_acceleration_covariance": [0.0] * 9}
                writer.write_message("/imu", imu, sample, log_time=ti, publish_time=ti)
        # An IMU without orientation (covariance -1: ROS's "not known"), and a NavSatFix without a fix.
        no_orientation = dict(sample, orientation_covariance=[-1.0] + [0.0] * 8)
        writer.write_message("/imu", imu, no_orientation, log_time=start + 600_000_000, publish_time=start + 600_000_000)
        for i in range(3):
            t = start + i * 1_000_000_000 + 5
            fix = {"header": header(t, "gps"), "status": {"status": 0, "service": 1}, "latitude": -29.7 + i * 1e-5,
                   "longitude": -53.7, "altitude": 100.0, "position_covariance": [16.0, 0, 0, 0, 16.0, 0, 0, 0, 25.0],
                   "position_covariance_type": 2}
            writer.write_message("/gps/fix", navsat, fix, log_time=t, publish_time=t)
        no_fix = dict(fix, status={"status": -1, "service": 1})
        writer.write_message("/gps/fix", navsat, no_fix, log_time=start + 2_500_000_000, publish_time=start + 2_500_000_000)
        writer.finish()


if __name__ == "__main__":
    main(sys.argv[1])
