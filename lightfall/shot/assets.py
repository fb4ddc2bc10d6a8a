"""The user's asset files, read safely (docs/design.md §17): every read of a height field, a
wind volume, an OBJ mesh or a USD layer goes through here.

- :func:`regular_file`: the file a key names must be a regular file (not a folder, FIFO,
  device or a symbolic link loop) of at most :data:`MAX_ASSET_BYTES`; :func:`read_bytes` opens
  it without blocking and checks that again on the open file, then reads it whole.
- :func:`read_npz`: a ``.npz``'s arrays, each header checked (a plain numeric dtype, the shape
  the caller allows, its bytes consistent with the archive member) and the memory the caller
  will make of it (:func:`check_memory`) counted *before* any array is allocated.
- :func:`read_obj`: a bounded OBJ reader (indices in range, finite vertices).
- :func:`usd_layers`: every file a USD asset's composition opens (sublayers, references,
  payloads, value clips), each a regular file, found by walking the layer stack before any
  stage is opened (a FIFO pulled in by a reference would block a stage forever).
- :func:`digest`: SHA-256 of an asset's content (a USD asset's whole layer stack), which the
  farm's chunk stamps cover (lightfall.output.farm).

Every problem is one :class:`~lightfall.errors.LightfallError` line: ``<key>: <file> <what is
wrong>; <what is allowed>``.
"""

from __future__ import annotations

import contextvars
import errno
import hashlib
import io
import os
import re
import secrets
import stat
import zipfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from pxr import Sdf, Tf

from lightfall.errors import LightfallError
from lightfall.signals import signal_guard

#: Largest asset file read (bytes on disk).
MAX_ASSET_BYTES = 4 << 30
#: Most files one USD asset's composition may open (its layer stack, references, clips).
MAX_LAYERS = 10_000
#: Share of the host's free memory the assets of a scene may take once read.
MEMORY_SHARE = 0.5
#: Largest distance from the origin of any point of an asset (m), as for the scene's own numbers.
MAX_DISTANCE = 1e5
#: Largest wind speed of a wind volume (m/s), as for [wind] speed: beyond the strongest tornado.
MAX_WIND_SPEED = 150.0

_KINDS = {stat.S_IFIFO: "a FIFO (named pipe)", stat.S_IFDIR: "a folder", stat.S_IFCHR: "a character device",
          stat.S_IFBLK: "a block device", stat.S_IFSOCK: "a socket"}


def _name(path) -> str:
    return repr(str(path))


def regular_file(path: str | Path, key: str, what: str) -> Path:
    """``path`` resolved (symbolic links followed), refused in one line unless it is a regular
    file of at most :data:`MAX_ASSET_BYTES` (``what``: what ``key`` requires)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise LightfallError(f"{key}: {_name(path)} is not a readable file; {what} is required") from None
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise LightfallError(f"{key}: {_name(path)} is a symbolic link loop; {what} is required") from None
        raise LightfallError(f"{key}: {_name(path)} cannot be read ({e.strerror or e}); {what} is required") from None
    except ValueError:  # a NUL in the name
        raise LightfallError(f"{key}: {_name(path)} is not a file name; {what} is required") from None
    if not stat.S_ISREG(st.st_mode):
        kind = _KINDS.get(stat.S_IFMT(st.st_mode), "not a regular file")
        raise LightfallError(f"{key}: {_name(path)} is {kind}, not a regular file; {what} is required")
    if st.st_size > MAX_ASSET_BYTES:
        raise LightfallError(f"{key}: {_name(path)} is {st.st_size / 2**30:.1f} GiB; assets of at most "
                             f"{MAX_ASSET_BYTES >> 30} GiB are read")
    return Path(os.path.realpath(path))


def _blocks(path: str | Path, key: str, what: str):
    """The content of the regular file ``path`` (:func:`regular_file`) in blocks of at most 16
    MiB, opened without blocking (a FIFO swapped in after the check is refused, never waited
    on), and checked again on the open file; the first item is its ``os.stat_result``."""
    p = regular_file(path, key, what)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as e:
        raise LightfallError(f"{key}: {_name(path)} cannot be read ({e.strerror or e}); {what} is required") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_size > MAX_ASSET_BYTES:
            raise LightfallError(f"{key}: {_name(path)} is not a regular file of at most {MAX_ASSET_BYTES >> 30} GiB; "
                                 f"{what} is required")
        yield st
        left = st.st_size
        while left > 0:
            b = os.read(fd, min(left, 1 << 24))
            if not b:
                break
            yield b
            left -= len(b)
    except OSError as e:
        raise LightfallError(f"{key}: {_name(path)} cannot be read ({e.strerror or e}); {what} is required") from None
    finally:
        os.close(fd)


def read_bytes(path: str | Path, key: str, what: str) -> bytes:
    """The whole content of the regular file ``path`` (:func:`_blocks`)."""
    blocks = _blocks(path, key, what)
    next(blocks)
    return b"".join(blocks)


def file_digest(path: str | Path, key: str, what: str) -> tuple[str, int, tuple[int, int]]:
    """SHA-256 (hex), size and identity (device, inode) of the regular file ``path``, read in
    blocks from one open file (a file renamed over it meanwhile is not mixed in)."""
    blocks = _blocks(path, key, what)
    st = next(blocks)
    h, size = hashlib.sha256(), 0
    for b in blocks:
        h.update(b)
        size += len(b)
    return h.hexdigest(), size, (st.st_dev, st.st_ino)


def available_host_bytes() -> int | None:
    """Free host memory (bytes), or None where the system does not say."""
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


class MemoryBudget:
    """The host memory the assets of one scene take once read (bytes): each reader adds what
    it will allocate (:func:`check_memory`) before allocating it, and the sum must stay within
    :data:`MEMORY_SHARE` of the memory free when the budget was opened."""

    def __init__(self):
        self.free = available_host_bytes()
        self.used = 0.0


_BUDGET: contextvars.ContextVar[MemoryBudget | None] = contextvars.ContextVar("lightfall_asset_budget", default=None)


@contextmanager
def memory_budget():
    """The block reads one scene's assets (lightfall.scene.schema.resolve): their memory adds up
    (:class:`MemoryBudget`); yields the budget."""
    budget = MemoryBudget()
    token = _BUDGET.set(budget)
    try:
        yield budget
    finally:
        _BUDGET.reset(token)


def check_memory(key: str, path, need: float, what: str) -> None:
    """Refuse, before allocating, an asset whose reading takes ``need`` bytes of host memory
    (``what`` says what it is) when that, with the scene's assets read before it (the open
    :func:`memory_budget`), is more than :data:`MEMORY_SHARE` of the free memory."""
    budget = _BUDGET.get()
    before = budget.used if budget is not None else 0.0
    have = budget.free if budget is not None else available_host_bytes()
    if have is not None and before + need > MEMORY_SHARE * have:
        also = f" (with the {before / 2**30:.2f} GiB of the scene's assets before it)" if before else ""
        raise LightfallError(f"{key}: {_name(path)} is {what}: reading it needs about {need / 2**30:.2f} GiB of "
                             f"host memory{also}, {have / 2**30:.2f} GiB is free; at most {MEMORY_SHARE:g} of the "
                             "free memory is used for assets: a smaller asset is required")
    if budget is not None:
        budget.used += need


def digest_bytes(*blobs: bytes) -> str:
    h = hashlib.sha256()
    for b in blobs:
        h.update(hashlib.sha256(b).digest())
    return h.hexdigest()


# ----------------------------------------------------------------------------------------------
# What a command writes: never an input, always under a name of its own first


def unique_temp(path: str | Path) -> Path:
    """A temporary name beside ``path``, unique to this process and this write:
    ``.<name>.<pid>-<random>.tmp<suffix>`` (the pattern lightfall.output.files.remove_stale clears
    once its process is gone). Two commands writing the same file never share one."""
    path = Path(path)
    return path.parent / f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp{path.suffix}"


@contextmanager
def replacing(path: str | Path, key: str):
    """Write ``path`` in one step: the block writes the temporary file it is given
    (:func:`unique_temp`), which then replaces ``path`` (``os.replace``, never interrupted by a
    signal: lightfall.signals); on any failure or signal the temporary is removed and ``path``
    is left as it was. An OSError becomes one line naming ``key``."""
    path = Path(path)
    tmp = unique_temp(path)
    try:
        yield tmp
        with signal_guard.holding():
            os.replace(tmp, path)
    except OSError as e:
        raise LightfallError(f"{key}: writing {str(path)!r} failed ({e.strerror or e}); nothing was written "
                             "there") from None
    finally:
        try:
            os.remove(tmp)
        except OSError:
            pass


def same_file(a: str | Path, b: str | Path) -> bool:
    """Whether the paths ``a`` and ``b`` name one file (links followed; a path not there yet
    is compared by its resolved name)."""
    try:
        sa, sb = os.stat(a), os.stat(b)
        return (sa.st_dev, sa.st_ino) == (sb.st_dev, sb.st_ino)
    except (OSError, ValueError):
        return os.path.realpath(a) == os.path.realpath(b)


def check_not_input(output: str | Path, inputs, key: str = "output") -> None:
    """Refuse, in one line, an ``output`` that is one of the files a command reads
    (``inputs``: a scene's assets and every file their USD composition opens, the scene file,
    the file being flattened): writing it would destroy the user's own data."""
    for f in inputs:
        if same_file(output, f):
            raise LightfallError(f"{key}: {str(output)!r} is an input of this command ({str(f)!r}); writing it would "
                                 "replace it: name another output file")


# ----------------------------------------------------------------------------------------------
# .npz


def _npy_header(fp) -> tuple[tuple, bool, np.dtype]:
    version = np.lib.format.read_magic(fp)
    if version == (1, 0):
        return np.lib.format.read_array_header_1_0(fp)
    if version in ((2, 0), (3, 0)):
        return np.lib.format.read_array_header_2_0(fp)
    raise ValueError(f"unsupported .npy version {version}")


def read_npz(path: str | Path, key: str, what: str, specs: dict, cost) -> tuple[dict[str, np.ndarray], str]:
    """The arrays ``specs`` names of the ``.npz`` at ``path`` as float64, each checked before it
    is read: ``specs[name] = (ndims allowed, required)``; a plain integer or float dtype, its
    bytes consistent with the archive (a header that asks for more than the member holds is
    refused), every value finite. ``cost(shapes)`` (name -> shape of the arrays present) is the
    host memory (bytes) the caller's use of them takes: refused first if it does not fit
    (:func:`check_memory`). Unknown members are ignored. Returns the arrays and the digest of
    the bytes read (:func:`digest_bytes`)."""
    data = read_bytes(path, key, what)
    where = f"{key}: {_name(path)}"
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
        members = {n[:-4] if n.endswith(".npy") else n: archive.getinfo(n) for n in archive.namelist()}
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError, EOFError, KeyError):
        raise LightfallError(f"{where} cannot be read as .npz (not a zip archive of .npy arrays); {what} is "
                             "required") from None
    headers = {}
    for name, (ndims, required) in specs.items():
        info = members.get(name)
        if info is None:
            if required:
                raise LightfallError(f"{where} has no {name!r} array; {what} is required")
            continue
        try:
            with archive.open(info) as fp:
                shape, fortran, dtype = _npy_header(fp)
                start = fp.tell()
        except Exception as e:  # noqa: BLE001 - whatever the bytes are, they are not an .npy header
            raise LightfallError(f"{where} {name!r} is not a readable .npy array ({type(e).__name__}); {what} is "
                                 "required") from None
        if dtype.kind not in "fiu" or dtype.fields is not None or dtype.subdtype is not None or dtype.itemsize > 8:
            raise LightfallError(f"{where} {name!r} holds {dtype.str!r} values; numbers (an integer or float "
                                 f"dtype) are required")
        if len(shape) not in ndims:
            dims = " or ".join(str(d) for d in ndims)
            raise LightfallError(f"{where} {name!r} has shape {tuple(shape)}; an array of {dims} dimensions is "
                                 f"required for {what}")
        nbytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
        if start + nbytes != info.file_size:
            raise LightfallError(f"{where} {name!r} is inconsistent: its header says {tuple(shape)} "
                                 f"({nbytes} bytes), the archive holds {max(0, info.file_size - start)}; a file "
                                 "written by numpy.savez is required")
        headers[name] = (shape, fortran, dtype, start)
    check_memory(key, path, cost({n: h[0] for n, h in headers.items()}), what)
    out = {}
    for name, (shape, fortran, dtype, start) in headers.items():
        try:
            with archive.open(members[name]) as fp:
                fp.read(start)
                buf = fp.read(int(np.prod(shape, dtype=object)) * dtype.itemsize)
        except (zipfile.BadZipFile, OSError, EOFError, ValueError, RuntimeError) as e:
            raise LightfallError(f"{where} {name!r} cannot be read ({e}); {what} is required") from None
        if len(buf) != int(np.prod(shape, dtype=object)) * dtype.itemsize:
            raise LightfallError(f"{where} {name!r} is truncated; {what} is required")
        a = np.frombuffer(buf, dtype=dtype).reshape(shape, order="F" if fortran else "C")
        with np.errstate(over="ignore", invalid="ignore"):
            a = a.astype(np.float64)
        if not np.all(np.isfinite(a)):
            raise LightfallError(f"{where} {name!r} has non-finite values (nan or inf); finite numbers are required")
        out[name] = a
    return out, digest_bytes(data)


def scalar(a: np.ndarray | None, name: str, where: str, default=None, *, lo: float, hi: float, unit: str,
           n: int = 1) -> np.ndarray | None:
    """An array of exactly ``n`` numbers (a scalar when n = 1) in [lo, hi], or ``default`` if
    absent."""
    if a is None:
        return default
    v = np.asarray(a, dtype=np.float64).reshape(-1)
    if v.size != n:
        need = "one number" if n == 1 else f"{n} numbers"
        raise LightfallError(f"{where} {name!r} holds {v.size} numbers; {need} ({unit.strip()}) is required")
    if not np.all((v >= lo) & (v <= hi)):
        raise LightfallError(f"{where} {name!r} is {np.array2string(v, precision=6)}; each must be in {lo:g} .. "
                             f"{hi:g}{unit}")
    return v


# ----------------------------------------------------------------------------------------------
# OBJ

#: Most vertices and faces of an OBJ asset.
MAX_OBJ_ELEMENTS = 50_000_000


def read_obj(path: str | Path, key: str, what: str = "an OBJ triangle mesh") -> tuple[np.ndarray, np.ndarray, str]:
    """Vertices (V, 3) m and triangles (F, 3) of an OBJ file (polygons fanned; ``v`` and ``f``
    lines, the rest ignored), every vertex finite and within :data:`MAX_DISTANCE`, every index
    of a vertex that exists; and the file's digest."""
    data = read_bytes(path, key, what)
    where = f"{key}: {_name(path)}"
    check_memory(key, path, 40.0 * len(data) + (1 << 20), what)
    verts, faces = [], []
    text = data.decode("utf-8", errors="replace")
    for line_no, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts or parts[0] not in ("v", "f"):
            continue
        try:
            if parts[0] == "v":
                if len(parts) < 4:
                    raise ValueError
                verts.append([float(s) for s in parts[1:4]])
            else:
                idx = [int(s.split("/")[0]) for s in parts[1:]]
                if len(idx) < 3:
                    raise ValueError
                n = len(verts)
                idx = [i - 1 if i > 0 else n + i for i in idx]
                if any(not 0 <= i < n for i in idx):
                    raise LightfallError(f"{where} line {line_no}: face {line.strip()[:60]!r} names a vertex that "
                                         f"does not exist (there are {n} before it); indices 1 .. {n} or -1 .. -{n} "
                                         "are allowed")
                for k in range(1, len(idx) - 1):
                    faces.append((idx[0], idx[k], idx[k + 1]))
        except ValueError:
            raise LightfallError(f"{where} line {line_no} is not valid OBJ: {line.strip()[:60]!r}") from None
        if len(verts) + len(faces) > MAX_OBJ_ELEMENTS:
            raise LightfallError(f"{where} has more than {MAX_OBJ_ELEMENTS} vertices and faces; a smaller mesh is "
                                 "required")
    v = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if not np.all(np.isfinite(v)) or (len(v) and np.abs(v).max() > MAX_DISTANCE):
        raise LightfallError(f"{where} has a vertex that is not finite or beyond {MAX_DISTANCE:g} m of the origin; "
                             "finite coordinates (m) are required")
    return v, f, digest_bytes(data)


def check_points(points: np.ndarray, key: str, path, what: str) -> np.ndarray:
    """Points (N, 3) m of an asset: finite, within :data:`MAX_DISTANCE` of the origin."""
    p = np.asarray(points, dtype=np.float64)
    if not np.all(np.isfinite(p)):
        raise LightfallError(f"{key}: {_name(path)} {what} has a non-finite point (nan or inf); finite points are "
                             "required")
    if p.size and np.abs(p).max() > MAX_DISTANCE:
        raise LightfallError(f"{key}: {_name(path)} {what} has a point {np.abs(p).max():.3g} m from the origin; at "
                             f"most {MAX_DISTANCE:g} m is allowed")
    return p


# ----------------------------------------------------------------------------------------------
# USD


def usd_layers(path: str | Path, key: str, what: str = "a USD file") -> list[Path]:
    """Every file the composition of the USD asset ``path`` opens, ``path`` first: its
    sublayers, references and payloads (``Sdf.Layer.GetCompositionAssetDependencies``) and its
    value clips (assets and manifests), recursively; each checked as a regular file
    (:func:`regular_file`) before its layer is opened, so no stage ever waits on a FIFO or
    follows a link loop. Files inside a ``.usdz`` package are the package's own."""

    top = regular_file(path, key, what)
    seen, order, todo = set(), [], [top]
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        order.append(p)
        if len(order) > MAX_LAYERS:
            raise LightfallError(f"{key}: {_name(path)} composes more than {MAX_LAYERS} files; a smaller asset is "
                                 "required")
        try:
            layer = Sdf.Layer.OpenAsAnonymous(str(p))
        except Tf.ErrorException as e:
            raise LightfallError(f"{key}: {_name(p)} cannot be opened as USD ({usd_error_text(e)}); {what} is "
                                 "required") from None
        if layer is None:
            raise LightfallError(f"{key}: {_name(p)} cannot be opened as USD; {what} is required")
        for ref in _dependencies(layer):
            if not ref or "[" in ref:  # a file inside a package: the package's own
                continue
            q = Path(ref if os.path.isabs(ref) else os.path.join(os.path.dirname(p), ref))
            if p.suffix.lower() == ".usdz":  # a package's references resolve inside it
                continue
            todo.append(regular_file(q, key, f"{what} (composed by {p.name})"))
    return order


def usd_error_text(e: Exception) -> str:
    """The message of a USD error without its C++ location ("Error in '...' at line N in file
    ...: 'message'"), on one line, at most 160 characters."""
    text = " ".join(str(e).split())
    found = [m.group(1) for part in text.split("Error in ") if (m := re.search(r" : '(.*)'\s*-?\s*$", part))]
    return (found[0] if found else text)[:160]


def _dependencies(layer) -> list[str]:
    deps = [str(a) for a in layer.GetCompositionAssetDependencies()]
    stack = list(layer.rootPrims)
    while stack:
        prim = stack.pop()
        stack += list(prim.nameChildren)
        for v in prim.variantSets.values():
            for variant in v.variants.values():
                stack.append(variant.primSpec)
        if prim.HasInfo("clips"):
            for clip_set in prim.GetInfo("clips").values():
                deps += [a.path for a in clip_set.get("assetPaths", [])]
                manifest = clip_set.get("manifestAssetPath")
                if manifest is not None and manifest.path:
                    deps.append(manifest.path)
    return deps


def usd_digest(layers: list[Path], key: str) -> str:
    """SHA-256 of a USD asset's content: every file of its composition (:func:`usd_layers`),
    each hashed in blocks (as :func:`digest_bytes` of their bytes)."""
    h = hashlib.sha256()
    for p in layers:
        h.update(bytes.fromhex(file_digest(p, key, "a USD file")[0]))
    return h.hexdigest()
