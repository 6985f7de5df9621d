#!/usr/bin/env python3
"""Writes the small hand-made BVH fixtures in tests/fixtures/ (no dependencies).

swing.bvh: a three-joint arm at 30 fps, 3 s. The shoulder holds, swings 90 degrees with an
ease-in-out between 0.5 s and 1.2 s, holds, swings back between 2.0 s and 2.6 s, holds.
The elbow follows at half the angle. Keys belong where each swing starts and stops.
"""
import math, os

def smooth(x):
    x = min(max(x, 0.0), 1.0)
    return x * x * (3 - 2 * x)

def shoulder(t):
    if t < 2.0:
        return 90.0 * smooth((t - 0.5) / 0.7)
    return 90.0 * (1 - smooth((t - 2.0) / 0.6))

here = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures")
with open(os.path.join(here, "swing.bvh"), "w", newline="\n") as f:
    f.write("HIERARCHY\nROOT Hips\n{\n\tOFFSET 0 0 0\n\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n")
    f.write("\tJOINT Shoulder\n\t{\n\t\tOFFSET 0 10 0\n\t\tCHANNELS 3 Zrotation Xrotation Yrotation\n")
    f.write("\t\tJOINT Elbow\n\t\t{\n\t\t\tOFFSET 5 0 0\n\t\t\tCHANNELS 3 Zrotation Xrotation Yrotation\n")
    f.write("\t\t\tEnd Site\n\t\t\t{\n\t\t\t\tOFFSET 5 0 0\n\t\t\t}\n\t\t}\n\t}\n}\n")
    n = 91
    f.write(f"MOTION\nFrames: {n}\nFrame Time: 0.0333333\n")
    for i in range(n):
        t = i / 30.0
        s = shoulder(t)
        f.write(f"0 90 0 0 0 0 {s:.4f} 0 0 {s / 2:.4f} 0 0\n")
