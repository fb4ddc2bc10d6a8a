"""On the farm: frame-chunked tasks, their chunk files, and the stage that stitches them
(docs/design.md §14).

A task (``lightfall run SCENE -o OUT --frame-range A-B``) simulates from the scene's start,
writes nothing before frame A, then writes frames A .. B, plus frame B + 1 (the first frame of
the next chunk, as the local value clips hold it, so that a reader interpolates across the
boundary exactly as in one file), into one chunk file: a complete stage of its own, written
under a temporary name and renamed into place (:class:`~lightfall.output.writer.InstancerWriter`), at
``<stem>.clips.<suffix>-chunks/<stem>.<A>_<B>.usdc`` beside the output (:func:`chunk_path`): named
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
import shutil
import stat
import time
from dataclasses import dataclass
from pathlib import Path

from pxr import Sdf, Tf

from lightfall import __version__
from lightfall.errors import LightfallError
from lightfall.output import files
from lightfall.output.clips import author_clip_set, clip_folder_in_use, clip_folder_of, write_manifest
from lightfall.output.detach import write_detach_layers
from lightfall.output.samples import SAMPLED
from lightfall.output.writer import InstancerWriter
from lightfall.scene.population import sample_population
from lightfall.shot.assets import file_digest, unique_temp
from lightfall.signals import signal_guard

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
    count scale applied), less ``[output]``, which changes where and how, not what, is written;
    each asset file named by the content digest :func:`lightfall.scene.schema.resolve` took of it (a
    USD asset's: of every file its composition opens), not by its path: an edited asset changes
    the hash, a job folder moved elsewhere keeps it."""
    digests = {str(p): f"sha256:{d}" for p, d in scene.asset_digests.items()}
    doc = _named_by_content(scene.model_dump(mode="json", warnings=False, exclude={"output"}), digests)
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def _named_by_content(doc, digests: dict):
    if isinstance(doc, dict):
        return {k: _named_by_content(v, digests) for k, v in doc.items()}
    if isinstance(doc, list):
        return [_named_by_content(v, digests) for v in doc]
    return digests.get(doc, doc) if isinstance(doc, str) else doc


def chunk_dir(output: Path) -> Path:
    """The folder of an output's chunk files, beside it: ``<stem>.clips.<suffix>-chunks`` (one
    per output file name, never named like a USD file: a glob for ``*.usdc`` does not take it;
    the output replaced by a local run takes it along, as any clip folder)."""
    output = Path(output)
    return output.parent / f"{output.stem}.clips.{output.suffix.lstrip('.').lower() or 'usd'}-chunks"


def chunk_path(output: Path, frames: FrameRange) -> Path:
    """The chunk file of ``frames`` of ``output``: ``<chunk_dir>/<stem>.<A>_<B>.usdc``."""
    output = Path(output)
    return chunk_dir(output) / f"{output.stem}.{frames.first:04d}_{frames.last:04d}.usdc"


def chunk_metadata(scene, frames: FrameRange) -> dict:
    """The stamp of a chunk file (layer metadata): the scene's hash and the range; the writer adds
    ``lightfall:version``."""
    return {HASH_KEY: scene_hash(scene), RANGE_KEY: str(frames)}


def stamp_path(chunk: Path) -> Path:
    """The file beside a chunk that holds its stamp and its content digest: ``<chunk>.stamp``."""
    chunk = Path(chunk)
    return chunk.with_name(chunk.name + ".stamp")


def seal_chunk(chunk: Path, scene, frames: FrameRange) -> Path:
    """Write the stamp file of the chunk a task has just moved into place (:func:`stamp_path`):
    the scene's hash, the range, lightfall's version and the SHA-256 and size of the chunk's
    bytes, under a temporary name renamed into place. A chunk without one (its task was killed
    between the two renames) is not valid; one whose bytes changed after is refused."""
    chunk = Path(chunk)
    digest, size, _ = chunk_digest(chunk)
    body = {HASH_KEY: scene_hash(scene), RANGE_KEY: str(frames), "lightfall:version": __version__,
            "sha256": digest, "bytes": size}
    target = stamp_path(chunk)
    tmp = unique_temp(target)
    try:
        tmp.write_text(json.dumps(body, indent=1))
        os.replace(tmp, target)
    except OSError as e:
        raise LightfallError(f"output: writing the stamp {str(target)!r} of the chunk failed ({e.strerror or e}); "
                             "the chunk is not valid until its task runs again") from None
    finally:
        tmp.unlink(missing_ok=True)
    return target


def chunk_digest(path: Path) -> tuple[str, int, tuple[int, int]]:
    """SHA-256 (hex), size and identity (device, inode) of a chunk file (lightfall.shot.assets.file_digest)."""
    return file_digest(path, "chunk", "a chunk file")


def _stamp(chunk: Path) -> dict | None:
    p = stamp_path(chunk)
    try:
        if not p.is_file() or p.stat().st_size > 1 << 16:
            return None
        doc = json.loads(p.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    return doc if isinstance(doc, dict) else None


def chunk_problem(path: Path, scene, frames: FrameRange, digest: str | None = None, *,
                  checked: dict | None = None) -> str | None:
    """What is wrong with the chunk file ``path`` of ``frames`` (None: complete and valid):
    missing or not a regular file, without its stamp file (its task did not finish), altered
    since its task wrote it (its bytes differ from the stamp's digest: checked first, before
    USD reads the bytes), unreadable (truncated), stale (another scene hash, asset contents
    included, or lightfall version), of another range, or partial (a frame of the range, or the
    next chunk's first frame, without samples). ``digest``: the scene's hash, if already
    computed; ``checked``: filled with the identity (device, inode) of the file found valid."""
    path = Path(path)
    if not os.path.lexists(path):
        return "is missing"
    try:
        st = os.stat(path)
    except OSError as e:
        return f"cannot be read ({e.strerror})"
    if not stat.S_ISREG(st.st_mode):
        return "is not a regular file"
    digest = digest or scene_hash(scene)
    seal = _stamp(path)
    if seal is None:
        return f"has no stamp file {stamp_path(path).name!r} (its task did not finish)"
    if seal.get("lightfall:version") != __version__:
        return f"is stale: written by lightfall {seal.get('lightfall:version')}, this is {__version__}"
    if seal.get(HASH_KEY) != digest:
        return "is stale: written for another scene or other asset contents (its scene hash differs)"
    if seal.get(RANGE_KEY) != str(frames):
        return f"holds frames {seal.get(RANGE_KEY)}, not {frames}"
    try:
        sha, size, identity = chunk_digest(path)
    except LightfallError:
        return "cannot be read"
    if (seal.get("sha256"), seal.get("bytes")) != (sha, size):
        return "was altered after its task wrote it (its content digest differs from its stamp)"
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(path))  # not the registry's copy: what is on disk now
    except Tf.ErrorException:
        layer = None
    if layer is None:
        return "cannot be read (truncated or not a USD crate file)"
    stamp = dict(layer.customLayerData)
    if stamp.get(HASH_KEY) != digest or stamp.get(RANGE_KEY) != str(frames):
        return "does not match its stamp file (its layer's stamp is of another scene or range)"
    for e in scene.emitters:
        prim = Sdf.Path("/World").AppendChild(e.name)
        for name in SAMPLED:
            # every frame has a sample (with sub-frame samples: some sample within half a frame)
            have = {math.floor(t + 0.5) for t in layer.ListTimeSamplesForPath(prim.AppendProperty(name))}
            lacking = [f for f in range(frames.first, frames.write_last + 1) if f not in have]
            if lacking:
                return f"is partial: {prim}.{name} has no samples at frames {lacking[0]}..{lacking[-1]}"
    if checked is not None:
        checked[path] = identity
    return None


def chunk_plan(output: Path, scene, digest: str | None = None, *,
               checked: dict | None = None) -> list[tuple[FrameRange, str | None]]:
    """The chunks that make ``output``, from the chunk files there are: from the scene's first
    frame on, at each frame the longest valid chunk file starting there (the farm chose the
    ranges: OpenJD evens them out, OpenCue cuts every N frames); each with its problem (None: valid).
    Frames no chunk file starts at are a gap, "missing", up to the next chunk found. ``digest``:
    the scene's hash, if already computed; ``checked``: as for :func:`chunk_problem`."""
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
            tried.append((r, chunk_problem(chunk_path(output, r), scene, r, digest, checked=checked)))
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
    the missing ranges in its ``lightfall:missing_frames`` metadata. The stage reads a folder
    of its own, ``<stem>.clips.<random>`` (:func:`lightfall.output.files.clip_dirs`), holding hard
    links to (or copies of) the chunks checked and the manifest: a task run again later
    replaces its file in the chunk folder and never alters an assembled output; the next
    ``assemble`` switches to the new chunks in one rename. Returns a summary (chunks used,
    missing, seconds)."""
    t0 = time.perf_counter()
    output = files.output_target(Path(output))
    folder = chunk_dir(output)
    digest = scene_hash(scene)
    checked: dict = {}
    plan = chunk_plan(output, scene, digest, checked=checked)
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
    files.remove_stale(output)  # what killed assemblies of this output left behind
    previous = clip_folder_of(output)
    snapshot, temp_snapshot = files.clip_dirs(output)
    temp = unique_temp(output)
    try:
        temp_snapshot.mkdir()
        names = _link_chunks([r for r, _ in good], output, temp_snapshot, checked)
        population = sample_population(scene)
        _write_assembly(scene, population, temp, temp_snapshot, snapshot.name, [r for r, _ in good], names,
                        {HASH_KEY: digest, **({"lightfall:missing_frames": " ".join(str(r) for r, _ in bad)}
                                              if bad else {})}, format)
        signal_guard.check()
        with signal_guard.committing():  # the one step that changes the output
            os.replace(temp_snapshot, snapshot)
            try:
                os.replace(temp, output)
            except BaseException:
                shutil.rmtree(snapshot, ignore_errors=True)
                raise
    except (OSError, Tf.ErrorException) as e:  # a full disk, a read-only folder: USD's or the system's word
        raise LightfallError(f"output: writing {str(output)!r} failed ({files.failure_text(e)}); the output was "
                             "left as it was") from None
    finally:
        files.remove(str(temp), str(temp_snapshot))
    if previous is not None and previous not in (folder, snapshot) and not clip_folder_in_use(previous):
        shutil.rmtree(previous, ignore_errors=True)  # the replaced assembly's own folder, read by no other
    # the layers that hide detached instances on their source, for the whole shot (the tasks write none)
    try:
        layers = write_detach_layers(scene, population, output)
    except Tf.ErrorException as e:
        raise LightfallError(f"output: {str(output)!r} was written, but its detach layers were not "
                             f"({files.failure_text(e)})") from None
    return {"output": str(output), "chunks": [str(r) for r, _ in good], "missing": [str(r) for r, _ in bad],
            "clip_folder": str(folder), "assembled_folder": str(snapshot), "seconds": time.perf_counter() - t0,
            "detach_layers": [str(p) for p in layers]}


def _link_chunks(ranges: list[FrameRange], output: Path, into: Path, checked: dict) -> list[str]:
    """Hard-link (where the file system cannot: copy) each chunk of ``ranges`` into the folder
    ``into``; each link must be the very file :func:`chunk_problem` checked (``checked``), each
    copy must have its stamp's digest: a task that replaced a chunk meanwhile is refused.
    Returns the clips' names (relative to the folder)."""
    names = []
    for r in ranges:
        src = chunk_path(output, r)
        dst = into / src.name
        try:
            os.link(src, dst)
            st = os.stat(dst)
            same = (st.st_dev, st.st_ino) == checked.get(src)
        except OSError:
            shutil.copyfile(src, dst)
            same = (_stamp(src) or {}).get("sha256") == chunk_digest(dst)[0]
        if not same:
            raise LightfallError(f"assemble: chunk {str(src)!r} (frames {r}) was replaced while it was assembled; "
                                 "run assemble again once its task has finished")
        names.append(src.name)
    return names


def _write_assembly(scene, population, temp: Path, clip_folder: Path, clip_name: str, ranges: list[FrameRange],
                    names: list[str], meta: dict, format: str | None) -> None:
    """The assembled stage at ``temp``: the scene and its constants, no samples (a whole stage
    of its own), the clip set of the chunks ``names`` in ``./<clip_name>/`` and their manifest
    written into ``clip_folder`` (the chunks' motion samples and accelerations: the scene's, as
    the tasks write them)."""
    samples = scene.output.motion_samples
    accelerations = samples > 1 if scene.output.accelerations is None else scene.output.accelerations
    with InstancerWriter.from_scene(temp, scene, population, format=format, metadata=meta,
                                    motion_samples=samples, accelerations=accelerations) as writer:
        instancers, root, offsets = writer.instancers, writer.root, writer.offsets
    write_manifest(clip_folder, instancers, False, accelerations)
    layer = Sdf.Layer.FindOrOpen(str(temp))
    author_clip_set(layer, root, clip_name, temp.stem, [(i, r.first) for i, r in enumerate(ranges)],
                    scene.start_frame + min(offsets), ranges[-1].write_last + max(offsets), names=names)
    if not layer.Save():
        raise LightfallError(f"output: could not write {str(temp)!r}")
