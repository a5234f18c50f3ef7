"""Flight-controller stand-in built on pymavlink (independent of relocd's MAVLink code).

Usage: fc_standin.py CONNECTION DURATION_S [ACTIONS_JSON] [--tlog FILE] [--quiet] [--sign HEX]

Opens CONNECTION as pymavlink understands it (udpin:HOST:PORT, tcpin:HOST:PORT, or a serial
device path with ?baud=N), answers TIMESYNC requests with its own clock like an autopilot, and
prints every message it receives as one JSON line: {"t": seconds since start, "msg": name,
"src": [system, component], "mono_ns": receive time on CLOCK_MONOTONIC, ...fields}. ACTIONS_JSON is a list of
{"at_s": T, "do": "param_list" | "param_read" | "param_set", "id": ..., "value": ...} sent to
system 1, component 197 at their time (after the first message from relocd has arrived); an
action may carry "src": [system, component] to send as another sender (the stand-in is system
1, component 1) and "target": [system, component]. {"do": "forge_timesync", "tc1": N, "src":
[s, c]} answers relocd's next TIMESYNC request first with that clock from that sender, as an
attacker on the link would ("unsigned": true sends it unsigned on a signed link).
With --sign HEX (a 64-hex-character key) the link is signed with pymavlink's own MAVLink 2
signing: what it sends is signed, and what it receives must be (a frame that fails is
skipped). A param_set may then carry "key": HEX (signed with another key), "unsigned": true,
"old_link_id": N (a new stream whose timestamp is two minutes old), "future_link_id": N with
"ahead_s": S (a new stream stamped S seconds ahead of the stand-in's clock), "mavlink1": true (a
MAVLink 1 frame, packed by hand), "record": NAME (keep the frame's bytes) or be
{"do": "replay", "name": NAME} (send recorded bytes again). {"do": "garbage", "hex": H} sends
raw bytes; {"do": "burst", "n": N, "id": ..., "value": ..., "type": ...} sends N PARAM_SETs
back to back; a param_read may carry "prefix_hex": H, bytes sent in front of it in the same
datagram. Each action sent is printed as {"msg": "SENT", "t": ..., "do": ...}. The last line,
{"msg": "SIGNING", ...}, gives pymavlink's signature counters.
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
import socket
import struct
import sys
import threading
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

TARGET_SYSTEM, TARGET_COMPONENT = 1, 197
# The stand-in's "autopilot clock" runs this far ahead of its monotonic clock, so that a test
# can tell a pose stamped in relocd's clock (as it must be) from one in the autopilot's.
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


def mavlink1_param_set(seq, src, target, pid, value, ptype):
    """A MAVLink 1 PARAM_SET frame (message 23, CRC extra 168), packed by hand."""
    payload = struct.pack("<fBB16sB", value, target[0], target[1], pid.encode(), ptype)
    body = struct.pack("<BBBBB", len(payload), seq, src[0], src[1], 23) + payload
    crc = mavutil.mavlink.x25crc(body)
    crc.accumulate(bytes([168]))
    return bytes([0xFE]) + body + struct.pack("<H", crc.crc)


def send_param_set(conn, a, ts, tc, recorded):
    ptype = a.get("type", mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
    if a.get("mavlink1"):
        src = a.get("src") or (conn.mav.srcSystem, conn.mav.srcComponent)
        conn.write(mavlink1_param_set(0, src, (ts, tc), a["id"], float(a["value"]), ptype))
        return
    signing = conn.mav.signing
    saved = (signing.secret_key, signing.sign_outgoing, signing.link_id, signing.timestamp)
    if "key" in a:
        signing.secret_key = bytes.fromhex(a["key"])
    if a.get("unsigned"):
        signing.sign_outgoing = False
    if "old_link_id" in a:
        signing.link_id = int(a["old_link_id"])
        signing.timestamp = saved[3] - 2 * 60 * 100_000
    if "future_link_id" in a:
        signing.link_id = int(a["future_link_id"])
        signing.timestamp = saved[3] + int(float(a["ahead_s"]) * 100_000)
    msg = conn.mav.param_set_encode(ts, tc, a["id"].encode(), float(a["value"]), ptype)
    conn.mav.send(msg)
    if "record" in a:
        recorded[a["record"]] = bytes(msg.get_msgbuf())
    signing.secret_key, signing.sign_outgoing, signing.link_id = saved[:3]
    signing.timestamp = saved[3] + 1 if "future_link_id" in a else max(signing.timestamp, saved[3])


def main(url, duration_s, actions, tlog_path=None, quiet=False, sign_key=None):
    conn = open_link(url)
    if sign_key is not None:
        conn.setup_signing(bytes.fromhex(sign_key), sign_outgoing=True, link_id=1)
    recorded = {}
    tlog = open(tlog_path, "wb") if tlog_path else None
    # SIGTERM ends the loop normally, so the log is closed cleanly.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    print(json.dumps({"msg": "READY"}), flush=True)
    start = time.monotonic()
    first_seen = None
    pending = sorted(actions, key=lambda a: a["at_s"])
    # Forged replies wait for relocd's next TIMESYNC request, each in turn: two forges due before
    # one request (relocd asks less often once synced) are both sent, neither overwrites the other.
    forges = []
    while time.monotonic() - start < duration_s:
        msg = conn.recv_match(blocking=True, timeout=0.02)
        now = time.monotonic() - start
        if msg is not None and first_seen is None:
            # Anything from relocd counts, also a frame that fails our signature check.
            first_seen = now
        if msg is not None and msg.get_type() != "BAD_DATA":
            if tlog is not None:
                tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(msg.get_msgbuf()))
                tlog.flush()
            if not quiet:
                d = {k: clean(v) for k, v in msg.to_dict().items() if k != "mavpackettype"}
                print(json.dumps({"t": now, "mono_ns": time.monotonic_ns(), "msg": msg.get_type(),
                                  "src": [msg.get_srcSystem(), msg.get_srcComponent()], **d}), flush=True)
            if msg.get_type() == "TIMESYNC" and msg.tc1 == 0:
                for forge in forges:
                    signing = conn.mav.signing
                    saved = signing.sign_outgoing
                    signing.sign_outgoing = saved and not forge.get("unsigned")
                    with sender(conn, forge.get("src")):
                        conn.mav.timesync_send(int(forge["tc1"]), msg.ts1)
                    signing.sign_outgoing = saved
                forges.clear()
                conn.mav.timesync_send(time.monotonic_ns() + CLOCK_OFFSET_NS, msg.ts1)
        while pending and first_seen is not None and now >= pending[0]["at_s"]:
            a = pending.pop(0)
            if not quiet:
                print(json.dumps({"t": now, "msg": "SENT", "do": a["do"]}), flush=True)
            ts, tc = a.get("target", (TARGET_SYSTEM, TARGET_COMPONENT))
            if a["do"] == "forge_timesync":
                forges.append(a)
                continue
            with sender(conn, a.get("src")):
                if a["do"] == "param_list":
                    conn.mav.param_request_list_send(ts, tc)
                elif a["do"] == "param_read":
                    msg = conn.mav.param_request_read_encode(ts, tc, a["id"].encode(), -1)
                    frame = msg.pack(conn.mav)
                    conn.write(bytes.fromhex(a.get("prefix_hex", "")) + frame)
                elif a["do"] == "param_set":
                    send_param_set(conn, a, ts, tc, recorded)
                elif a["do"] == "replay":
                    conn.write(recorded[a["name"]])
                elif a["do"] == "garbage":
                    conn.write(bytes.fromhex(a["hex"]))
                elif a["do"] == "burst":
                    # From a thread with an encoder of its own, so that receiving (and its
                    # time stamps) goes on meanwhile under the stand-in's own ids.
                    src = a.get("src") or (conn.mav.srcSystem, conn.mav.srcComponent)
                    enc = mavutil.mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
                    ptype = a.get("type", mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
                    frames = [enc.param_set_encode(ts, tc, a["id"].encode(), float(a["value"]),
                                                   ptype).pack(enc) for _ in range(int(a["n"]))]
                    # Room for every reply: they come back faster than Python parses them.
                    conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
                    threading.Thread(target=lambda fs=frames: [conn.write(f) for f in fs],
                                     daemon=True).start()
    s = conn.mav.signing
    print(json.dumps({"msg": "SIGNING", "goodsig": s.goodsig_count, "badsig": s.badsig_count,
                      "unsigned": s.unsigned_count, "reject": s.reject_count}), flush=True)
    return 0


def take_option(args, name, what):
    """Removes `name VALUE` from args and returns VALUE (None when absent)."""
    if name not in args:
        return None
    i = args.index(name)
    if i + 1 >= len(args):
        sys.exit(f"fc_standin.py: {name} needs {what}")
    value = args[i + 1]
    del args[i:i + 2]
    return value


if __name__ == "__main__":
    args = sys.argv[1:]
    quiet = "--quiet" in args
    args = [a for a in args if a != "--quiet"]
    sign_key = take_option(args, "--sign", "a key (64 hex characters)")
    tlog_path = take_option(args, "--tlog", "a file name")
    if len(args) < 2:
        sys.exit(__doc__)
    acts = json.loads(args[2]) if len(args) > 2 else []
    sys.exit(main(args[0], float(args[1]), acts, tlog_path, quiet, sign_key))
