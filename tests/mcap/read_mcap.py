"""Reads an MCAP file with the official mcap Python packages and prints a
JSON summary: an independent check that flow's recordings are valid MCAP
with decodable Foxglove protobuf and JSON messages."""
import json
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def main(path):
    summary = {"topics": {}, "metadata": {}, "attachments": []}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        info = reader.get_summary()
        summary["chunks"] = len(info.chunk_indexes)
        summary["compression"] = sorted({c.compression for c in info.chunk_indexes})
        for schema, channel, message in reader.iter_messages():
            topic = summary["topics"].setdefault(
                channel.topic,
                {"schema": schema.name, "encoding": channel.message_encoding, "count": 0},
            )
            topic["count"] += 1
            if topic["count"] == 1:
                if channel.message_encoding == "protobuf":
                    decoded = DecoderFactory().decoder_for("protobuf", schema)(message.data)
                    if schema.name == "foxglove.CompressedImage":
                        topic["first"] = {"format": decoded.format, "bytes": len(decoded.data)}
                    elif schema.name == "foxglove.RawImage":
                        topic["first"] = {"width": decoded.width, "height": decoded.height, "encoding": decoded.encoding}
                    else:
                        topic["first"] = {"fields": sorted(f.name for f, _ in decoded.ListFields())}
                elif channel.message_encoding == "json":
                    topic["first"] = json.loads(message.data)
        for record in reader.iter_metadata():
            summary["metadata"][record.name] = dict(record.metadata)
        for attachment in reader.iter_attachments():
            summary["attachments"].append({"name": attachment.name, "bytes": len(attachment.data)})
    print(json.dumps(summary, sort_keys=True))


if __name__ == "__main__":
    main(sys.argv[1])
