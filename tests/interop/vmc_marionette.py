"""A VMC marionette written with python-osc (no koma code): prints "PORT <n>", then records every
frame that arrives (ended by /VMC/Ext/OK) with its arrival time and a digest of its bone values
(the performer's digest: f32 bytes, bones in name order), and every /VMC/Ext/Blend/Val, until
nothing arrives for IDLE seconds (or nothing at all for 15 s); then prints one JSON line.

Arrival times are the kernel's receive timestamps (SO_TIMESTAMPNS, CLOCK_REALTIME, ns), so
this process being scheduled late on a busy machine does not move them; where the option is
refused, the time recv returned."""
import hashlib
import json
import os
import socket
import struct
import sys
import time

from pythonosc.osc_packet import OscPacket

# Run at the priority a user's app has (nice 0) even when the test runner was niced to
# make room for builds (allowed to root, as CI runs; otherwise as inherited).
try:
    if os.getpriority(os.PRIO_PROCESS, 0) > 0:
        os.setpriority(os.PRIO_PROCESS, 0, 0)
except OSError:
    pass
SO_TIMESTAMPNS = 35  # Linux (asm-generic); Python's socket module does not name it
idle = float(sys.argv[1]) if len(sys.argv) > 1 else 1.0
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
try:
    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    kernel_ts = True
except OSError:
    kernel_ts = False
sock.bind(("127.0.0.1", 0))
print("PORT", sock.getsockname()[1], flush=True)
sock.settimeout(15.0)
frames, blends, bones = [], [], {}
while True:
    try:
        data, anc, _, _ = sock.recvmsg(65536, 256)
    except socket.timeout:
        break
    at = time.time_ns()
    for level, kind, cdata in anc:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(cdata) >= 16:
            sec, nsec = struct.unpack_from("qq", cdata)
            at = sec * 1_000_000_000 + nsec
    sock.settimeout(idle)
    for tm in OscPacket(data).messages:
        m = tm.message
        if m.address == "/VMC/Ext/Bone/Pos":
            bones[m.params[0]] = m.params[1:8]
        elif m.address == "/VMC/Ext/Blend/Val":
            blends.append([at, m.params[0], m.params[1]])
        elif m.address == "/VMC/Ext/OK":
            h = hashlib.blake2b(digest_size=8)
            for name in sorted(bones):
                h.update(name.encode())
                h.update(struct.pack(">7f", *bones[name]))
            frames.append([at, h.hexdigest()])
            bones = {}
print(json.dumps({"kernel_timestamps": kernel_ts, "frames": frames, "blends": blends}), flush=True)
