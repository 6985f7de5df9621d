"""Reads a BVH file with bvhio (an independent parser from PyPI) and prints JSON: joint
count, frame count, frame time, and the root position and every joint's rotation
(quaternion w x y z) at the frames asked for."""
import json
import sys

import bvhio

path, frames = sys.argv[1], [int(x) for x in sys.argv[2].split(",")]
bvh = bvhio.readAsBvh(path)
joints = []

def walk(j):
    joints.append(j)
    for c in j.Children:
        walk(c)

walk(bvh.Root)
out = {"joints": [j.Name for j in joints], "frames": bvh.FrameCount, "frame_time": bvh.FrameTime, "samples": []}
for f in frames:
    root = joints[0].Keyframes[f]
    out["samples"].append({
        "frame": f,
        "root_position": [root.Position.x, root.Position.y, root.Position.z],
        "rotations": [[k.Rotation.w, k.Rotation.x, k.Rotation.y, k.Rotation.z] for k in (j.Keyframes[f] for j in joints)],
    })
print(json.dumps(out))
