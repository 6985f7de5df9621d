"""A VMC receiver written with python-osc (no koma code): prints "PORT <n>", then collects
frames until nothing arrives for IDLE seconds, and prints one JSON summary line."""
import json
import math
import socket
import sys

from pythonosc.osc_packet import OscPacket

idle = float(sys.argv[1]) if len(sys.argv) > 1 else 1.5
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
sock.bind(("127.0.0.1", 0))
print("PORT", sock.getsockname()[1], flush=True)
sock.settimeout(10.0)
frames, current, problems = [], [], []
max_norm_err = 0.0
while True:
    try:
        data = sock.recv(65536)
    except socket.timeout:
        break
    sock.settimeout(idle)
    for tm in OscPacket(data).messages:
        m = tm.message
        current.append(m.address)
        if m.address in ("/VMC/Ext/Root/Pos", "/VMC/Ext/Bone/Pos"):
            name, px, py, pz, qx, qy, qz, qw = m.params[:8]
            if not isinstance(name, str):
                problems.append("name not a string")
            n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
            max_norm_err = max(max_norm_err, abs(n - 1.0))
            if not all(math.isfinite(v) for v in (px, py, pz, qx, qy, qz, qw)):
                problems.append("non-finite value")
            current[-1] = (m.address, name, (px, py, pz))
        if m.address == "/VMC/Ext/OK":
            frames.append(current)
            current = []
first = frames[0] if frames else []
summary = {
    "frames": len(frames),
    "bones_per_frame": sorted({sum(1 for a in f if isinstance(a, tuple) and a[0] == "/VMC/Ext/Bone/Pos") for f in frames}),
    "root_first": all(isinstance(f[0], tuple) and f[0][0] == "/VMC/Ext/Root/Pos" for f in frames),
    "t_then_ok_last": all(f[-2:] == ["/VMC/Ext/T", "/VMC/Ext/OK"] for f in frames),
    "bone_names": [a[1] for a in first if isinstance(a, tuple) and a[0] == "/VMC/Ext/Bone/Pos"],
    # The first frame's bone local positions, by name.
    "bone_positions": {a[1]: a[2] for a in first if isinstance(a, tuple) and a[0] == "/VMC/Ext/Bone/Pos"},
    "max_quat_norm_error": max_norm_err,
    "problems": sorted(set(problems)),
}
print(json.dumps(summary), flush=True)
