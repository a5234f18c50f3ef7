"""Copies a relocd flight recording with one schema's text changed, as a damaged or hostile
file would carry it (tests/integration/recording.rs). Reads and writes with the Python `mcap`
package: every message, metadata record and attachment is copied as it was; only the schema
named NAME gets its text with OLD replaced by NEW.

usage: alter_schema.py IN.mcap OUT.mcap NAME OLD NEW
"""

import sys

from mcap.reader import make_reader
from mcap.writer import Writer


def main() -> int:
    src, dst, name, old, new = sys.argv[1:6]
    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        reader = make_reader(f_in)
        header = reader.get_header()
        writer = Writer(f_out)
        writer.start(profile=header.profile, library=header.library)
        schema_ids, channel_ids, altered = {}, {}, 0
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schema_ids:
                text = schema.data.decode()
                if schema.name == name:
                    altered += text.count(old)
                    text = text.replace(old, new)
                schema_ids[schema.id] = writer.register_schema(
                    schema.name, schema.encoding, text.encode()
                )
            if channel.id not in channel_ids:
                channel_ids[channel.id] = writer.register_channel(
                    channel.topic,
                    channel.message_encoding,
                    schema_ids.get(channel.schema_id, 0),
                    channel.metadata,
                )
            writer.add_message(
                channel_ids[channel.id],
                message.log_time,
                message.data,
                message.publish_time,
                message.sequence,
            )
        f_in.seek(0)
        reader = make_reader(f_in)
        for m in reader.iter_metadata():
            writer.add_metadata(m.name, m.metadata)
        for a in reader.iter_attachments():
            writer.add_attachment(a.log_time, a.create_time, a.name, a.media_type, a.data)
        writer.finish()
    if altered == 0:
        print(f"schema {name}: {old!r} not found", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
