"""Imports a BVH with Blender's own importer (run: blender -b --factory-startup --python
tools/blender_import_check.py -- FILE.bvh) and prints one line:
KOMA-BLENDER <bones> <first frame> <last frame> <frames where the pose changes>
The tests compare it with what koma wrote."""
import builtins
import sys

_open = builtins.open


def _open_compat(f, mode="r", *a, **k):
    # Debian's Blender 3.4 importer opens files with mode 'rU', which Python 3.11 rejects.
    return _open(f, mode.replace("U", ""), *a, **k)


builtins.open = _open_compat
import bpy  # noqa: E402

path = sys.argv[sys.argv.index("--") + 1]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_anim.bvh(filepath=path, update_scene_fps=False, update_scene_duration=True)
ob = bpy.context.selected_objects[0]
act = ob.animation_data.action
first, last = (int(x) for x in act.frame_range)
changes = 0
prev = None
for f in range(first, last + 1):
    cur = tuple(round(fc.evaluate(f), 5) for fc in act.fcurves)
    if prev is not None and cur != prev:
        changes += 1
    prev = cur
print("KOMA-BLENDER", len(ob.data.bones), first, last, changes)
