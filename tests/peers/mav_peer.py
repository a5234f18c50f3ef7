"""A MAVLink peer built on pymavlink, an implementation independent of relocd's.

Listens on the given connection, waits for a HEARTBEAT, prints it as one JSON line, then answers
with a TIMESYNC request carrying ts1 = 424242 so the Rust side can check the reverse direction.
"""
import json
import os
import sys

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402


def main(url: str) -> int:
    conn = mavutil.mavlink_connection(url, source_system=255, source_component=190, dialect="ardupilotmega")
    msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=15)
    if msg is None:
        print(json.dumps({"error": "no HEARTBEAT within 15 s"}), flush=True)
        return 1
    print(json.dumps({
        "src_system": msg.get_srcSystem(),
        "src_component": msg.get_srcComponent(),
        "type": msg.type,
        "autopilot": msg.autopilot,
        "mavlink2": conn.WIRE_PROTOCOL_VERSION == "2.0" or bool(msg.get_msgbuf()[0] == 0xFD),
    }), flush=True)
    for _ in range(20):
        conn.mav.timesync_send(0, 424242)
        if conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2) is None:
            break
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
