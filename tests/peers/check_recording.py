"""Independent check of a relocd flight recording (tests/integration/recording.rs).

Reads the MCAP file with the Python `mcap` package (its CRCs checked), decodes every message
with `mcap_ros2` from the schema text embedded in the file (not from relocd's code), encodes
it again and requires the same bytes, so schema and bytes agree field for field. Prints one
JSON object: the header's profile, each topic's schema and message count, the Foxglove schemas
found, the metadata and attachment names, and a few decoded values the test compares with the
daemon's own figures.

usage: check_recording.py FILE.mcap
"""

import json
import sys

from mcap.reader import make_reader
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic


def main() -> int:
    path = sys.argv[1]
    out = {"topics": {}, "foxglove_schemas": [], "errors": []}
    decoders, encoders = {}, {}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        header = reader.get_header()
        out["profile"] = header.profile
        out["library"] = header.library
        summary = reader.get_summary()
        for schema in summary.schemas.values():
            if schema.encoding != "ros2msg":
                out["errors"].append(f"schema {schema.name}: encoding {schema.encoding}")
                continue
            text = schema.data.decode()
            decoders[schema.id] = generate_dynamic(schema.name, text)[schema.name]
            encoders[schema.id] = serialize_dynamic(schema.name, text)[schema.name]
            if schema.name.startswith("foxglove_msgs/msg/"):
                out["foxglove_schemas"].append(schema.name)
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            out["topics"][channel.topic] = {
                "schema": schema.name,
                "encoding": channel.message_encoding,
                "messages": 0,
            }
        out["metadata"] = sorted(m.name for m in reader.iter_metadata())
        out["attachments"] = sorted(a.name for a in reader.iter_attachments())
        samples = {}
        merges, accepted, reset_counters, transform_counts = [], 0, set(), []
        for schema, channel, message in reader.iter_messages():
            t = out["topics"][channel.topic]
            t["messages"] += 1
            decoded = decoders[schema.id](message.data)
            again = encoders[schema.id](decoded)
            if bytes(again) != bytes(message.data):
                out["errors"].append(
                    f"{channel.topic}: message {t['messages']} re-encodes to other bytes"
                )
            if channel.topic == "/relocd/merges":
                merges.append(f"world {decoded.world} joined {decoded.reference} ({decoded.link})")
            elif channel.topic == "/relocd/world_transforms":
                transform_counts.append(len(decoded.transforms))
            elif channel.topic == "/relocd/loop_verdicts" and decoded.accepted:
                accepted += 1
            elif channel.topic == "/relocd/keyframe/left" and "left_image" not in samples:
                samples["left_image"] = {
                    "width": decoded.width,
                    "height": decoded.height,
                    "encoding": decoded.encoding,
                    "bytes": len(decoded.data),
                }
            elif channel.topic == "/relocd/mavlink_out" and decoded.msgid == 102:
                # VISION_POSITION_ESTIMATE: reset_counter is the payload's last byte when
                # present (MAVLink 2 trims trailing zeros, so a short payload means 0).
                frame = bytes(decoded.frame)
                length = frame[1]
                payload = frame[10 : 10 + length]
                reset_counters.add(payload[116] if length > 116 else 0)
        out["merges"] = merges
        out["world_transform_counts"] = transform_counts
        out["loops_accepted"] = accepted
        out["samples"] = samples
        out["vision_reset_counters"] = sorted(reset_counters)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
