"""``lightfall blender-script``: the path of the import script for Blender
(:mod:`lightfall.output.blender_import`), to run under Blender's Python."""

from __future__ import annotations

from pathlib import Path

#: The script, shipped in the package; lightfall never imports it (it needs ``bpy``).
SCRIPT = Path(__file__).resolve().parent.parent / "output" / "blender_import.py"


def register(sub) -> None:
    p = sub.add_parser("blender-script", help="print the path of the script that imports an output into Blender",
                       description="Print the path of the import script for Blender: run it under Blender's "
                       "Python as `python SCRIPT OUT.usdc [RENDER.png] [--frame F]` (the bpy module) or "
                       "`blender --background --python SCRIPT -- OUT.usdc [RENDER.png]`. It imports the output "
                       "and gives each instance its colour and its [output] primvars as point attributes "
                       "(Blender's own importer drops them), and renders a frame with Cycles when asked.")
    p.set_defaults(func=run)


def run(args) -> int:
    print(SCRIPT)
    return 0
