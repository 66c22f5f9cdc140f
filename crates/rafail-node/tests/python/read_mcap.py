"""Reads a rafail recording with the `mcap` package (Foxglove's reader) and prints one JSON
object: message counts per topic (from the summary's statistics and from reading every
message), the `rafail.task` metadata, the first decoded report and what the first non-empty
point cloud holds. Used by crates/rafail-node/tests/node/record.rs."""

import base64
import json
import struct
import sys

from mcap.reader import make_reader


def main(path):
    counts = {}
    schemas = {}
    report = None
    cloud = None
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        statistics = {
            summary.channels[cid].topic: n
            for cid, n in summary.statistics.channel_message_counts.items()
        }
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            schemas[channel.topic] = [schema.name, schema.encoding, channel.message_encoding]
            value = json.loads(message.data)
            if channel.topic == "/rafail/report" and report is None:
                report = value
            if schema.name == "foxglove.PointCloud" and cloud is None and value["data"]:
                data = base64.b64decode(value["data"])
                stride = value["point_stride"]
                x, y, z = struct.unpack_from("<fff", data, 0)
                cloud = {
                    "topic": channel.topic,
                    "frame_id": value["frame_id"],
                    "points": len(data) // stride,
                    "remainder": len(data) % stride,
                    "fields": value["fields"],
                    "first": [x, y, z],
                }
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    json.dump(
        {
            "counts": counts,
            "statistics": statistics,
            "schemas": schemas,
            "metadata": metadata,
            "report": report,
            "cloud": cloud,
        },
        sys.stdout,
    )
    print()


if __name__ == "__main__":
    main(sys.argv[1])
