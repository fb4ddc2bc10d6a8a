"""Parallel writing (``writers = W > 1``): the per-frame samples as value clips written by W
worker processes (docs/design.md §9).

One process writing crate reaches about 2-3 million body-frames/s; W child processes (plain
``python -c`` children, so the caller's ``__main__`` is never re-imported) write the samples
as value clips instead. The i-th frame written belongs to chunk i // frames_per_clip, written
by process chunk mod W into ``<stem>.clips.<tag>/<stem>.<chunk>.usdc``; a chunk also holds the
first frame of the next one, so a reader interpolates across the boundary exactly as in one
file. Frames reach the processes through a ring of shared-memory slots (copied once; W x
(frames_per_clip + 1) slots, so that each process can hold a whole chunk, or one a frame when
fewer frames are written; their pages faulted in beside the set-up), announced over a pipe each; the caller blocks (and memory stays bounded) only when every slot is taken. At the
end the caller waits for them, writes ``manifest.usda`` (the sampled attributes, so readers need
not open every clip to find them) and authors the clip set on the root prim (``/World``):
``assetPaths``,
``primPath``, ``active`` (each chunk from its first frame), ``times`` (identity over the frames
written), ``manifestAssetPath``. Any failure (a bad frame, an exception, a process that dies)
or a writer garbage-collected unclosed stops the processes.
"""

from __future__ import annotations

import ctypes
import mmap
import os
import pickle
import secrets
import signal
import subprocess
import sys
import threading
import time
import traceback
import weakref
from collections import deque
from multiprocessing.connection import Connection, wait
from pathlib import Path

import numpy as np
from pxr import Sdf, Vt

from lightfall.errors import LightfallError
from lightfall.output.files import failure_text
from lightfall.output.samples import Frame, SampleLayer, declare_sampled

MANIFEST_NAME = "manifest.usda"


def clip_name(stem: str, chunk: int) -> str:
    """The file name of clip ``chunk`` of the output ``<stem>.usdc``."""
    return f"{stem}.{chunk:04d}.usdc"


class WriterProcessError(LightfallError):
    """A clip writer process failed or exited."""


def write_manifest(folder: Path, instancers, constants: bool, accelerations: bool) -> None:
    """``manifest.usda`` in the clip folder: the attributes the clips sample, without values."""
    path = folder / MANIFEST_NAME
    manifest = Sdf.Layer.CreateNew(str(path))
    declare_sampled(manifest, instancers, constants, accelerations)
    if not manifest.Save():
        raise LightfallError(f"output: could not write {str(path)!r}")


def author_clip_set(layer, root: str, folder_name: str, stem: str, chunks: list[tuple[int, float]], first: float,
                    last: float, names: list[str] | None = None) -> None:
    """The clip set on the root prim ``root`` of ``layer``: one clip per chunk (index, time of its first frame)
    in ``./<folder_name>/``, active from that frame on, identity time mapping over the frames
    written (``first`` .. ``last``). Authored as layer metadata (no stage: the clip folder is
    not at its final place yet). ``names``: the clips' file names (default: :func:`clip_name`
    of each index; the farm's chunks are named by their frames, lightfall.output.farm)."""
    folder = f"./{folder_name}"
    names = [clip_name(stem, c) for c, _ in chunks] if names is None else names
    clip_set = {
        "assetPaths": Sdf.AssetPathArray([Sdf.AssetPath(f"{folder}/{name}") for name in names]),
        "primPath": root,
        "active": Vt.Vec2dArray([(t, i) for i, (_, t) in enumerate(chunks)]),
        "times": Vt.Vec2dArray([(first, first)] if last == first else [(first, first), (last, last)]),
        "manifestAssetPath": Sdf.AssetPath(f"{folder}/{MANIFEST_NAME}"),
    }
    layer.GetPrimAtPath(root).SetInfo("clips", {"default": clip_set})


def clip_folder_of(path: Path) -> Path | None:
    """The clip folder (beside it) that the USD file ``path`` reads, or None: not there, not
    USD, or no clips. Read from the clip sets on its root prims' hierarchy (metadata only)."""
    if not path.is_file() or path.suffix.lower() not in (".usd", ".usda", ".usdc"):
        return None
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(path))
        assets = []
        stack = list(layer.rootPrims) if layer else []
        while stack and not assets:
            prim = stack.pop()
            if prim.HasInfo("clips"):
                for clip_set in prim.GetInfo("clips").values():
                    assets += [a.path for a in clip_set.get("assetPaths", [])]
            stack += list(prim.nameChildren)
    except Exception:  # noqa: BLE001 - whatever is there, it is not a folder of ours
        return None
    parts = [q for q in Path(assets[0]).parts if q != "."] if assets else []
    if len(parts) != 2 or ".clips." not in parts[0]:
        return None
    folder = path.parent / parts[0]
    return folder if folder.is_dir() else None


def clip_folder_in_use(folder: Path) -> bool:
    """Whether a USD file beside ``folder`` (a copy of an output, say) reads its clips."""
    for p in folder.parent.iterdir():
        if not p.name.startswith(".") and clip_folder_of(p) == folder:
            return True
    return False


def frame_layout(n: int, samples: int = 1, accelerations: bool = False, primvars: bool = False,
                 prepared: int = 0) -> tuple[list[tuple[str, int, tuple, np.dtype]], int]:
    """Names, byte offsets, shapes and dtypes of one frame's arrays in a ring slot (``samples``
    time samples of n bodies, with accelerations and the time-varying primvars' flags when
    written, and the half-precision orientations and the extents of ``prepared`` instancers
    when the frames are prepared on the device, then without the single-precision ones, which
    are not written), and its size (B)."""
    s = samples
    fields = [("position", (s, n, 3), np.float32), ("velocity", (s, n, 3), np.float32),
              ("angular_velocity", (s, n, 3), np.float32), ("visible", (s, n), np.bool_)]
    if not prepared:
        fields.insert(1, ("orientation", (s, n, 4), np.float32))
    if accelerations:
        fields.append(("acceleration", (s, n, 3), np.float32))
    if primvars:
        fields += [("landed", (n,), np.bool_), ("motion", (n,), np.int8)]
    if prepared:
        fields += [("orientation_h", (s, n, 4), np.float16), ("extent", (s, prepared, 2, 3), np.float32)]
    out, offset = [], 0
    for name, shape, dtype in fields:
        out.append((name, offset, shape, np.dtype(dtype)))
        offset += int(np.prod(shape)) * np.dtype(dtype).itemsize
        offset = (offset + 63) // 64 * 64
    return out, offset


def slot_arrays(ring: np.ndarray, slot: int, layout) -> dict[str, np.ndarray]:
    """Views of a frame's arrays in a slot, by :class:`~lightfall.output.samples.Frame` field."""
    row = ring[slot]
    return {name: row[o:o + int(np.prod(shape)) * dt.itemsize].view(dt).reshape(shape)
            for name, o, shape, dt in layout}


#: Linux's madvise advice that faults every page of a range in, writable (since 5.14).
MADV_POPULATE_WRITE = 23


def prefetch(buffer) -> threading.Thread | None:
    """Fault every page of the mapping ``buffer`` (an ``mmap.mmap``) in on a thread of its own,
    with the GIL released (``madvise(MADV_POPULATE_WRITE)`` through ctypes, which releases it),
    so that the set-up goes on meanwhile and no frame pays a slot's first touch; a hint only
    (without it, or where it fails, pages fault in as they are first written). Returns the
    thread (join it before the mapping is closed), or None where there is no such call."""
    if not sys.platform.startswith("linux") or len(buffer) == 0:
        return None
    try:
        madvise = ctypes.CDLL(None, use_errno=True).madvise
    except (OSError, AttributeError):
        return None
    madvise.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int)
    view = ctypes.c_char.from_buffer(buffer)
    address = ctypes.addressof(view)
    del view  # (an exported buffer would keep the mapping from closing)
    size = len(buffer)

    def touch(_keep=buffer):  # (the thread holds the mapping while it runs)
        madvise(address, size, MADV_POPULATE_WRITE)

    thread = threading.Thread(target=touch, name="lightfall-ring", daemon=True)
    thread.start()
    return thread


def shared_buffer(size: int, folder: Path):
    """A file descriptor of ``size`` bytes of memory to share with child processes: an
    anonymous memfd on Linux (not bounded by /dev/shm), else an unlinked file in ``folder``."""
    if hasattr(os, "memfd_create"):
        fd = os.memfd_create("lightfall-frames")
    else:  # pragma: no cover - non-Linux POSIX
        path = folder / f".frames-{secrets.token_hex(4)}"
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        os.unlink(path)
    os.ftruncate(fd, size)
    return fd


class ClipWriters:
    """W worker processes that write the value clips; chunk c goes to worker c mod W.

    Frames are copied once into a ring of shared-memory slots (a memfd both sides map); a
    worker is told ("frame", t, slot) over its pipe and answers ("free", slot) once the frame is
    authored. The ring has W * (frames_per_clip + 1) slots, so every worker can hold a whole
    chunk while it writes; the caller blocks only when all slots are taken (back-pressure keeps
    memory bounded: the ring is slots x 53 B per body, 45 B with frames prepared on the device;
    never more slots than the frames to write). The ring is made (its pages faulted in on a
    thread) when the writer is, the processes started at the first frame (:meth:`_start`)."""

    def __init__(self, workers: int, folder: Path, stem: str, instancers, up_axis: str, meters_per_unit: float,
                 fps: float, constants: bool, save_every_bytes: int, frames_per_clip: int, end_frame: int,
                 offsets: tuple = (0.0,), accelerations: bool = False, prepared: bool = False,
                 frames: int | None = None):

        if os.name != "posix":
            raise LightfallError(f"writers: {workers} parallel writers need a POSIX system here; use writers = 1")
        self.folder = folder
        self.workers = workers
        self.stem = stem
        self.frames_per_clip = frames_per_clip
        self.end_frame = end_frame
        self.count = sum(len(r.ids) for r in instancers)
        self.offsets = tuple(offsets)
        primvars = any(r.frame_primvars for r in instancers)
        self._layout, self._slot_bytes = frame_layout(self.count, len(self.offsets), accelerations, primvars,
                                                      len(instancers) if prepared else 0)
        # (never more slots than frames: a frame takes one slot, so that many never wait)
        self.slots = max(1, min(workers * (frames_per_clip + 1), frames or workers * (frames_per_clip + 1)))
        self._procs, self._data, self._results, self._started = [], [], [], []
        self._chunks: list[tuple[int, float]] = []  # (chunk, time of its first frame), in order
        self._open: tuple[int, int] | None = None  # (chunk, worker) of the chunk being filled
        self._written = 0
        self._first: float | None = None
        self._last: float | None = None
        self._done: dict[int, dict] = {}
        self._refs = [0] * self.slots
        self._free = deque(range(self.slots))
        self._wait_s = self._copy_s = 0.0
        self._init = {"instancers": instancers, "up_axis": up_axis, "meters_per_unit": meters_per_unit,
                      "fps": fps, "constants": constants, "save_every_bytes": save_every_bytes,
                      "count": self.count, "slots": self.slots, "slot_bytes": self._slot_bytes,
                      "offsets": self.offsets, "accelerations": accelerations, "primvars": primvars,
                      "prepared": len(instancers) if prepared else 0}
        self._fds: list[int] = []  # raw descriptors this side owns (the ring)
        self._mmap = None
        self._ring = None
        self._prefetch = None
        # runs once: at terminate(), or when this object is garbage-collected unclosed
        self.finalizer = weakref.finalize(self, _stop_writers, self._procs, self._data, self._results, self._fds)
        try:
            ring_fd = shared_buffer(self.slots * self._slot_bytes, folder)
            self._fds.append(ring_fd)
            self._mmap = mmap.mmap(ring_fd, self.slots * self._slot_bytes, flags=mmap.MAP_SHARED)
            self._ring = np.frombuffer(self._mmap, dtype=np.uint8).reshape(self.slots, self._slot_bytes)
            # its pages touched now, beside the set-up, not at a slot's first frame
            self._prefetch = prefetch(self._mmap)
        except BaseException:
            self.terminate()
            raise

    def _start(self) -> None:
        """Start the worker processes (at the first frame: their imports, some 0.3 s of a core
        each, run beside the first frames, which the ring holds, instead of beside the set-up's
        own threads, which they slowed by as much; docs/performance.md, "Set-up"). What every
        worker needs first (the instancers, their constants: some 40 B a body) is pickled once
        into a shared buffer each worker reads itself: sent over each worker's pipe, it held the
        frame loop until that worker had imported and read it (docs/performance.md, "End to end")."""
        # Plain child processes (not multiprocessing's spawn, which re-imports the caller's
        # __main__ in every child) running _worker over two pipes, the shared ring and the
        # shared init; the folder that holds the lightfall package goes first on the child's sys.path.
        package_root = str(Path(__file__).resolve().parents[2])
        code = ("import sys; sys.path.insert(0, sys.argv[1]); from lightfall.output.clips import worker_main; "
                "worker_main(*map(int, sys.argv[2:6]))")
        ring_fd = self._fds[0]
        try:
            blob = pickle.dumps(self._init, protocol=pickle.HIGHEST_PROTOCOL)
            init_fd = shared_buffer(len(blob), self.folder)
            self._fds.append(init_fd)
            os.pwrite(init_fd, blob, 0)
            del blob
            for w in range(self.workers):
                data_r, data_w = os.pipe()
                res_r, res_w = os.pipe()
                self._data.append(Connection(data_w, readable=False))
                self._results.append(Connection(res_r, writable=False))
                try:
                    proc = subprocess.Popen(
                        [sys.executable, "-c", code, package_root, str(data_r), str(res_w), str(ring_fd), str(init_fd)],
                        pass_fds=(data_r, res_w, ring_fd, init_fd), stdin=subprocess.DEVNULL)
                finally:
                    os.close(data_r)
                    os.close(res_w)
                self._procs.append(proc)
                self._started.append(False)
        except BaseException:
            self.terminate()
            raise

    # -- messages -------------------------------------------------------------------------------

    def _take(self, w: int, msg) -> bool:
        """Handle one message of worker w; True when it says it stopped."""
        if msg[0] == "error":
            raise WriterProcessError(f"output: USD writer process {w} failed: {msg[1]}")
        if msg[0] == "free":
            self._refs[msg[1]] -= 1
            if self._refs[msg[1]] == 0:
                self._free.append(msg[1])
        elif msg[0] == "done":
            self._done[msg[1]] = msg[2]
        return msg[0] == "stopped"

    def _recv(self, w: int):
        try:
            return self._results[w].recv()
        except (EOFError, OSError):
            code = self._procs[w].poll()
            raise WriterProcessError(f"output: USD writer process {w} exited unexpectedly (exit code {code})") from None

    def _check(self) -> None:
        """Take every message waiting, without blocking."""
        for w, conn in enumerate(self._results):
            while conn.poll():
                self._take(w, self._recv(w))

    def _acquire(self) -> int:
        """A free ring slot, waiting for the workers to free one if none is."""

        self._check()
        if not self._free:
            t0 = time.perf_counter()
            self._take_until(lambda: self._free)
            self._wait_s += time.perf_counter() - t0
        return self._free.popleft()

    def _take_until(self, done) -> None:
        """Take the workers' messages as they come until ``done()``."""
        index = {conn: w for w, conn in enumerate(self._results)}
        while not done():
            for conn in wait(list(index)):
                self._take(index[conn], self._recv(index[conn]))

    def _send(self, w: int, message) -> None:
        try:
            self._started[w] = True
            self._data[w].send(message)
        except (BrokenPipeError, ConnectionResetError, EOFError):
            self._check()  # raises with the worker's own message, if it left one
            raise WriterProcessError(f"output: USD writer process {w} stopped reading") from None

    # -- frames ---------------------------------------------------------------------------------

    def write(self, frame) -> None:
        """Frame number i (0-based, in the order written; a
        :class:`~lightfall.output.samples.Frame` with all its shutter's samples) opens chunk
        i // frames_per_clip when i is a multiple of it, and is then also the previous chunk's
        last frame (the overlap: its samples before the frame's time code belong to the previous
        chunk's time range)."""
        if self._ring is None:
            raise WriterProcessError("output: the USD writer processes were stopped")
        if not self._procs:
            self._start()
        slot = self._acquire()
        t0 = time.perf_counter()
        for name, view in slot_arrays(self._ring, slot, self._layout).items():
            np.copyto(view, getattr(frame, name))
        self._copy_s += time.perf_counter() - t0
        t = frame.code
        msg = ("frame", t, frame.time, slot)
        opens = self._written % self.frames_per_clip == 0
        if opens and self._open is not None:
            c, w = self._open
            self._refs[slot] += 1
            self._send(w, msg)  # the overlap frame
            self._send(w, ("end", c))
            self._open = None
            if t >= self.end_frame:  # the last frame: the previous clip, which holds it, stays active
                opens = False
        if opens or self._open is not None:
            if opens:
                chunk = self._written // self.frames_per_clip
                w = chunk % len(self._procs)
                self._send(w, ("begin", chunk, str(self.folder / clip_name(self.stem, chunk))))
                self._open = (chunk, w)
                self._chunks.append((chunk, t))
            self._refs[slot] += 1
            self._send(self._open[1], msg)
        if self._refs[slot] == 0:
            self._free.append(slot)
        self._written += 1
        self._first = t + min(self.offsets) if self._first is None else self._first
        self._last = t + max(self.offsets)

    def finish(self) -> tuple[list[tuple[int, float]], float | None, float | None]:
        """End the open chunk, wait for every worker; returns the chunks written (index, time of
        the first frame), in order, and the first and last sample times."""
        if self._open is not None:
            self._send(self._open[1], ("end", self._open[0]))
            self._open = None
        t0 = time.perf_counter()
        self._release_ring()
        for w in range(len(self._procs)):
            if self._started[w]:
                self._send(w, ("stop",))
                while not self._take(w, self._recv(w)):
                    pass
        for w, proc in enumerate(self._procs):
            if not self._started[w]:
                self._data[w].close()  # an idle worker sees EOF and leaves
            proc.wait()
        self._wait_s += time.perf_counter() - t0
        missing = [c for c, _ in self._chunks if c not in self._done]
        if missing:
            raise WriterProcessError(f"output: clip chunks {missing} were not written")
        self.terminate()
        return list(self._chunks), self._first, self._last

    def _release_ring(self) -> None:
        """Once every frame is authored (every slot free), give the ring's memory back while the
        workers save their last chunks: its pages (some 2.7 GB with 12 writers at 10⁶ bodies)
        took some 0.4 s to free after them otherwise (docs/performance.md, "End to end")."""
        self._take_until(lambda: len(self._free) == self.slots)
        self._unmap_ring()
        os.ftruncate(self._fds[0], 0)  # (the workers read no slot again: their mappings stay, unread)

    def stats(self) -> dict:
        out = {"writers": self.workers, "clips": len(self._chunks), "ring_slots": self.slots,
               "copy_s": self._copy_s, "wait_s": self._wait_s}
        for key in ("prepare_s", "author_s", "save_s", "saves"):
            out[key] = sum(d.get(key, 0) for d in self._done.values())
        return out

    def _unmap_ring(self) -> None:
        """Drop this side's mapping of the ring (its prefetch joined first)."""
        self._ring = None
        if self._prefetch is not None:
            self._prefetch.join()
            self._prefetch = None
        if self._mmap is not None:
            try:
                self._mmap.close()
            except BufferError:  # a view still alive: the mapping goes with it
                pass
            self._mmap = None

    def terminate(self) -> None:
        """Stop every worker (if still running) and release the pipes and the ring."""
        self._unmap_ring()
        self.finalizer()


def _stop_writers(procs: list, data: list, results: list, fds: list) -> None:
    """Stop clip writer processes and close what the parent holds of them (runs once)."""
    for proc in procs:
        if proc.poll() is None:
            proc.terminate()
    for proc in procs:
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    for conn in data + results:
        try:
            conn.close()
        except OSError:
            pass
    for fd in fds:
        try:
            os.close(fd)
        except OSError:
            pass
    fds.clear()


def worker_main(data_fd: int, results_fd: int, ring_fd: int, init_fd: int) -> None:
    """Entry of a clip writer process: the two pipe ends, the shared ring and the shared init
    (:meth:`ClipWriters._start`) it was given."""

    _worker(Connection(data_fd, writable=False), Connection(results_fd, readable=False), ring_fd, init_fd)


def _worker(data, results, ring_fd: int, init_fd: int) -> None:
    """A clip writer process: reads the init from its shared buffer, then receives ``begin`` /
    ``frame`` / ``end`` of its chunks and ``stop``; answers ``free`` per frame, ``done`` per
    chunk, ``stopped`` at the end, or ``error``."""

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops us
    try:
        with mmap.mmap(init_fd, os.fstat(init_fd).st_size, prot=mmap.PROT_READ) as shared:
            init = pickle.loads(shared)
        os.close(init_fd)
        layout, slot_bytes = frame_layout(init["count"], len(init["offsets"]), init["accelerations"],
                                          init["primvars"], init["prepared"])
        assert slot_bytes == init["slot_bytes"]
        ring = np.frombuffer(mmap.mmap(ring_fd, init["slots"] * slot_bytes), dtype=np.uint8).reshape(
            init["slots"], slot_bytes)
        writer = None
        while True:
            try:
                m = data.recv()
            except (EOFError, OSError):
                return  # the parent is gone
            if m[0] == "begin":
                path = m[2]
                layer = Sdf.Layer.CreateNew(path, {"format": "usdc"})
                if layer is None:
                    raise LightfallError(f"output: cannot create {path!r}")
                layer.timeCodesPerSecond = layer.framesPerSecond = init["fps"]
                declare_sampled(layer, init["instancers"], init["constants"], init["accelerations"])
                writer = SampleLayer(layer, init["instancers"], init["up_axis"], init["meters_per_unit"],
                                      init["constants"], init["save_every_bytes"], path)
            elif m[0] == "frame":
                arrays = slot_arrays(ring, m[3], layout)
                # prepared frames carry only the half-precision orientations, the ones written
                arrays.setdefault("orientation", arrays.get("orientation_h"))
                writer.write(Frame(code=m[1], time=m[2], **arrays), init["offsets"])
                results.send(("free", m[3]))
            elif m[0] == "end":
                writer.save()
                results.send(("done", m[1], writer.stats()))
                writer = None
            elif m[0] == "stop":
                results.send(("stopped",))
                return
    except BaseException as e:  # noqa: BLE001 - reported to the parent, which aborts the output
        try:
            text = failure_text(e)  # a full disk, a USD error: its one line; anything else with its traceback
            results.send(("error", text if text is not None else f"{type(e).__name__}: {e}\n{traceback.format_exc()}"))
        finally:
            os._exit(1)
