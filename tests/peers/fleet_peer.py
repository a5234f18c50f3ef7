"""An independent fleet peer (eclipse-zenoh): reads relocd's fleet records with its own parser of
the layout in docs/fleet.md, and plays a vehicle that sends what a stranger might.

As vehicle 7 (with credentials) it waits for vehicle 1's keyframe records, decodes them, fetches
one keyframe's features and vehicle 1's history, then puts one valid keyframe record of its own
(and serves its features), and records relocd must drop: malformed, oversized, from a forged or
unlisted sender, a loop that is not its own, and a loop of its own whose pose is wrong. As vehicle 8
without credentials it tries to put a valid keyframe record. It writes what it saw as JSON.
"""

import argparse
import json
import math
import struct
import sys
import time

import zenoh

ROOT = "relocd/fleet/v1"
HEADER = struct.Struct("<4sBBHI")
KEYFRAME_FIXED = struct.Struct("<QqIHI3d4fHB")
CAMERA = struct.Struct("<II4d3d4d")


def header(kind, sender, body):
    return HEADER.pack(b"RLFT", 1, kind, sender, len(body)) + body


def pose_bytes(t, q):
    return struct.pack("<3d4f", *t, *q)


def keyframe_record(sender, keyframe, frame, descriptor):
    body = KEYFRAME_FIXED.pack(
        keyframe, 1_000_000_000, 0, frame[0], frame[1], 0.5, 1.0, 1.2, 1.0, 0.0, 0.0, 0.0,
        len(descriptor), 1,
    )
    body += struct.pack(f"<{len(descriptor)}e", *descriptor)
    return header(1, sender, body)


def loop_record(sender, query, matched, t):
    body = struct.pack("<HQHQ", query[0], query[1], matched[0], matched[1])
    body += pose_bytes(t, (1.0, 0.0, 0.0, 0.0))
    body += struct.pack("<II3d6d", 200, 200, 0.0, 0.0, 2.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0)
    return header(2, sender, body)


def features_record(sender, keyframe, n):
    body = struct.pack("<Q", keyframe)
    body += CAMERA.pack(752, 480, 435.0, 367.0, 252.0, 0.11, 0, 0, 0, 1.0, 0, 0, 0)
    body += struct.pack("<I", n)
    for i in range(n):
        body += struct.pack("<3f", 10.0 + i, 20.0 + i, 2.0) + bytes([i % 256]) * 32
    return header(3, sender, body)


def decode(data):
    """The record's header and body fields, checked as docs/fleet.md says."""
    magic, version, kind, sender, length = HEADER.unpack_from(data, 0)
    assert magic == b"RLFT" and version == 1, (magic, version)
    body = data[HEADER.size:]
    assert len(body) == length, (len(body), length)
    out = {"kind": kind, "sender": sender, "bytes": len(data)}
    if kind == 1:
        f = KEYFRAME_FIXED.unpack_from(body, 0)
        keyframe, t_ns, world, fv, fw = f[:5]
        t, q = f[5:8], f[8:12]
        dim, enc = f[12], f[13]
        assert enc == 1
        desc = struct.unpack_from(f"<{dim}e", body, KEYFRAME_FIXED.size)
        assert KEYFRAME_FIXED.size + 2 * dim == len(body)
        out.update(keyframe=keyframe, t_ns=t_ns, world=world, frame=[fv, fw], position_m=list(t),
                   quaternion_norm=math.sqrt(sum(x * x for x in q)), dim=dim,
                   descriptor_norm=math.sqrt(sum(x * x for x in desc)))
    elif kind == 3:
        keyframe = struct.unpack_from("<Q", body, 0)[0]
        cam = CAMERA.unpack_from(body, 8)
        (n,) = struct.unpack_from("<I", body, 8 + CAMERA.size)
        start = 8 + CAMERA.size + 4
        assert len(body) == start + 44 * n
        inside = 0
        for i in range(n):
            x, y, d = struct.unpack_from("<3f", body, start + 44 * i)
            inside += 0 <= x < cam[0] and 0 <= y < cam[1] and (math.isnan(d) or d > 0)
        out.update(keyframe=keyframe, width_px=cam[0], height_px=cam[1], f_px=cam[2], features=n,
                   inside=inside)
    return out


def config(connect, user=None, password=None, credentials=None, listen=None):
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("connect/endpoints", json.dumps([connect]))
    c.insert_json5("listen/endpoints", json.dumps([listen] if listen else []))
    c.insert_json5("scouting/multicast/enabled", "false")
    if user:
        c.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        c.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
        c.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(credentials))
    return c


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--listen", required=True, help="where the station reaches vehicle 7")
    ap.add_argument("--credentials", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--timeout-s", type=float, default=120.0)
    a = ap.parse_args()
    passwords = dict(l.strip().split(":", 1) for l in open(a.credentials) if ":" in l)
    result = {"keyframes": [], "sent": {}}
    seen = []
    s = zenoh.open(config(a.connect, "vehicle7", passwords["vehicle7"], a.credentials, a.listen))
    sub = s.declare_subscriber(f"{ROOT}/1/keyframe", lambda smp: seen.append(smp.payload.to_bytes()))
    # The stranger: no credentials, so no link.
    u = zenoh.open(config(a.connect))
    deadline = time.time() + a.timeout_s
    # Three records, and the station linked to vehicle 7 before it puts anything.
    while (len(seen) < 3 or len(list(s.info.peers_zid())) < 2) and time.time() < deadline:
        time.sleep(0.05)
    if len(seen) < 3:
        print(f"only {len(seen)} keyframe records came", file=sys.stderr)
        return 1
    result["keyframes"] = [decode(b) for b in seen[:3]]
    first = result["keyframes"][0]["keyframe"]
    got = [decode(r.ok.payload.to_bytes()) for r in s.get(f"{ROOT}/1/features/{first}", timeout=5.0) if r.ok]
    result["features"] = got
    # Every reply carries the history's key: without consolidation off, Zenoh keeps one.
    replies = s.get(f"{ROOT}/1/history", consolidation=zenoh.ConsolidationMode.NONE, timeout=5.0)
    history = [decode(r.ok.payload.to_bytes()) for r in replies if r.ok]
    result["history_records"] = len(history)
    result["history_kinds"] = sorted({h["kind"] for h in history})

    # Vehicle 7's own keyframe, with its features served: a record relocd must take.
    own = [0.0] * 512
    own[7] = 1.0
    features = features_record(7, 0, 20)
    q = s.declare_queryable(f"{ROOT}/7/features/*", lambda query: query.reply(query.key_expr, features))
    valid = keyframe_record(7, 0, (7, 0), own)
    pub = s.declare_publisher(f"{ROOT}/7/keyframe", congestion_control=zenoh.CongestionControl.BLOCK)
    pub.put(valid)
    loops = s.declare_publisher(f"{ROOT}/7/loop", congestion_control=zenoh.CongestionControl.BLOCK)
    bad = {
        "malformed": [
            b"XXXX" + valid[4:],                                       # magic
            valid[:-3],                                                # length
            valid[:12 + 26] + struct.pack("<d", float("nan")) + valid[12 + 34:],  # NaN pose
            features_record(7, 0, 3),                                  # a features record on the keyframe key
        ],
        "oversized": [
            bytes(400_000),
            header(1, 7, bytes(5000)),
        ],
        "sender": [
            keyframe_record(2, 5, (2, 0), own),                        # another sender on 7's key
        ],
    }
    for word, records in bad.items():
        for r in records:
            pub.put(r)
        result["sent"][word] = len(records)
    unlisted = s.declare_publisher(f"{ROOT}/9/keyframe", congestion_control=zenoh.CongestionControl.BLOCK)
    unlisted.put(keyframe_record(9, 0, (9, 0), own))
    result["sent"]["sender"] += 1
    # A loop whose query is vehicle 1's, not 7's: forged.
    loops.put(loop_record(7, (1, first), (7, 0), (0.1, 0.0, 0.0)))
    result["sent"]["sender"] += 1
    # A loop of its own against vehicle 1's keyframe with a made-up pose: the station's own check
    # of the two keyframes must refuse it.
    loops.put(loop_record(7, (7, 0), (1, first), (3.0, -1.0, 0.5)))
    result["sent"]["wrong_loop"] = 1
    # The stranger's try, on a key of an accepted id.
    u.put(f"{ROOT}/8/keyframe", keyframe_record(8, 0, (8, 0), own))
    result["stranger_peers"] = len(list(u.info.peers_zid()))
    result["authenticated_peers"] = len(list(s.info.peers_zid()))
    time.sleep(3.0)
    json.dump(result, open(a.out, "w"), indent=1)
    del sub, q, pub, loops, unlisted
    u.close()
    s.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
