"""``lightfall run SCENE -o OUT.usdc``: simulate a scene and stream it to USD."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import warp as wp

from lightfall.cli import positive_float
from lightfall.errors import LightfallError
from lightfall.output.farm import chunk_path, chunk_problem, parse_frame_range
from lightfall.output.run import run_scene
from lightfall.scene.schema import FRAMES_PER_CLIP, MAX_WRITERS, check_output, load_scene, scaled
from lightfall.signals import Interrupted, signal_guard


def register(sub) -> None:
    p = sub.add_parser("run", help="simulate a scene and write a USD PointInstancer animation",
                       description="Simulate every body of a scene file and stream the frames to a USD "
                       "file (.usdc crate by default) for USD clients (Blender, Houdini, usdview; Maya through a maya-usd proxy shape).")
    add_scene_arguments(p)
    p.add_argument("--device", help="cpu or cuda:0 (default: the GPU when there is one)")
    p.add_argument("--format", choices=("usdc", "usda"), help="USD encoding (default: from the file name or scene)")
    p.add_argument("--writers", type=int, help=f"USD writer processes, 1 .. {MAX_WRITERS}: 1 = one file (default: the scene's); "
                   "W > 1 writes value clips in parallel into <stem>.clips.<tag>/ beside the output")
    p.add_argument("--frames-per-clip", type=int, help=f"frames per value clip with --writers > 1 (default {FRAMES_PER_CLIP})")
    p.add_argument("--motion-samples", type=int, help="time samples per frame across the shutter (frame -1/4 .. "
                   "+1/4), 1 .. 3, each simulated at its time (default: the scene's [output] motion_samples)")
    p.add_argument("--frame-range", metavar="A-B", help="a farm task: simulate from the start, write frames A..B "
                   "(time codes) into their chunk file <stem>.clips.<suffix>-chunks/<stem>.<A>_<B>.usdc beside the output "
                   "(then: lightfall assemble)")
    p.add_argument("--resume", action="store_true", help="with --frame-range: skip the task if its chunk file is "
                   "already complete and valid for this scene and version (a job's rerun)")
    p.add_argument("--summary-json", metavar="FILE", help="also write the run summary as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def add_scene_arguments(p, *, of_tasks: bool = False) -> None:
    """The scene, the output and the overrides :func:`load` reads: ``lightfall run``'s, and
    (``of_tasks``) those a farm job's tasks and its assembly must share."""
    given = ", as given to the tasks" if of_tasks else ""
    p.add_argument("scene", help="scene file (.toml), " + ("the one the tasks ran" if of_tasks
                                                            else "e.g. scenes/leaf_in_air.toml"))
    p.add_argument("-o", "--output", help="output .usdc / .usda (default: the scene's [output] path)")
    p.add_argument("--frames", type=int, help=f"number of frames (overrides the scene){given}")
    p.add_argument("--seed", type=int, help=f"random seed (overrides the scene){given}")
    p.add_argument("--count-scale", type=positive_float, default=1.0, help=f"multiply every emitter's count{given}")


def pick_device(name):

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    if name is None:
        return wp.get_device("cuda:0" if wp.is_cuda_available() else "cpu")
    try:
        return wp.get_device(name)
    except (RuntimeError, ValueError) as e:
        raise LightfallError(f"--device: {name!r} is not available here ({e}); allowed: "
                             + ", ".join(["cpu"] + [str(d) for d in wp.get_cuda_devices()])) from None


def load(args):
    """The scene of ``args``: the command line's --frames, --seed, --writers and
    --frames-per-clip replace the file's keys and are validated with them."""

    flags = {"scene.frames": ("--frames", args.frames), "scene.seed": ("--seed", args.seed),
             "output.writers": ("--writers", args.writers),
             "output.frames_per_clip": ("--frames-per-clip", args.frames_per_clip),
             "output.motion_samples": ("--motion-samples", getattr(args, "motion_samples", None))}
    overrides = {key: value for key, (_, value) in flags.items() if value is not None}
    scene = load_scene(args.scene, overrides or None, given_as={key: flag for key, (flag, _) in flags.items()})
    if args.count_scale != 1.0:
        scene = scaled(scene, args.count_scale)
    return scene


def default_output(scene, scene_file) -> Path:
    """The output of a run without ``-o``: the scene's ``[output] path`` (default
    ``<name>.<format>``), relative to the working directory. It must lie inside the working
    directory or the scene file's folder: a scene read from elsewhere (a name with ``..``, an
    absolute path) cannot write, replace or delete files anywhere else."""
    out = Path(scene.output.path)
    where = Path(os.path.abspath(out))
    roots = [Path.cwd().resolve(), Path(os.path.abspath(scene_file)).parent.resolve()]
    if not any(where.parent == r or r in where.parent.parents for r in roots):
        key = "output.path" if scene.output.path != Path(f"{scene.name}.{scene.output.format}") else "scene.name"
        raise LightfallError(f"{key}: {str(out)!r} would write outside the working directory and the scene's "
                             "folder; give -o to write there")
    return out


def check_summary_path(name: str | None) -> Path | None:
    """``--summary-json``'s file, checked before the run: its folder exists and is writable, and
    the file, if there, is a writable regular file."""
    if name is None:
        return None
    p = Path(name)
    folder = p.parent if str(p.parent) else Path(".")
    why = None
    if not folder.is_dir():
        why = f"the folder {str(folder)!r} does not exist"
    elif p.exists() and not p.is_file():
        why = "it exists and is not a regular file"
    elif not os.access(p if p.exists() else folder, os.W_OK):
        why = "it is not writable here"
    if why:
        raise LightfallError(f"--summary-json: {name!r} cannot be written ({why}); nothing was run")
    return p


def run(args) -> int:

    scene = load(args)
    out = Path(args.output) if args.output else default_output(scene, args.scene)
    check_output(scene, out, args.scene)
    summary_path = check_summary_path(args.summary_json)
    frame_range = None
    if args.frame_range is not None:  # a farm task: its chunk file instead of the output (lightfall.output.farm)

        if args.writers not in (None, 1):
            raise LightfallError(f"--writers: {args.writers} with --frame-range; a task writes one chunk file, "
                                 "allowed: 1 (run more tasks instead)")
        frame_range = parse_frame_range(args.frame_range, scene)
        out = chunk_path(out, frame_range)
        if args.resume and chunk_problem(out, scene, frame_range) is None:
            print(f"{out}: complete and valid for this scene; task skipped (--resume)")
            return 0
    elif args.resume:
        raise LightfallError("--resume: only with --frame-range (a farm task)")
    device = pick_device(args.device)
    try:
        with signal_guard:  # a signal after the output was replaced ends nothing: the run succeeded
            summary = run_scene(scene, out, device=device, format=args.format, progress=not args.no_progress,
                                **({"frame_range": frame_range, "writers": 1} if frame_range else {}))
            report(summary, out)
            if summary_path is not None:
                try:
                    summary_path.write_text(json.dumps(summary, indent=1))
                except OSError as e:
                    raise LightfallError(f"--summary-json: writing {str(summary_path)!r} failed ({e.strerror or e}); "
                                         f"the output {str(out)!r} was written") from None
    except Interrupted as e:
        print(f"lightfall: interrupted ({e}); nothing was written to {out}", file=sys.stderr)
        return 128 + e.signum
    except OSError as e:
        raise LightfallError(f"output: writing {str(out)!r} failed ({e.strerror or e}); nothing was written there") from None
    return 0


def report(summary: dict, out: Path) -> None:
    """Print a run's summary (a few lines)."""
    print(f"{summary['bodies']} bodies x {summary['frames']} frames in {summary['wall_s']:.2f} s "
          f"({summary['body_frames_per_s']:.3g} body-frames/s, {summary['frames_per_s']:.3g} frames/s) on {summary['device']}")
    print(f"  simulate {summary['simulate_s']:.2f} s, copy {summary['copy_s']:.2f} s, USD write {summary['write_s']:.2f} s, "
          f"set-up {summary['setup_s']:.2f} s")
    w = summary["usd_write"]
    if summary["writers"] > 1:
        print(f"  {summary['writers']} writer processes: prepare {w['prepare_s']:.2f} s, author {w['author_s']:.2f} s, "
              f"save {w['save_s']:.2f} s (summed over them); here: copy to shared memory {w['copy_s']:.2f} s, "
              f"waiting for a free slot or the end {w['wait_s']:.2f} s")
    if summary["motion_samples"] > 1 or summary["accelerations"]:
        print(f"  {summary['motion_samples']} motion sample(s) a frame (frame -1/4 .. +1/4), "
              + ("with" if summary["accelerations"] else "without") + " accelerations; the sub-frame samples "
              "are simulated in 'copy'")
    print(f"  frame loop {summary['loop_frames_per_s']:.3g} frames/s ({summary['loop_body_frames_per_s']:.3g} body-frames/s)")
    print(f"  wrote {out}" + (f" + {Path(summary['clip_folder']).name}/" if summary["clip_folder"] else "")
          + f" ({summary['file_bytes'] / 2**20:.2f} MiB)")
    for layer in summary.get("detach_layers", []):
        print(f"  wrote {layer} (hides the detached instances on the source: compose it with the output)")
    if summary.get("rest_layer"):
        print(f"  wrote {summary['rest_layer']} (the settled pile: a static PointInstancer)")
