"""Prints every message of an MCAP file as JSON, decoded by the official
mcap Python packages: topic, schema, log time and the message's fields
(JSON as written; Foxglove protobuf through its own descriptors)."""
import json
import sys

from google.protobuf.json_format import MessageToDict
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def main(path):
    messages = []
    decoders = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "json":
                fields = json.loads(message.data)
            else:
                if schema.id not in decoders:
                    decoders[schema.id] = DecoderFactory().decoder_for(channel.message_encoding, schema)
                fields = MessageToDict(decoders[schema.id](message.data), preserving_proto_field_name=True)
            messages.append({
                "topic": channel.topic,
                "schema": schema.name if schema else None,
                "log_time": message.log_time,
                "fields": fields,
            })
    print(json.dumps(messages))


if __name__ == "__main__":
    main(sys.argv[1])
