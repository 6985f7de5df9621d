"""The receiver a user would otherwise write: python-osc + numpy, doing per-bone speed
(quaternion angle), a causal moving average, the paper's key rule with a lookahead, and a
held pose per sender. Prints "PORT <n>", then after IDLE quiet seconds one JSON line:
frames processed, keys found, per-sender frame counts."""
import json
import socket
import sys
from collections import defaultdict, deque

import numpy as np
from pythonosc.osc_packet import OscPacket

idle = float(sys.argv[1]) if len(sys.argv) > 1 else 1.5
WINDOW, K = 20, 15
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
sock.bind(("127.0.0.1", 0))
print("PORT", sock.getsockname()[1], flush=True)
sock.settimeout(10.0)


class Stream:
    def __init__(self):
        self.bones = {}
        self.prev = None
        self.speeds = deque(maxlen=WINDOW)
        self.filtered = deque(maxlen=K + 2)
        self.frames = 0
        self.keys = 0
        self.held = None

    def frame(self):
        q = np.array(list(self.bones.values()), dtype=np.float64)
        if self.prev is not None and self.prev.shape == q.shape:
            d = np.abs(np.sum(q * self.prev, axis=1)).clip(0, 1)
            self.speeds.append(2 * np.arccos(d) * 100.0)
            y = np.mean(self.speeds, axis=0)
            self.filtered.append(y)
            if len(self.filtered) == K + 2:
                f = np.array(self.filtered)
                a0, a1 = f[1] - f[0], f[2] - f[1]
                cand = ((a0 < 0) & (a1 > 0)) | ((a0 == 0) & (a1 > 0)) | ((a0 < 0) & (a1 == 0))
                later = np.all(f[2:] > f[1], axis=0)
                k = cand & later
                self.keys += int(k.sum())
                if k.any():
                    self.held = q.copy()
        self.prev = q
        self.frames += 1


streams = defaultdict(Stream)
while True:
    try:
        data, addr = sock.recvfrom(65536)
    except socket.timeout:
        break
    sock.settimeout(idle)
    s = streams[addr]
    for tm in OscPacket(data).messages:
        m = tm.message
        if m.address == "/VMC/Ext/Bone/Pos":
            s.bones[m.params[0]] = m.params[4:8]
        elif m.address == "/VMC/Ext/OK":
            s.frame()
print(json.dumps({"frames": sum(s.frames for s in streams.values()), "keys": sum(s.keys for s in streams.values()), "senders": len(streams)}), flush=True)
