"""Where the output is written, and how it replaces an earlier one in one step.

A write goes to a temporary file beside the output, ``.<name>.<pid>-<random>.tmp<suffix>``
(and, with parallel writers, a temporary clip folder ``.<stem>.clips.<random>.<pid>.tmp``);
the next write into the same output removes those of processes that no longer run
(:func:`remove_stale`). An output path that is a symbolic link is written through to its
target (:func:`output_target`). Closing
renames the folder to ``<stem>.clips.<random>`` (a new name nothing reads yet) and then the
file onto the output path (``os.replace``, atomic): the one step that changes the output. Each
write has a clip folder of its own, named only by its file, so an earlier output keeps reading
its own clips until the rename; the folder of the output it replaced is removed after. On any
failure the temporaries are removed, so the output path never holds a partial file and a file
already there is left untouched.
"""

from __future__ import annotations

import os
import re
import secrets
import shutil
import stat
from pathlib import Path

from pxr import Tf

from lightfall.errors import LightfallError


def output_format(path: Path, fmt: str | None) -> str:
    """The USD encoding of ``path``: ``fmt`` ("usdc" or "usda"), else the suffix's (.usd is
    crate); a suffix that is not USD's, or that names the other encoding, is refused."""
    suffix = path.suffix.lower()
    if suffix not in (".usd", ".usda", ".usdc"):
        raise LightfallError(f"output: {str(path)!r} does not end in .usdc, .usda or .usd")
    if fmt is None:
        return "usda" if suffix == ".usda" else "usdc"
    if suffix != ".usd" and suffix[1:] != fmt:
        raise LightfallError(f"format: {fmt!r} does not match the output file {str(path)!r}; "
                             f"use a .{fmt} or .usd file name")
    return fmt


def clip_dirs(path: Path) -> tuple[Path, Path]:
    """A new clip folder for the output ``path`` (``<stem>.clips.<random>``) and the temporary
    name it is written under until the output is closed (``.<folder>.<pid>.tmp``)."""
    clip_dir = path.parent / f"{path.stem}.clips.{secrets.token_hex(4)}"
    return clip_dir, path.parent / f".{clip_dir.name}.{os.getpid()}.tmp"


#: The temporaries of a write into ``<name>``: ``.<name>.<pid>-<hex>.tmp<suffix>`` and
#: ``.<stem>.clips.<hex>.<pid>.tmp``; group 1 is the pid of the process that made them.
_TEMP_FILE = r"\.{name}\.(\d+)-[0-9a-f]+\.tmp{suffix}"
_TEMP_CLIPS = r"\.{stem}\.clips\.[0-9a-f]+\.(\d+)\.tmp"


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True  # someone else's live process (or not a pid): not ours to judge
    return True


def remove_stale(path: Path) -> list[Path]:
    """Remove the temporaries that runs writing into ``path`` left when they were killed
    (SIGKILL, a crash, power loss): those named by a process id that no longer runs on this
    machine. A live writer's are kept. Returns what was removed."""

    folder = path.parent if str(path.parent) else Path(".")
    pattern = re.compile("|".join((_TEMP_FILE.format(name=re.escape(path.name), suffix=re.escape(path.suffix)),
                                   _TEMP_CLIPS.format(stem=re.escape(path.stem)))))
    removed = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        m = pattern.fullmatch(entry.name)
        if m is None or _alive(int(m.group(1) or m.group(2))):
            continue
        try:
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(entry.path)
            else:
                os.remove(entry.path)
            removed.append(Path(entry.path))
        except OSError:
            pass
    return removed


def output_target(path: Path) -> Path:
    """The file a write into ``path`` replaces: ``path`` itself, or where it leads when it is a
    symbolic link (the link is kept and the file it names is written). Refuses a link loop and
    anything that is not a regular file (a folder, a FIFO, a device)."""
    path = Path(path)
    if path.is_symlink():
        try:
            path = path.resolve(strict=False)
        except (RuntimeError, OSError):
            raise LightfallError(f"output: {str(path)!r} is a symbolic link loop; a file path is required") from None
        if path.is_symlink():  # resolve() gives up on a loop on some Pythons instead of raising
            raise LightfallError(f"output: {str(path)!r} is a symbolic link loop; a file path is required")
    try:
        st = path.stat()
    except FileNotFoundError:
        st = None
    except OSError as e:
        raise LightfallError(f"output: {str(path)!r} cannot be used ({e.strerror or e})") from None

    if st is not None and not stat.S_ISREG(st.st_mode):
        raise LightfallError(f"output: {str(path)!r} exists and is not a regular file; a .usdc / .usda file path "
                             "is required")
    return path


def remove(path: str, folder: str | None = None) -> None:
    """Remove a temporary file (and a temporary folder), if they are there."""
    try:
        os.remove(path)
    except FileNotFoundError:
        pass
    if folder:
        shutil.rmtree(folder, ignore_errors=True)


def cleanup(stop_first: list, path: str, folder: str | None) -> None:
    """A writer's finalizer: run ``stop_first`` (its clip writers' own finalizers), then remove
    its temporaries."""
    for stop in stop_first:
        stop()
    remove(path, folder)


def bytes_on_disk(path: Path, folder: Path | None) -> int:
    """Size (bytes) of the file ``path`` plus the files in ``folder``, of those that are there."""
    total = 0
    for p in [path] + (sorted(folder.iterdir()) if folder is not None and folder.is_dir() else []):
        try:
            total += p.stat().st_size
        except OSError:
            pass
    return total


def failure_text(error: BaseException) -> str | None:
    """One line saying why a write failed, for an error USD or the operating system raised (the
    first USD error's own text: a full disk gives "Error occurred writing file: No space left
    on device", the rest of the cascade it sets off is dropped); None for any other error."""
    if isinstance(error, Tf.ErrorException):
        texts = [a.commentary for a in error.args if getattr(a, "commentary", "")]
        first = texts[0] if texts else (str(error).strip().splitlines() or ["USD error"])[0]
        return " ".join(first.split())
    if isinstance(error, OSError):
        return error.strerror or str(error)
    return None
