"""``lightfall preview SCENE_OR_USD -o FILE.png``: paths and instances at a glance."""

from __future__ import annotations

from pathlib import Path

from lightfall.analysis import preview
from lightfall.cli.run import pick_device
from lightfall.errors import LightfallError
from lightfall.scene.schema import load_scene


def register(sub) -> None:
    p = sub.add_parser("preview", help="draw a picture of a scene's (or a USD file's) paths",
                       description="Side and top views of a sample of bodies' paths, coloured by primitive "
                       "motion, and a strip of frames of the instances. Give a scene (.toml: simulates the "
                       "sample, exactly as in the full run) or a USD file written by lightfall run.")
    p.add_argument("input", help="scene .toml or .usdc/.usda")
    p.add_argument("-o", "--output", required=True, help="PNG to write")
    p.add_argument("--bodies", type=int, default=48, help="how many bodies to draw (default 48)")
    p.add_argument("--strobe", type=int, default=2,
                   help="how many of them to draw to scale at every frame, side and top view (default 2; 0: none)")
    p.add_argument("--frames", type=int, help="frames to simulate for a scene (default: the scene's)")
    p.add_argument("--device", help="cpu or cuda:0")
    p.set_defaults(func=run)


def run(args) -> int:

    src = Path(args.input)
    if not src.is_file():
        raise LightfallError(f"input: {str(src)!r} is not a file; a scene .toml or a .usdc/.usda is required")
    if args.bodies < 1:
        raise LightfallError(f"--bodies: {args.bodies} must be >= 1")
    if args.strobe < 0:
        raise LightfallError(f"--strobe: {args.strobe} must be >= 0")
    if src.suffix.lower() == ".toml":

        scene = load_scene(src, {"scene.frames": args.frames} if args.frames else None,
                           given_as={"scene.frames": "--frames"})
        paths = preview.scene_paths(scene, args.bodies, device=pick_device(args.device))
    elif src.suffix.lower() in (".usd", ".usdc", ".usda"):
        paths = preview.usd_paths(src, args.bodies)
    else:
        raise LightfallError(f"input: {str(src)!r} must be a .toml scene or a .usd/.usdc/.usda file")
    out = preview.draw(paths, args.output, strobe=args.strobe)
    print(f"wrote {out}")
    return 0
