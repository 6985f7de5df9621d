"""A VMC sender written with python-osc (no koma code): sends FRAMES frames of a 55-bone
Unity humanoid at 60 fps to PORT, one bundle per frame with /VMC/Ext/T and /VMC/Ext/OK last."""
import math
import socket
import sys
import time

from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder

port, count = int(sys.argv[1]), int(sys.argv[2])
BONES = ["Hips", "Spine", "Chest", "UpperChest", "Neck", "Head", "LeftShoulder", "LeftUpperArm", "LeftLowerArm", "LeftHand",
         "RightShoulder", "RightUpperArm", "RightLowerArm", "RightHand", "LeftUpperLeg", "LeftLowerLeg", "LeftFoot", "LeftToes",
         "RightUpperLeg", "RightLowerLeg", "RightFoot", "RightToes", "LeftEye", "RightEye", "Jaw"]
for side in ("Left", "Right"):
    for finger in ("Thumb", "Index", "Middle", "Ring", "Little"):
        for seg in ("Proximal", "Intermediate", "Distal"):
            BONES.append(f"{side}{finger}{seg}")
assert len(BONES) == 55
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

def msg(addr, *args):
    b = OscMessageBuilder(address=addr)
    for a in args:
        b.add_arg(a)
    return b.build()

t0 = time.monotonic()
for f in range(count):
    t = f / 60.0
    b = OscBundleBuilder(IMMEDIATELY)
    b.add_content(msg("/VMC/Ext/Root/Pos", "root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0))
    for i, name in enumerate(BONES):
        # A swing that starts and stops: keys for koma to find.
        a = 0.6 * math.sin(2 * math.pi * 0.7 * t + i) * (0.5 + 0.5 * math.sin(2 * math.pi * 0.3 * t))
        b.add_content(msg("/VMC/Ext/Bone/Pos", name, 0.0, 0.1, 0.0, math.sin(a / 2), 0.0, 0.0, math.cos(a / 2)))
    b.add_content(msg("/VMC/Ext/T", float(t)))
    b.add_content(msg("/VMC/Ext/OK", 1))
    sock.sendto(b.build().dgram, ("127.0.0.1", port))
    delay = t0 + (f + 1) / 60.0 - time.monotonic()
    if delay > 0:
        time.sleep(delay)
