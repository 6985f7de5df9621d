"""Imports koma's glTF with Blender's own glTF importer, and the same take's limited BVH with
Blender's BVH importer, and compares them. Run:

  blender -b --factory-startup --python tools/blender_gltf_check.py -- OUT.glb LIMITED.bvh M

where M is the glTF's metres per BVH unit. Prints one line, `KOMA-GLTF {json}`, with:
bones (the glTF armature's bone names), interpolations (every keyframe's, as a set),
key_times (distinct keyframe times over all F-curves), action_seconds (the glTF action's
length), bvh_frames and fps, holds (drawings compared), skipped (holds shorter than a
source frame), and max_error_m / mean_error_m: how far each bone's head is, in the middle of
each hold, from the same bone of the BVH import (scaled to metres), in Blender's world.
tests/it/gltf.rs judges them. Blender's glTF importer needs numpy in the Python Blender runs
(Debian: python3-numpy)."""
import builtins
import json
import sys

_open = builtins.open


def _open_compat(f, mode="r", *a, **k):
    # Debian's Blender 3.4 BVH importer opens files with mode 'rU', which Python 3.11 rejects.
    return _open(f, mode.replace("U", ""), *a, **k)


builtins.open = _open_compat
import numpy  # noqa: E402

# Debian's Blender 3.4 glTF importer uses `numpy.bool`, which numpy 1.24 (Debian 12's)
# removed; it meant Python's bool.
if "bool" not in numpy.__dict__:
    numpy.bool = bool
import bpy  # noqa: E402

args = sys.argv[sys.argv.index("--") + 1:]
glb, bvh, scale = args[0], args[1], float(args[2])
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene

# The BVH first: it sets the scene's rate to the take's, which the glTF importer then uses
# to turn seconds into frames.
bpy.ops.import_anim.bvh(filepath=bvh, update_scene_fps=True, update_scene_duration=True)
bvh_ob = bpy.context.selected_objects[0]
bvh_act = bvh_ob.animation_data.action
bvh_first, bvh_last = (int(round(x)) for x in bvh_act.frame_range)
frame_time = scene.render.fps_base / scene.render.fps
fps = scene.render.fps

before = set(bpy.data.objects)
bpy.ops.import_scene.gltf(filepath=glb)
arm = [o for o in bpy.data.objects if o not in before and o.type == "ARMATURE"]
if len(arm) != 1:
    print("KOMA-GLTF", json.dumps({"error": "expected one armature, found %d" % len(arm)}))
    sys.exit(0)
arm = arm[0]
act = arm.animation_data.action

interpolations = set()
times = set()
for fc in act.fcurves:
    for kp in fc.keyframe_points:
        interpolations.add(kp.interpolation)
        times.add(round(kp.co.x, 4))
times = sorted(times)
start, end = act.frame_range


def heads(ob):
    return {pb.name: (ob.matrix_world @ pb.head) for pb in ob.pose.bones}


# The middle of each hold, as a source frame k (BVH scene frame bvh_first + k; glTF frame
# k * frame_time * fps). A hold shorter than a source frame has no source frame of its own.
samples = []
skipped = 0
for a, b in zip(times, times[1:]):
    k = int(round((a + b) / 2 / fps / frame_time))
    g = k * frame_time * fps
    if a <= g < b:
        samples.append((k, g))
    else:
        skipped += 1

bvh_pos = []
for k, _ in samples:
    scene.frame_set(bvh_first + k)
    bvh_pos.append(heads(bvh_ob))
gltf_pos = []
for _, g in samples:
    scene.frame_set(int(g), subframe=g - int(g))
    gltf_pos.append(heads(arm))

errors = []
worst = None
for (k, _), bp, gp in zip(samples, bvh_pos, gltf_pos):
    for name, p in gp.items():
        if name in bp:
            e = (bp[name] * scale - p).length
            errors.append(e)
            if worst is None or e > worst[0]:
                worst = (e, name, k)
compared = len({n for n in (gltf_pos[0] if gltf_pos else {}) if n in (bvh_pos[0] if bvh_pos else {})})

print("KOMA-GLTF", json.dumps({
    "bones": [b.name for b in arm.data.bones],
    "interpolations": sorted(interpolations),
    "key_times": len(times),
    "action_seconds": (end - start) / fps,
    "fps": fps,
    "bvh_frames": bvh_last - bvh_first + 1,
    "holds": len(samples),
    "skipped": skipped,
    "bones_compared": compared,
    "max_error_m": max(errors) if errors else None,
    "mean_error_m": sum(errors) / len(errors) if errors else None,
    "worst": worst and {"error_m": worst[0], "bone": worst[1], "source_frame": worst[2]},
}))
