"""Run inside Blender: import BVH files and write every pose bone's head per frame as JSON.

    blender -b --factory-startup --python blender_bvh.py -- OUT.json FILE.bvh [FILE.bvh ...]

Each file is imported into an empty scene with ``bpy.ops.import_anim.bvh`` (its defaults: BVH
-Z forward and Y up become Blender's -Y and Z, scale 1, native Euler order), the scene's frame
rate and range taken from the file. OUT.json: {"axis_conversion": 4x4 list, "files": {path:
{"names": [bone], "heads": [[[x, y, z] per bone] per frame], "fps": float, "frames": int}}}.

Debian's Blender 3.4.1 runs its BVH importer on Python 3.11, which no longer accepts the
``'rU'`` mode that importer opens files with (ValueError: invalid mode: 'rU'); the importer's
``open`` is wrapped to drop the ``U`` (universal newlines are Python 3's default anyway).
"""

import builtins
import json
import sys

import bpy
import io_anim_bvh.import_bvh as import_bvh
from bpy_extras.io_utils import axis_conversion


def _open(file, mode="r", *args, **kwargs):
    return builtins.open(file, mode.replace("U", ""), *args, **kwargs)


import_bvh.open = _open  # the importer looks `open` up in its module first


def heads(path):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_anim.bvh(
        filepath=path,
        axis_forward="-Z",
        axis_up="Y",
        global_scale=1.0,
        rotate_mode="NATIVE",
        update_scene_fps=True,
        update_scene_duration=True,
    )
    scene = bpy.context.scene
    arm = next(o for o in scene.objects if o.type == "ARMATURE")
    names = [b.name for b in arm.pose.bones]
    n_frames = len(arm.animation_data.action.fcurves[0].keyframe_points)
    frames = []
    for f in range(scene.frame_start, scene.frame_start + n_frames):
        scene.frame_set(f)
        frames.append([list(arm.matrix_world @ arm.pose.bones[n].head) for n in names])
    fps = scene.render.fps / scene.render.fps_base
    return {"names": names, "heads": frames, "fps": fps, "frames": n_frames}


def main(argv):
    out, files = argv[0], argv[1:]
    matrix = axis_conversion(from_forward="-Z", from_up="Y").to_4x4()
    result = {"axis_conversion": [list(row) for row in matrix], "files": {}}
    for path in files:
        result["files"][path] = heads(path)
    with open(out, "w") as f:
        json.dump(result, f)


main(sys.argv[sys.argv.index("--") + 1 :])
