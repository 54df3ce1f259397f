"""Splits a one-file rosbag2 bag directory into N LZ4-chunked MCAP files (the
official mcap writer), as `ros2 bag record --max-bag-size` and its LZ4
compression would, with a metadata.yaml listing the splits in order.

    split_bag.py BAG_DIR OUT_DIR N"""
import sys
from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer


def main(bag_dir, out_dir, parts):
    bag_dir, out_dir, parts = Path(bag_dir), Path(out_dir), int(parts)
    (source,) = bag_dir.glob("*.mcap")
    with open(source, "rb") as f:
        reader = make_reader(f)
        messages = [(schema, channel, message) for schema, channel, message in reader.iter_messages(log_time_order=True)]
    out_dir.mkdir()
    names = [f"{out_dir.name}_{i}.mcap" for i in range(parts)]
    per_part = -(-len(messages) // parts)
    for i, name in enumerate(names):
        with open(out_dir / name, "wb") as f:
            writer = Writer(f, compression=CompressionType.LZ4)
            writer.start(profile="ros2", library="split_bag.py")
            schemas, channels = {}, {}
            for schema, channel, message in messages[i * per_part:(i + 1) * per_part]:
                if schema.id not in schemas:
                    schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                if channel.id not in channels:
                    channels[channel.id] = writer.register_channel(
                        channel.topic, channel.message_encoding, schemas[schema.id], channel.metadata)
                writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time,
                                   message.sequence)
            writer.finish()
    metadata = (bag_dir / "metadata.yaml").read_text()
    listed = "".join(f"    - {name}\n" for name in names)
    head, rest = metadata.split("relative_file_paths:\n", 1)
    # Drop the old list (its "- " lines) and put the splits in its place.
    rest_lines = rest.splitlines(keepends=True)
    while rest_lines and rest_lines[0].lstrip().startswith("- "):
        rest_lines.pop(0)
    (out_dir / "metadata.yaml").write_text(head + "relative_file_paths:\n" + listed + "".join(rest_lines))


if __name__ == "__main__":
    main(*sys.argv[1:4])
