"""Flight-controller stand-in built on pymavlink (independent of relocd's MAVLink code).

Usage: fc_standin.py CONNECTION DURATION_S [ACTIONS_JSON] [--tlog FILE] [--quiet]

Opens CONNECTION as pymavlink understands it (udpin:HOST:PORT, tcpin:HOST:PORT, or a serial
device path with ?baud=N), answers TIMESYNC requests with its own clock like an autopilot, and
prints every message it receives as one JSON line: {"t": seconds since start, "msg": name,
"src": [system, component], "mono_ns": receive time on CLOCK_MONOTONIC, ...fields}. ACTIONS_JSON is a list of
{"at_s": T, "do": "param_list" | "param_read" | "param_set", "id": ..., "value": ...} sent to
system 1, component 197 at their time (after the first message from relocd has arrived); an
action may carry "src": [system, component] to send as another sender (the stand-in is system
1, component 1) and "target": [system, component]. {"do": "forge_timesync", "tc1": N, "src":
[s, c]} answers relocd's next TIMESYNC request first with that clock from that sender, as an
attacker on the link would.
The first line, {"msg": "READY"}, says the connection is open. With --tlog FILE every message
received is also recorded in the MAVProxy/pymavlink telemetry-log format (per message: the
receive time as a big-endian uint64 of microseconds since the UNIX epoch, then the raw
MAVLink frame), flushed message by message so a SIGTERM loses nothing; --quiet stops the JSON
lines (the SITL replay reads the .tlog instead).
"""
import json
import math
import os
import signal
import struct
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

TARGET_SYSTEM, TARGET_COMPONENT = 1, 197
# The stand-in's "autopilot clock" runs this far ahead of its monotonic clock, so a test can
# tell a TIMESYNC-mapped time_usec from an unmapped one.
CLOCK_OFFSET_NS = 5_000_000_000


def clean(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (list, tuple)):
        return [clean(x) for x in v]
    if isinstance(v, bytes):
        return v.decode(errors="replace")
    return v


def open_link(url):
    if url.startswith("serial:"):
        _, dev, baud = url.split(":")
        return mavutil.mavlink_connection(dev, baud=int(baud), source_system=1, source_component=1)
    return mavutil.mavlink_connection(url, source_system=1, source_component=1)


class sender:
    """Sends as another (system, component) inside a `with` block; None keeps the stand-in's."""

    def __init__(self, conn, src):
        self.mav, self.src = conn.mav, src

    def __enter__(self):
        self.saved = (self.mav.srcSystem, self.mav.srcComponent)
        if self.src:
            self.mav.srcSystem, self.mav.srcComponent = self.src

    def __exit__(self, *_):
        self.mav.srcSystem, self.mav.srcComponent = self.saved


def main(url, duration_s, actions, tlog_path=None, quiet=False):
    conn = open_link(url)
    tlog = open(tlog_path, "wb") if tlog_path else None
    # SIGTERM ends the loop normally, so the log is closed cleanly.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    print(json.dumps({"msg": "READY"}), flush=True)
    start = time.monotonic()
    first_seen = None
    pending = sorted(actions, key=lambda a: a["at_s"])
    forge = None
    while time.monotonic() - start < duration_s:
        msg = conn.recv_match(blocking=True, timeout=0.02)
        now = time.monotonic() - start
        if msg is not None and msg.get_type() != "BAD_DATA":
            if first_seen is None:
                first_seen = now
            if tlog is not None:
                tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(msg.get_msgbuf()))
                tlog.flush()
            if not quiet:
                d = {k: clean(v) for k, v in msg.to_dict().items() if k != "mavpackettype"}
                print(json.dumps({"t": now, "mono_ns": time.monotonic_ns(), "msg": msg.get_type(),
                                  "src": [msg.get_srcSystem(), msg.get_srcComponent()], **d}), flush=True)
            if msg.get_type() == "TIMESYNC" and msg.tc1 == 0:
                if forge is not None:
                    with sender(conn, forge.get("src")):
                        conn.mav.timesync_send(int(forge["tc1"]), msg.ts1)
                    forge = None
                conn.mav.timesync_send(time.monotonic_ns() + CLOCK_OFFSET_NS, msg.ts1)
        while pending and first_seen is not None and now >= pending[0]["at_s"]:
            a = pending.pop(0)
            ts, tc = a.get("target", (TARGET_SYSTEM, TARGET_COMPONENT))
            if a["do"] == "forge_timesync":
                forge = a
                continue
            with sender(conn, a.get("src")):
                if a["do"] == "param_list":
                    conn.mav.param_request_list_send(ts, tc)
                elif a["do"] == "param_read":
                    conn.mav.param_request_read_send(ts, tc, a["id"].encode(), -1)
                elif a["do"] == "param_set":
                    ptype = a.get("type", mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
                    conn.mav.param_set_send(ts, tc, a["id"].encode(), float(a["value"]), ptype)
    return 0


if __name__ == "__main__":
    args = sys.argv[1:]
    quiet = "--quiet" in args
    args = [a for a in args if a != "--quiet"]
    tlog_path = None
    if "--tlog" in args:
        i = args.index("--tlog")
        if i + 1 >= len(args):
            sys.exit("fc_standin.py: --tlog needs a file name")
        tlog_path = args[i + 1]
        del args[i:i + 2]
    if len(args) < 2:
        sys.exit(__doc__)
    acts = json.loads(args[2]) if len(args) > 2 else []
    sys.exit(main(args[0], float(args[1]), acts, tlog_path, quiet))
