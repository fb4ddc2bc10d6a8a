"""``lightfall assemble SCENE -o OUT``: the output stage of a farm job from its chunk files."""

from __future__ import annotations

import json
from pathlib import Path

from lightfall.cli.run import add_scene_arguments, check_summary_path, default_output, load
from lightfall.output.farm import assemble
from lightfall.scene.schema import check_output
from lightfall.shot.assets import replacing


def register(sub) -> None:
    p = sub.add_parser("assemble", help="write a farm job's output from its chunk files",
                       description="Write the output stage (the scene, its constants, the chunk files of "
                       "`lightfall run --frame-range` as value clips, their manifest) after checking that every "
                       "chunk is there, complete, and of this scene and lightfall version.")
    add_scene_arguments(p, of_tasks=True)
    p.set_defaults(writers=None, frames_per_clip=None)
    p.add_argument("--partial", action="store_true", help="write the stage even if chunks are missing or invalid "
                   "(their frames hold the nearest chunk's values)")
    p.add_argument("--format", choices=("usdc", "usda"), help="USD encoding of the output (default: from its name)")
    p.add_argument("--summary-json", metavar="FILE", help="also write the summary as JSON")
    p.set_defaults(func=run)


def run(args) -> int:

    scene = load(args)
    out = Path(args.output) if args.output else default_output(scene, args.scene)
    check_output(scene, out, args.scene)
    summary_path = check_summary_path(args.summary_json)
    summary = assemble(scene, out, partial=args.partial, format=args.format)
    missing = f"; without {', '.join(summary['missing'])}" if summary["missing"] else ""
    print(f"wrote {out} from {len(summary['chunks'])} chunks in {Path(summary['clip_folder']).name}/{missing} "
          f"({summary['seconds']:.2f} s)")
    if summary_path is not None:
        with replacing(summary_path, "--summary-json") as tmp:
            tmp.write_text(json.dumps(summary, indent=1))
    return 0
