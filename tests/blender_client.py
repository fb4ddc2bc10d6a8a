"""Blender (the ``bpy`` module) as a client of a lightfall output; run by tests/test_blender.py in
a Python that has ``bpy`` (it bundles its own USD, so it runs in a process of its own):

    python blender_client.py REQUEST.json RESULT.json

The request names the USD file, the time codes to evaluate and a frame to render; the result
holds, at each time, the instances Blender draws (their count, positions and xyzw
orientations, in Blender's z-up world, in its instance order), and for the render with and without motion blur the pixels
covered (alpha > 0) of a small Cycles image. With ``"by_object": true`` it only lists, at each
time, the instance positions of each point cloud object (what each PointInstancer draws); with
``"script"`` (lightfall's import script) it imports through that script and returns each point
cloud's point attributes at ``"frame"``.
"""

import importlib.util
import json
import sys

import bpy
from mathutils import Vector


def instances(t: float) -> list:
    scene = bpy.context.scene
    whole = int(t // 1)
    scene.frame_set(whole, subframe=t - whole)
    graph = bpy.context.evaluated_depsgraph_get()
    out = []
    for i in graph.object_instances:
        if i.is_instance:
            loc, rot, _ = i.matrix_world.decompose()
            out.append([*loc, rot.x, rot.y, rot.z, rot.w])
    return out


def render(frame: int, blur: bool, lo, hi, path: str, shutter: float = 0.5) -> int:
    scene = bpy.context.scene
    scene.frame_set(frame)
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 4
    scene.cycles.use_denoising = False
    scene.render.resolution_x = scene.render.resolution_y = 96
    scene.render.film_transparent = True
    scene.render.use_motion_blur = blur
    scene.render.motion_blur_shutter = shutter  # 0.5: the output's shutter, frame -1/4 .. +1/4
    scene.render.filepath = path
    bpy.ops.render.render(write_still=True)
    image = bpy.data.images.load(path)
    alpha = list(image.pixels)[3::4]
    return sum(a > 0.02 for a in alpha)


def by_object(t: float) -> dict:
    """{point cloud object name: [[x, y, z] of each instance it draws]} at time code ``t``."""
    scene = bpy.context.scene
    whole = int(t // 1)
    scene.frame_set(whole, subframe=t - whole)
    graph = bpy.context.evaluated_depsgraph_get()
    out = {o.name: [] for o in bpy.data.objects if o.type == "POINTCLOUD"}
    for i in graph.object_instances:
        if i.is_instance and i.parent is not None and i.parent.name in out:
            out[i.parent.name].append(list(i.matrix_world.translation))
    return out


def attributes(script: str, usd: str, frame: int) -> dict:
    """Import ``usd`` with lightfall's import script; {object: {attribute: flat values}} at ``frame``."""
    spec = importlib.util.spec_from_file_location("lightfall_blender_import", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.load(usd)
    bpy.context.scene.frame_set(frame)
    out = {}
    for o in bpy.data.objects:
        if o.type != "POINTCLOUD":
            continue
        out[o.name] = {}
        for a in o.data.attributes:
            field = {"FLOAT_COLOR": "color", "FLOAT_VECTOR": "vector", "FLOAT2": "vector"}.get(a.data_type, "value")
            width = {"FLOAT_COLOR": 4, "FLOAT_VECTOR": 3, "FLOAT2": 2, "QUATERNION": 4}.get(a.data_type, 1)
            if a.data_type == "QUATERNION":
                continue
            values = [0.0] * (len(a.data) * width)
            a.data.foreach_get(field, values)
            out[o.name][a.name] = values
    module.stop_following()
    return out


def main(request_path: str, result_path: str) -> None:
    req = json.loads(open(request_path).read())
    if req.get("script"):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        open(result_path, "w").write(json.dumps(attributes(req["script"], req["usd"], req["frame"])))
        return
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.usd_import(filepath=req["usd"])
    if req.get("by_object"):
        open(result_path, "w").write(json.dumps({str(float(t)): by_object(t) for t in req["times"]}))
        return
    out = {"times": {}, "objects": sorted(o.type for o in bpy.data.objects)}
    for t in req["times"]:
        out["times"][str(float(t))] = instances(t)
    pts = [p[:3] for p in out["times"][str(float(req["render_frame"]))]]
    lo = [min(p[i] for p in pts) for i in range(3)]
    hi = [max(p[i] for p in pts) for i in range(3)]
    centre = Vector([(a + b) / 2 for a, b in zip(lo, hi)])
    size = max(b - a for a, b in zip(lo, hi)) + 0.5
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    bpy.context.scene.collection.objects.link(cam)
    cam.location = centre + Vector((0.0, -2.2 * size, 0.0))
    cam.rotation_euler = (1.5708, 0.0, 0.0)
    bpy.context.scene.camera = cam
    sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
    bpy.context.scene.collection.objects.link(sun)
    out["covered_still"] = render(req["render_frame"], False, lo, hi, req["image"].replace(".png", "_still.png"))
    out["covered_blur"] = render(req["render_frame"], True, lo, hi, req["image"])
    open(result_path, "w").write(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[-2], sys.argv[-1])
