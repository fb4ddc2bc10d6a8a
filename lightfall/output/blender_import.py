"""Import a lightfall output into Blender with its colours and primvars.

Run under Blender's Python (the ``bpy`` module, or Blender itself); lightfall never imports
this file, ``lightfall blender-script`` prints its path::

    python SCRIPT OUT.usdc [RENDER.png] [--frame F]
    blender --background --python SCRIPT -- OUT.usdc [RENDER.png] [--frame F]

Blender 4.5's USD importer turns each ``UsdGeom.PointInstancer`` into a point cloud that
instances its prototypes with Geometry Nodes; the point cloud carries ``position``,
``orientation``, ``scale``, ``proto_index`` and ``mask`` (from ``invisibleIds``), and no
primvar: every instance renders with the material's fallback colour. This script imports the
file (``bpy.ops.wm.usd_import``), then reads each instancer's per-instance primvars with the
USD library Blender bundles (``pxr``) and adds them to its point cloud as point attributes of
the same name (``displayColor``, the ``[output] primvars``: ``random``, ``regime``, ``size``,
``age``, ``landed``, ``primitive``, an emitter's own), so that they reach the instances; the
time-varying ones are re-read at every frame change (a handler of this session). Attribute nodes
of the prototypes' materials that read one of them are switched to the ``Instancer`` type, so
the material's colour is each instance's ``displayColor``. With ``RENDER.png`` it renders frame
``F`` (default: the middle of the shot) with Cycles on the CPU through a camera framing the
instances.
"""

from __future__ import annotations

import glob
import math
import os
import sys

import bpy
from mathutils import Vector

#: Point attribute type of a primvar, by its USD value type.
ATTRIBUTE_TYPES = {"float[]": "FLOAT", "double[]": "FLOAT", "int[]": "INT", "int64[]": "INT", "bool[]": "BOOLEAN",
                   "float2[]": "FLOAT2", "float3[]": "FLOAT_VECTOR", "color3f[]": "FLOAT_COLOR",
                   "vector3f[]": "FLOAT_VECTOR", "normal3f[]": "FLOAT_VECTOR", "point3f[]": "FLOAT_VECTOR",
                   "float4[]": "FLOAT_COLOR", "color4f[]": "FLOAT_COLOR"}
#: The value field of each attribute type's elements (foreach_set), and its width.
FIELDS = {"FLOAT": ("value", 1), "INT": ("value", 1), "BOOLEAN": ("value", 1), "FLOAT2": ("vector", 2),
          "FLOAT_VECTOR": ("vector", 3), "FLOAT_COLOR": ("color", 4)}
#: The frame-change handlers :func:`load` installed (removed by :func:`stop_following`).
HANDLERS: list = []


def usd_module():
    """``pxr`` as Blender bundles it (on the path in Blender; beside the bpy module's own Python
    otherwise)."""
    try:
        import pxr  # noqa: F401
    except ImportError:
        for folder in glob.glob(os.path.join(bpy.utils.system_resource("PYTHON"), "lib", "python*", "site-packages")):
            if folder not in sys.path:
                sys.path.append(folder)
    from pxr import Usd, UsdGeom

    return Usd, UsdGeom


def instancer_objects(stage, UsdGeom) -> list:
    """(point cloud object, PointInstancer) pairs: each instancer of the stage and the object
    Blender made of it (named by its cache modifier's prim path, else by the prim's name and
    instance count)."""
    clouds = [o for o in bpy.data.objects if o.type == "POINTCLOUD"]
    by_path = {}
    for o in clouds:
        for m in o.modifiers:
            if m.type == "MESH_SEQUENCE_CACHE" and m.object_path:
                by_path[m.object_path] = o
    out, used = [], set()
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.PointInstancer):
            continue
        inst = UsdGeom.PointInstancer(prim)
        obj = by_path.get(str(prim.GetPath()))
        if obj is None:
            n = len(inst.GetProtoIndicesAttr().Get(stage.GetStartTimeCode()) or [])
            named = [o for o in clouds if o.name not in used and len(o.data.points) == n
                     and (o.name == prim.GetName() or o.name.startswith(prim.GetName() + "."))]
            obj = named[0] if named else None
        if obj is not None:
            used.add(obj.name)
            out.append((obj, inst))
    return out


def primvar_values(primvar, time, count: int, kind: str) -> list:
    """A per-instance primvar's values at ``time``, flat, as foreach_set wants them (colours
    with alpha 1)."""
    values = primvar.ComputeFlattened(time)
    if values is None or len(values) != count:
        return []
    field, width = FIELDS[kind]
    flat = []
    for v in values:
        row = list(v) if hasattr(v, "__len__") else [v]
        if kind == "FLOAT_COLOR" and len(row) == 3:
            row.append(1.0)
        flat.extend(float(x) if kind not in ("INT", "BOOLEAN") else int(x) for x in row[:width])
    return flat


def add_primvars(obj, inst, stage, UsdGeom, time) -> dict:
    """Add the instancer's per-instance primvars to ``obj``'s point cloud; returns
    {name: (attribute type, time-varying)}."""
    cloud = obj.data
    count = len(cloud.points)
    added = {}
    for pv in UsdGeom.PrimvarsAPI(inst.GetPrim()).GetPrimvarsWithValues():
        if pv.GetInterpolation() not in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying):
            continue
        kind = ATTRIBUTE_TYPES.get(str(pv.GetTypeName()))
        if kind is None:
            continue
        name = pv.GetPrimvarName()
        flat = primvar_values(pv, time, count, kind)
        if not flat:
            continue
        attr = cloud.attributes.get(name) or cloud.attributes.new(name, kind, "POINT")
        attr.data.foreach_set(FIELDS[kind][0], flat)
        added[name] = (kind, pv.ValueMightBeTimeVarying())
    cloud.update_tag()
    return added


def use_instance_attributes(names) -> int:
    """Switch the materials' Attribute nodes that read one of ``names`` to the Instancer type;
    returns how many were switched."""
    switched = 0
    for material in bpy.data.materials:
        for node in (material.node_tree.nodes if material.node_tree else ()):
            if node.bl_idname == "ShaderNodeAttribute" and node.attribute_name in names:
                node.attribute_type = "INSTANCER"
                switched += 1
    return switched


def load(path: str) -> dict:
    """Import ``path`` into an empty scene with its primvars; returns {object name: {primvar:
    (attribute type, time-varying)}}."""
    Usd, UsdGeom = usd_module()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.usd_import(filepath=os.path.abspath(path))
    stage = Usd.Stage.Open(os.path.abspath(path))
    scene = bpy.context.scene
    pairs = instancer_objects(stage, UsdGeom)
    report, animated = {}, []
    for obj, inst in pairs:
        added = add_primvars(obj, inst, stage, UsdGeom, Usd.TimeCode(scene.frame_current))
        report[obj.name] = added
        if any(varying for _, varying in added.values()):
            animated.append((obj.name, inst.GetPath()))
    use_instance_attributes({name for added in report.values() for name in added})
    if animated:
        def refresh(scene, *_):
            for name, prim_path in animated:
                obj = bpy.data.objects.get(name)
                if obj is not None:
                    add_primvars(obj, UsdGeom.PointInstancer(stage.GetPrimAtPath(prim_path)), stage, UsdGeom,
                                 Usd.TimeCode(scene.frame_current + scene.frame_subframe))

        bpy.app.handlers.frame_change_pre.append(refresh)
        HANDLERS.append(refresh)
    return report


def stop_following() -> None:
    """Remove the handlers that re-read the time-varying primvars at each frame change: the
    point clouds keep the values of the current frame. Done before a render from this script:
    with such a handler installed, the bpy module does not exit after a Cycles render (Blender
    4.5)."""
    while HANDLERS:
        handler = HANDLERS.pop()
        if handler in bpy.app.handlers.frame_change_pre:
            bpy.app.handlers.frame_change_pre.remove(handler)


def render(png: str, frame: int, *, size: int = 320, samples: int = 16) -> None:
    """Render ``frame`` to ``png`` (Cycles, CPU) through a camera that frames the instances,
    the primvars at that frame (:func:`stop_following` after going there)."""
    scene = bpy.context.scene
    scene.frame_set(frame)
    stop_following()
    graph = bpy.context.evaluated_depsgraph_get()
    pts = sorted((tuple(i.matrix_world.translation) for i in graph.object_instances if i.is_instance)) or [(0, 0, 0)]
    # frame the bulk of the instances (5 % to 95 % along each axis): a few strays do not shrink the rest
    lo = Vector([sorted(p[k] for p in pts)[int(0.05 * (len(pts) - 1))] for k in range(3)])
    hi = Vector([sorted(p[k] for p in pts)[int(0.95 * (len(pts) - 1))] for k in range(3)])
    centre, extent = (lo + hi) / 2, max((hi - lo).length, 0.05)
    cam = bpy.data.objects.new("lightfall_camera", bpy.data.cameras.new("lightfall_camera"))
    scene.collection.objects.link(cam)
    cam.location = centre + Vector((0.0, -1.2 * extent, 0.3 * extent))
    cam.rotation_euler = ((centre - cam.location).to_track_quat("-Z", "Y")).to_euler()
    cam.data.clip_start = 1e-3 * extent
    scene.camera = cam
    sun = bpy.data.objects.new("lightfall_sun", bpy.data.lights.new("lightfall_sun", "SUN"))
    sun.rotation_euler = (math.radians(50), 0.0, math.radians(30))
    sun.data.energy = 2.0
    scene.collection.objects.link(sun)
    world = bpy.data.worlds.new("lightfall_world")
    world.color = (0.25, 0.25, 0.25)
    scene.world = world
    scene.view_settings.view_transform = "Standard"  # the colours as authored (AgX desaturates bright ones)
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = False
    scene.render.resolution_x = scene.render.resolution_y = size
    scene.render.film_transparent = True
    scene.render.filepath = os.path.abspath(png)
    bpy.ops.render.render(write_still=True)


def main(argv: list[str]) -> None:
    args = argv[argv.index("--") + 1:] if "--" in argv else argv[1:]
    frame = None
    if "--frame" in args:
        i = args.index("--frame")
        frame = int(args[i + 1])
        del args[i:i + 2]
    if not args or len(args) > 2:
        raise SystemExit("usage: python SCRIPT OUT.usdc [RENDER.png] [--frame F]")
    report = load(args[0])
    for name, added in sorted(report.items()):
        print(f"{name}: " + (", ".join(f"{k} ({t.lower()}{', per frame' if v else ''})"
                                       for k, (t, v) in sorted(added.items())) or "no primvars"))
    if len(args) == 2:
        scene = bpy.context.scene
        render(args[1], frame if frame is not None else (scene.frame_start + scene.frame_end) // 2)
        print(f"rendered {args[1]}")


if __name__ == "__main__":
    main(sys.argv)
