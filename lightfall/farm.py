"""On the farm: frame-chunked tasks, their chunk files, and the stage that stitches them
(docs/design.md §14).

A task (``lightfall run SCENE -o OUT --frame-range A-B``) simulates from the scene's start,
writes nothing before frame A, then writes frames A .. B, plus frame B + 1 (the first frame of
the next chunk, as the local value clips hold it, so that a reader interpolates across the
boundary exactly as in one file), into one chunk file: a complete stage of its own, written
under a temporary name and renamed into place (:class:`~lightfall.usd.InstancerWriter`), at
``<stem>.clips.<suffix>/<stem>.<A>_<B>.usdc`` beside the output (:func:`chunk_path`): named
only by the output and the range, so that every task of a job finds its place without being
told, and a rerun of a task replaces only its own file. The chunk carries a stamp in its layer
metadata (:func:`chunk_metadata`): the scene's hash (:func:`scene_hash`), lightfall's version
and the range.

:func:`assemble` writes the output: the scene and its constants (no samples), the chunks as
one clip set on /World and the manifest, after checking every chunk (:func:`chunk_problem`):
present, readable, of this scene and version, of its range, and holding every frame of it.
A job rerun (``--resume``) skips a task whose chunk passes the same check.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

from lightfall.errors import LightfallError
from lightfall.sinks import write_detach_layers

#: Layer metadata keys of a chunk's stamp (besides ``lightfall:version``, which every output has).
HASH_KEY = "lightfall:scene_hash"
RANGE_KEY = "lightfall:frame_range"
#: Frames in a chunk file's name: ``<stem>.<A>_<B>.usdc``.
_CHUNK_NAME = re.compile(r"^(?P<stem>.+)\.(?P<a>-?\d+)_(?P<b>-?\d+)\.usdc$")


@dataclass(frozen=True)
class FrameRange:
    """The frames of one task: USD time codes ``first`` .. ``last`` (inclusive), of a scene whose
    last frame is ``end``; the chunk file also holds ``last + 1`` unless it is the end."""

    first: int
    last: int
    end: int

    @property
    def write_last(self) -> int:
        """The last time code written into the chunk file (the next chunk's first frame)."""
        return min(self.last + 1, self.end)

    def __str__(self) -> str:
        return f"{self.first}-{self.last}"


def parse_frame_range(text: str, scene, *, flag: str = "--frame-range") -> FrameRange:
    """``A-B`` or ``A`` (time codes, A <= B, inside the scene's start_frame .. end_frame) as a
    :class:`FrameRange`; anything else is refused in one line naming ``flag``."""
    m = re.fullmatch(r"\s*(-?\d+)\s*(?:-\s*(-?\d+)\s*)?", str(text))
    allowed = f"allowed: A-B (or A) with {scene.start_frame} <= A <= B <= {scene.end_frame} (the scene's frames)"
    if m is None:
        raise LightfallError(f"{flag}: {text!r} is not a frame range; {allowed}")
    a = int(m.group(1))
    b = a if m.group(2) is None else int(m.group(2))
    if not scene.start_frame <= a <= b <= scene.end_frame:
        raise LightfallError(f"{flag}: {text!r} is outside the scene or reversed; {allowed}")
    return FrameRange(a, b, scene.end_frame)


def scene_hash(scene) -> str:
    """SHA-256 of the scene as validated (every key and default, the command line's overrides and
    count scale applied), less ``[output]``, which changes where and how, not what, is written."""
    doc = scene.model_dump(mode="json", warnings=False, exclude={"output"})
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def chunk_dir(output: Path) -> Path:
    """The folder of an output's chunk files, beside it: ``<stem>.clips.<suffix>`` (one per
    output file name; the output replaced by a local run takes it along, as any clip folder)."""
    output = Path(output)
    return output.parent / f"{output.stem}.clips.{output.suffix.lstrip('.').lower() or 'usd'}"


def chunk_path(output: Path, frames: FrameRange) -> Path:
    """The chunk file of ``frames`` of ``output``: ``<chunk_dir>/<stem>.<A>_<B>.usdc``."""
    output = Path(output)
    return chunk_dir(output) / f"{output.stem}.{frames.first:04d}_{frames.last:04d}.usdc"


def chunk_metadata(scene, frames: FrameRange) -> dict:
    """The stamp of a chunk file (layer metadata): the scene's hash and the range; the writer adds
    ``lightfall:version``."""
    return {HASH_KEY: scene_hash(scene), RANGE_KEY: str(frames)}


def chunk_problem(path: Path, scene, frames: FrameRange, digest: str | None = None) -> str | None:
    """What is wrong with the chunk file ``path`` of ``frames`` (None: complete and valid):
    missing, unreadable (truncated), stale (another scene hash or lightfall version), of another
    range, or partial (a frame of the range, or the next chunk's first frame, without samples).
    ``digest``: the scene's hash, if already computed."""
    from lightfall import __version__
    from lightfall.usd.samples import SAMPLED

    from pxr import Sdf, Tf

    path = Path(path)
    if not path.is_file():
        return "is missing"
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(path))  # not the registry's copy: what is on disk now
    except Tf.ErrorException:
        layer = None
    if layer is None:
        return "cannot be read (truncated or not a USD crate file)"
    stamp = dict(layer.customLayerData)
    if HASH_KEY not in stamp or RANGE_KEY not in stamp:
        return "has no lightfall chunk stamp"
    if stamp.get("lightfall:version") != __version__:
        return f"is stale: written by lightfall {stamp.get('lightfall:version')}, this is {__version__}"
    if stamp[HASH_KEY] != (digest or scene_hash(scene)):
        return "is stale: written for another scene (its scene hash differs)"
    if stamp[RANGE_KEY] != str(frames):
        return f"holds frames {stamp[RANGE_KEY]}, not {frames}"
    for e in scene.emitters:
        prim = Sdf.Path("/World").AppendChild(e.name)
        for name in SAMPLED:
            # every frame has a sample (with sub-frame samples: some sample within half a frame)
            have = {math.floor(t + 0.5) for t in layer.ListTimeSamplesForPath(prim.AppendProperty(name))}
            lacking = [f for f in range(frames.first, frames.write_last + 1) if f not in have]
            if lacking:
                return f"is partial: {prim}.{name} has no samples at frames {lacking[0]}..{lacking[-1]}"
    return None


def chunk_plan(output: Path, scene, digest: str | None = None) -> list[tuple[FrameRange, str | None]]:
    """The chunks that make ``output``, from the chunk files there are: from the scene's first
    frame on, at each frame the longest valid chunk file starting there (the farm chose the
    ranges: OpenJD evens them out, OpenCue cuts every N frames); each with its problem (None: valid).
    Frames no chunk file starts at are a gap, "missing", up to the next chunk found. ``digest``:
    the scene's hash, if already computed."""
    digest = digest or scene_hash(scene)
    folder = chunk_dir(output)
    starts: dict[int, list[int]] = {}
    if folder.is_dir():
        for p in folder.iterdir():
            m = _CHUNK_NAME.match(p.name)
            if m and m.group("stem") == Path(output).stem:
                starts.setdefault(int(m.group("a")), []).append(int(m.group("b")))
    plan, a = [], scene.start_frame
    while a <= scene.end_frame:
        tried = []
        for b in sorted((b for b in starts.get(a, []) if a <= b <= scene.end_frame), reverse=True):
            r = FrameRange(a, b, scene.end_frame)
            tried.append((r, chunk_problem(chunk_path(output, r), scene, r, digest)))
            if tried[-1][1] is None:
                break
        if not tried:  # a gap, up to the next chunk found
            nxt = min([f for f in starts if f > a], default=scene.end_frame + 1)
            tried.append((FrameRange(a, nxt - 1, scene.end_frame), "is missing"))
        plan.append(tried[-1] if tried[-1][1] is None else tried[0])
        a = plan[-1][0].last + 1
    return plan


def assemble(scene, output, *, partial: bool = False, format: str | None = None) -> dict:
    """Write ``output``: the scene's stage (constants, no samples) with its chunk files as value
    clips on /World and their manifest, replacing any file there in one rename.

    The chunks are those of :func:`chunk_plan`, each checked (:func:`chunk_problem`); a missing
    or bad one is refused in one line naming it, unless ``partial``: then the stage is written
    from the valid chunks only (frames without one hold the nearest chunk's values) and lists
    the missing ranges in its ``lightfall:missing_frames`` metadata. Returns a summary (chunks
    used, missing, seconds)."""
    import time

    from pxr import Sdf

    from lightfall.population import sample_population
    from lightfall.usd import InstancerWriter, files
    from lightfall.usd.clips import MANIFEST_NAME, author_clip_set, write_manifest

    t0 = time.perf_counter()
    output = Path(output)
    folder = chunk_dir(output)
    digest = scene_hash(scene)
    plan = chunk_plan(output, scene, digest)
    good = [(r, p) for r, p in plan if p is None]
    bad = [(r, p) for r, p in plan if p is not None]
    if bad and not partial:
        r, problem = bad[0]
        what = (f"no chunk file of frames {r} in {str(folder)!r}" if problem == "is missing"
                else f"chunk {str(chunk_path(output, r))!r} (frames {r}) {problem}")
        more = f" ({len(bad) - 1} more ranges are missing or invalid)" if len(bad) > 1 else ""
        raise LightfallError(f"assemble: {what}{more}; run the task (lightfall run ... --frame-range {r}) "
                             "or pass --partial to write the stage without it")
    if not good:
        raise LightfallError(f"assemble: no valid chunk of {str(output)!r} in {str(folder)!r}; nothing to assemble")

    temp = files.temp_path(output)
    manifest_dir = folder / f".manifest.{temp.name}"
    try:
        population = sample_population(scene)
        meta = {HASH_KEY: digest}
        if bad:
            meta["lightfall:missing_frames"] = " ".join(str(r) for r, _ in bad)
        # the scene and its constants, no samples: a whole stage of its own, at a temporary name
        # (the chunks' motion samples and accelerations: the scene's, as the tasks write them)
        samples = scene.output.motion_samples
        accelerations = samples > 1 if scene.output.accelerations is None else scene.output.accelerations
        with InstancerWriter.from_scene(temp, scene, population, format=format, metadata=meta,
                                        motion_samples=samples, accelerations=accelerations) as writer:
            instancers, root, offsets = writer.instancers, writer.root, writer.offsets
        # the manifest, written beside and renamed over the last one (same content for a scene)
        manifest_dir.mkdir()
        write_manifest(manifest_dir, instancers, False, accelerations)
        os.replace(manifest_dir / MANIFEST_NAME, folder / MANIFEST_NAME)
        layer = Sdf.Layer.FindOrOpen(str(temp))
        names = [chunk_path(output, r).name for r, _ in good]
        author_clip_set(layer, root, folder.name, output.stem, [(i, r.first) for i, (r, _) in enumerate(good)],
                        scene.start_frame + min(offsets), good[-1][0].write_last + max(offsets), names=names)
        if not layer.Save():
            raise LightfallError(f"output: could not write {str(temp)!r}")
        del layer
        os.replace(temp, output)  # the one step that changes the output
    finally:
        files.remove(str(temp), str(manifest_dir))
    # the layers that hide detached instances on their source, for the whole shot (the tasks write none)
    layers = write_detach_layers(scene, population, output)
    return {"output": str(output), "chunks": [str(r) for r, _ in good], "missing": [str(r) for r, _ in bad],
            "clip_folder": str(folder), "seconds": time.perf_counter() - t0, "detach_layers": [str(p) for p in layers]}
