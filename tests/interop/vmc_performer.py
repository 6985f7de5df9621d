"""A VMC performer written with python-osc (no koma code): plays a capture's Unity-bone frames
(from DATA, written by the test) to 127.0.0.1:PORT at FPS, paced on its own clock, each frame
one bundle of /VMC/Ext/Root/Pos, /VMC/Ext/Bone/Pos per bone, then /VMC/Ext/T (unless
--no-time) and /VMC/Ext/OK. Optionally it pauses (--stall-at K --stall-s S: S seconds before
frame K, its clock going on) and sends a blend shape every N frames in its own datagram
(/VMC/Ext/Blend/Val "Koma" <frame> + /VMC/Ext/Blend/Apply). At the end it prints one JSON
line: per frame its scheduled and actual send times (ns, CLOCK_REALTIME, the clock the
marionette's kernel receive timestamps use) and a digest of its bone values as sent (f32), and
each blend shape's send time.

DATA: one JSON header line {"names": [...], "frames": N}, then N × len(names) × 7 little-endian
f32 (position xyz, quaternion xyzw per bone)."""
import argparse
import gc
import hashlib
import json
import os
import socket
import struct
import time

from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder

# Run at the priority a user's app has (nice 0) even when the test runner was niced to
# make room for builds (allowed to root, as CI runs; otherwise as inherited).
try:
    if os.getpriority(os.PRIO_PROCESS, 0) > 0:
        os.setpriority(os.PRIO_PROCESS, 0, 0)
except OSError:
    pass
ap = argparse.ArgumentParser()
ap.add_argument("--port", type=int, required=True)
ap.add_argument("--data", required=True)
ap.add_argument("--fps", type=float, required=True)
ap.add_argument("--frames", type=int, default=0, help="0 = all")
ap.add_argument("--no-time", action="store_true")
ap.add_argument("--stall-at", type=int, default=-1)
ap.add_argument("--stall-s", type=float, default=0.0)
ap.add_argument("--blend-every", type=int, default=0)
a = ap.parse_args()

with open(a.data, "rb") as f:
    header = json.loads(f.readline())
    raw = f.read()
names = header["names"]
count = header["frames"] if a.frames <= 0 else min(a.frames, header["frames"])
per = len(names) * 7
frames = [struct.unpack_from("<%df" % per, raw, k * per * 4) for k in range(count)]


def msg(addr, *args):
    b = OscMessageBuilder(address=addr)
    for x in args:
        b.add_arg(x)
    return b.build()


def digest(values):
    """The bone values as f32 bytes, bones in name order (the marionette computes the same)."""
    h = hashlib.blake2b(digest_size=8)
    for name, i in sorted((n, i) for i, n in enumerate(names)):
        h.update(name.encode())
        h.update(struct.pack(">7f", *values[7 * i: 7 * i + 7]))
    return h.hexdigest()


sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
period_ns = round(1e9 / a.fps)
# Every datagram is built before the clock starts, so the paced loop is a sleep and a send:
# the performer keeps its schedule on a busy machine.
planned = []
for k, values in enumerate(frames):
    b = OscBundleBuilder(IMMEDIATELY)
    b.add_content(msg("/VMC/Ext/Root/Pos", "root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0))
    for i, name in enumerate(names):
        b.add_content(msg("/VMC/Ext/Bone/Pos", name, *values[7 * i: 7 * i + 7]))
    offset = k * period_ns + (round(a.stall_s * 1e9) if 0 <= a.stall_at <= k else 0)
    if not a.no_time:
        b.add_content(msg("/VMC/Ext/T", offset / 1e9))
    b.add_content(msg("/VMC/Ext/OK", 1))
    blend = None
    if a.blend_every and k % a.blend_every == 0:
        bb = OscBundleBuilder(IMMEDIATELY)
        bb.add_content(msg("/VMC/Ext/Blend/Val", "Koma", float(k)))
        bb.add_content(msg("/VMC/Ext/Blend/Apply"))
        blend = (float(k), bb.build().dgram)
    planned.append((offset, b.build().dgram, digest(values), blend))
gc.disable()
log, blends = [], []
start_ns = time.time_ns() + 50_000_000
target = ("127.0.0.1", a.port)
for offset, dgram, d, blend in planned:
    sched = start_ns + offset
    # Paced on the clock: never early, lateness never accumulates.
    while True:
        left = sched - time.time_ns()
        if left <= 0:
            break
        time.sleep(left / 1e9 if left > 2_000_000 else left / 2e9)
    sent = time.time_ns()
    sock.sendto(dgram, target)
    log.append([sched, sent, d])
    if blend:
        blends.append([time.time_ns(), blend[0]])
        sock.sendto(blend[1], target)
print(json.dumps({"start_ns": start_ns, "period_ns": period_ns, "frames": log, "blends": blends}), flush=True)
