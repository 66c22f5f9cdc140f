#!/usr/bin/env python3
"""Print the alarms of RAFAIL detector nodes (`rafail node`) as they arrive.

Subscribes to `rafail/<robot>/<task>/alarm` (default: every robot and task, `rafail/*/*/alarm`)
and decodes each alarm message: postcard behind the schema version byte and the kind byte.

    pip install -r examples/zenoh/requirements.txt      # eclipse-zenoh, same version as the node
    python examples/zenoh/alarms.py --connect tcp/127.0.0.1:7447

Alarm message, schema version 1 (see `crates/rafail-node/src/wire.rs`):

    u8 version = 1, u8 kind = 4, then postcard:
    task_hash u64, episode Option<u32>,
    alarm { tick u64, seq u64, relationship u8, ratio f32 },
    stamp_ns u64, relationship string

postcard: unsigned integers are LEB128 varints, f32 is 4 bytes little-endian, an Option is a
byte 0/1 then the value, a string is a varint length then UTF-8 bytes.
"""

import argparse
import json
import queue
import struct
import sys
import time

import zenoh

SCHEMA_VERSION = 1
KIND_ALARM = 4


class Malformed(ValueError):
    """The payload is not an alarm message of this schema."""


class Reader:
    """Reads postcard primitives from a payload."""

    def __init__(self, data: bytes):
        self.data = data
        self.pos = 0

    def take(self, n: int) -> bytes:
        if self.pos + n > len(self.data):
            raise Malformed("payload truncated")
        out = self.data[self.pos : self.pos + n]
        self.pos += n
        return out

    def varint(self, max_bytes: int = 10) -> int:
        value = 0
        for i in range(max_bytes):
            byte = self.take(1)[0]
            value |= (byte & 0x7F) << (7 * i)
            if byte & 0x80 == 0:
                return value
        raise Malformed("bad varint")

    def u8(self) -> int:
        return self.take(1)[0]

    def f32(self) -> float:
        return struct.unpack("<f", self.take(4))[0]

    def option(self) -> bool:
        tag = self.u8()
        if tag not in (0, 1):
            raise Malformed("bad option tag")
        return tag == 1

    def string(self) -> str:
        return self.take(self.varint()).decode("utf-8")


def decode_alarm(payload: bytes) -> dict:
    """Decodes an alarm payload into a dict (raises Malformed)."""
    if len(payload) < 2:
        raise Malformed("payload truncated")
    if payload[0] != SCHEMA_VERSION:
        raise Malformed(f"schema version {payload[0]}, this script reads {SCHEMA_VERSION}")
    if payload[1] != KIND_ALARM:
        raise Malformed(f"message kind {payload[1]} is not an alarm ({KIND_ALARM})")
    r = Reader(payload[2:])
    alarm = {
        "task_hash": r.varint(),
        "episode": r.varint(5) if r.option() else None,
        "tick": r.varint(),
        "seq": r.varint(),
        "relationship_index": r.u8(),
        "ratio": r.f32(),
        "stamp_ns": r.varint(),
        "relationship": r.string(),
    }
    if r.pos != len(r.data):
        raise Malformed("trailing bytes")
    return alarm


def config(args) -> "zenoh.Config":
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(args.mode))
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    if args.listen:
        conf.insert_json5("listen/endpoints", json.dumps(args.listen))
    if args.no_multicast_scouting:
        conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--key", default="rafail/*/*/alarm", help="key expression (default: %(default)s)")
    p.add_argument("--mode", choices=["peer", "client"], default="peer")
    p.add_argument("--connect", action="append", default=[], help="endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--listen", action="append", default=[], help="endpoint to listen on")
    p.add_argument("--no-multicast-scouting", action="store_true", help="find nodes only via --connect")
    p.add_argument("--count", type=int, default=0, help="exit after this many alarms (default: never)")
    p.add_argument("--timeout", type=float, default=0.0,
                   help="exit with status 1 if --count alarms have not arrived after this many seconds")
    args = p.parse_args()

    alarms: "queue.Queue[tuple[str, bytes]]" = queue.Queue()
    with zenoh.open(config(args)) as session:
        session.declare_subscriber(
            args.key, lambda sample: alarms.put((str(sample.key_expr), sample.payload.to_bytes()))
        )
        print(f"listening on {args.key}", flush=True)
        deadline = time.monotonic() + args.timeout if args.timeout > 0 else None
        seen = 0
        while args.count == 0 or seen < args.count:
            wait = None if deadline is None else deadline - time.monotonic()
            if wait is not None and wait <= 0:
                print(f"timeout: {seen} of {args.count} alarm(s) after {args.timeout} s", file=sys.stderr)
                return 1
            try:
                key, payload = alarms.get(timeout=wait)
            except queue.Empty:
                continue
            try:
                a = decode_alarm(payload)
            except Malformed as e:
                print(f"{key}: skipping a payload: {e}", file=sys.stderr, flush=True)
                continue
            parts = key.split("/")
            robot, task = (parts[1], parts[2]) if len(parts) >= 4 else ("?", "?")
            print(
                f"ALARM robot={robot} task={task} episode={a['episode']} "
                f"relationship={a['relationship']} ratio={a['ratio']:.3f} seq={a['seq']} "
                f"tick={a['tick']} stamp_ns={a['stamp_ns']}",
                flush=True,
            )
            seen += 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
