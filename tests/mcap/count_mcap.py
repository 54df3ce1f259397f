"""Counts an MCAP file's messages with the official mcap Python reader, CRCs
checked, reading linearly so a file cut short is read up to the cut. Prints
JSON: messages read, the summary's count (None without a summary), and the
error that ended the read (None for a whole file)."""
import json
import sys

from mcap.exceptions import McapError
from mcap.stream_reader import StreamReader
from mcap.records import Message, Statistics


def main(path):
    messages, summary, error = 0, None, None
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False, validate_crcs=True).records:
                if isinstance(record, Message):
                    messages += 1
                elif isinstance(record, Statistics):
                    summary = record.message_count
        except (McapError, EOFError, ValueError) as e:
            error = f"{type(e).__name__}: {e}"
    print(json.dumps({"messages": messages, "summary": summary, "error": error}))


if __name__ == "__main__":
    main(sys.argv[1])
