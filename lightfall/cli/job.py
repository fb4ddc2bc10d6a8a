"""``lightfall job SCENE -o OUT --chunk N --format openjd|opencue --job-dir DIR``: a farm job
of frame-chunked tasks and their assembly (docs/design.md §14).

``openjd``: a job bundle, ``DIR/template.yaml``, an Open Job Description template
(``jobtemplate-2023-09`` with the ``TASK_CHUNKING`` extension): a step ``Chunks`` whose
``CHUNK[INT]`` parameter ``Frame`` hands each task a contiguous range of N frames, and a step
``Assemble`` that depends on it. Its parameters default to this scene, output and interpreter
(OpenJD takes path defaults only inside the bundle: ``DIR/scene`` and ``DIR/output`` link to
their folders), so ``openjd run DIR/template.yaml --step Assemble --run-dependencies`` runs the whole job here,
and a farm (AWS Deadline Cloud) takes the same bundle with its own paths.

``opencue``: ``DIR/outline.py``, a pyoutline script with the same two layers: ``chunks`` (frame
range, chunk N; each frame of the OpenCue job runs its local frame set as one task) and
``assemble``, depending on all of it; ``python DIR/outline.py`` launches it.

Tasks run with ``--resume``: a rerun of the job skips the chunks that are complete and valid.
"""

from __future__ import annotations

import sys
from pathlib import Path

import yaml

from lightfall.cli.run import add_scene_arguments, default_output, load
from lightfall.errors import LightfallError
from lightfall.scene.schema import check_output
from lightfall.shot.assets import check_not_input, replacing


def register(sub) -> None:
    p = sub.add_parser("job", help="write a farm job (OpenJD bundle or OpenCue outline) of frame-chunked tasks",
                       description="Write a job whose tasks each run `lightfall run --frame-range A-B` for a "
                       "chunk of frames, then `lightfall assemble`: an Open Job Description bundle "
                       "(DIR/template.yaml) or an OpenCue pyoutline script (DIR/outline.py).")
    add_scene_arguments(p, of_tasks=True)
    p.set_defaults(writers=None, frames_per_clip=None)
    p.add_argument("--chunk", type=int, help="frames per task (default: the scene's [output] frames_per_clip)")
    p.add_argument("--format", choices=("openjd", "opencue"), default="openjd", help="the farm's job format")
    p.add_argument("--job-dir", required=True, metavar="DIR", help="folder to write the job into")
    p.add_argument("--device", help="the tasks' --device (default: theirs: the GPU when there is one)")
    p.add_argument("--gpu", action="store_true", help="ask for one GPU per task (host requirements)")
    p.set_defaults(func=run)


def task_arguments(args, scene) -> list[str]:
    """The options every task and the assembly share: the scene overrides given here."""
    out = []
    if args.frames is not None:
        out += ["--frames", str(scene.frames)]
    if args.seed is not None:
        out += ["--seed", str(scene.seed)]
    if args.count_scale != 1.0:
        out += ["--count-scale", repr(args.count_scale)]
    return out


def openjd_template(scene, scene_file: Path, output: Path, chunk: int, shared: list[str], device: str | None,
                    gpu: bool) -> dict:
    """The OpenJD job template (a dict to write as YAML); ``scene_file`` and ``output``: relative to the
    bundle's folder."""
    python = ["-m", "lightfall"]
    task = python + ["run", "{{Param.SceneFile}}", "-o", "{{Param.OutputFile}}", "--frame-range",
                     "{{Task.Param.Frame}}", "--resume", "--no-progress"] + shared
    if device:
        task += ["--device", device]
    chunks = {
        "name": "Chunks",
        "description": "lightfall run --frame-range: one chunk file of frames a task",
        "parameterSpace": {"taskParameterDefinitions": [{
            "name": "Frame", "type": "CHUNK[INT]", "range": f"{scene.start_frame}-{scene.end_frame}",
            "chunks": {"defaultTaskCount": "{{Param.ChunkSize}}", "rangeConstraint": "CONTIGUOUS"}}]},
        "script": {"actions": {"onRun": {"command": "{{Param.Python}}", "args": task}}},
    }
    if gpu:
        chunks["hostRequirements"] = {"amounts": [{"name": "amount.worker.gpu", "min": 1}]}
    assemble = {
        "name": "Assemble",
        "description": "lightfall assemble: the output stage from the chunk files",
        "dependencies": [{"dependsOn": "Chunks"}],
        "script": {"actions": {"onRun": {"command": "{{Param.Python}}", "args": python + [
            "assemble", "{{Param.SceneFile}}", "-o", "{{Param.OutputFile}}"] + shared}}},
    }
    return {
        "specificationVersion": "jobtemplate-2023-09",
        "extensions": ["TASK_CHUNKING"],
        "name": f"lightfall {scene.name}",
        "description": f"Frames {scene.start_frame}-{scene.end_frame} of {scene.name} in chunks, then assembled",
        "parameterDefinitions": [
            {"name": "SceneFile", "type": "PATH", "objectType": "FILE", "dataFlow": "IN",
             "default": str(scene_file), "description": "the scene file (.toml)"},
            {"name": "OutputFile", "type": "PATH", "objectType": "FILE", "dataFlow": "OUT",
             "default": str(output), "description": "the output stage; the chunks go beside it"},
            {"name": "ChunkSize", "type": "INT", "default": chunk, "minValue": 1, "description": "frames per task"},
            {"name": "Python", "type": "STRING", "default": sys.executable,
             "description": "the Python interpreter with lightfall installed, on the workers"},
        ],
        "steps": [chunks, assemble],
    }


OUTLINE = '''"""OpenCue job of a lightfall scene: its frames in chunks, then assembled. Written by
`lightfall job --format opencue`; launch it with `python outline.py` (needs pyoutline)."""

from outline import Outline, cuerun
from outline.layer import Layer
from outline.modules.shell import ShellCommand

LIGHTFALL = {lightfall!r}
SCENE = {scene!r}
OUTPUT = {output!r}
SHARED = {shared!r}


class LightfallChunks(Layer):
    """One OpenCue frame per chunk: runs its local frame set as one lightfall task."""

    def _execute(self, frames):
        first, last = min(frames), max(frames)
        self.system(LIGHTFALL + ["run", SCENE, "-o", OUTPUT, "--frame-range", "%d-%d" % (first, last),
                                 "--resume", "--no-progress"] + SHARED + {task_extra!r})


def build():
    ol = Outline({job!r}, frame_range={frames!r})
    chunks = LightfallChunks("chunks", range={frames!r}, chunk={chunk}{gpu})
    ol.add_layer(chunks)
    assemble = ShellCommand("assemble", command=LIGHTFALL + ["assemble", SCENE, "-o", OUTPUT] + SHARED)
    assemble.depend_all(chunks)
    ol.add_layer(assemble)
    return ol


if __name__ == "__main__":
    cuerun.launch(build(), use_pycuerun=False)
'''


def opencue_outline(scene, scene_file: Path, output: Path, chunk: int, shared: list[str], device: str | None,
                    gpu: bool) -> str:
    """The pyoutline script (Python source)."""
    return OUTLINE.format(job=f"lightfall-{scene.name}", frames=f"{scene.start_frame}-{scene.end_frame}", chunk=chunk,
                          lightfall=[sys.executable, "-m", "lightfall"], scene=str(scene_file), output=str(output),
                          shared=shared, task_extra=["--device", device] if device else [],
                          gpu=", gpus=1" if gpu else "")


def bundle_link(link: Path, target: Path) -> None:
    """``link`` (in a job bundle) made a symbolic link to the folder ``target``: OpenJD takes a
    PATH parameter's default only inside the bundle's folder, and a scene's relative mesh and
    asset paths are relative to the scene's own folder."""
    if link.is_symlink():
        link.unlink()
    elif link.exists():
        raise LightfallError(f"--job-dir: {str(link)!r} is in the way (the bundle's link to {str(target)!r})")
    target.mkdir(parents=True, exist_ok=True)
    try:
        link.symlink_to(target, target_is_directory=True)
    except OSError as e:
        raise LightfallError(f"--job-dir: cannot link {str(link)!r} to {str(target)!r} ({e.strerror})") from None


def write_job(args, scene, out: Path, job_dir: Path, path: Path, chunk: int) -> None:
    """The job file ``path`` in ``job_dir`` (and an OpenJD bundle's links), replaced in one step."""
    if job_dir.exists() and not job_dir.is_dir():
        raise LightfallError(f"--job-dir: {str(job_dir)!r} is a file; a folder is required")
    job_dir.mkdir(parents=True, exist_ok=True)
    scene_file, output = Path(args.scene).resolve(), out.resolve()
    shared = task_arguments(args, scene)
    if args.format == "openjd":  # PATH defaults lie inside the bundle: links to the scene's and output's folders
        body = openjd_template(scene, Path("scene") / scene_file.name, Path("output") / output.name, chunk, shared,
                               args.device, args.gpu)
        for link, target in (("scene", scene_file.parent), ("output", output.parent)):
            bundle_link(job_dir / link, target)
    else:
        body = opencue_outline(scene, scene_file, output, chunk, shared, args.device, args.gpu)
    text = yaml.safe_dump(body, sort_keys=False, width=120) if args.format == "openjd" else body
    with replacing(path, "--job-dir") as tmp:
        tmp.write_text(text)


def run(args) -> int:
    scene = load(args)
    out = Path(args.output) if args.output else default_output(scene, args.scene)
    chunk = scene.output.frames_per_clip if args.chunk is None else args.chunk
    if chunk < 1:
        raise LightfallError(f"--chunk: {chunk} is not allowed; allowed: an integer >= 1 (frames per task)")
    tasks = -(-scene.frames // chunk)
    if out.suffix.lower() not in (".usd", ".usda", ".usdc"):
        raise LightfallError(f"output: {str(out)!r} does not end in .usdc, .usda or .usd")
    check_output(scene, out, args.scene)
    job_dir = Path(args.job_dir)
    path = job_dir / ("template.yaml" if args.format == "openjd" else "outline.py")
    check_not_input(path, list(scene.input_files) + [Path(args.scene)], "--job-dir")
    try:
        write_job(args, scene, out, job_dir, path, chunk)
    except OSError as e:
        raise LightfallError(f"--job-dir: writing the job into {str(job_dir)!r} failed ({e.strerror or e}); a "
                             "writable folder is required") from None
    print(f"wrote {path}: {tasks} tasks of up to {chunk} frames, then assemble"
          + (f" (openjd run {path} --step Assemble --run-dependencies)" if args.format == "openjd" else ""))
    return 0
