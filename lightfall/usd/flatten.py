"""``lightfall flatten``: one self-contained USD file from an output (docs/design.md §12).

The output's composed stage (value clips, referenced prototype assets) is flattened by
``Usd.Stage.Flatten``: every time sample the clips hold becomes a sample of the file's own
attributes, references are copied in, and the clip folder and assets are no longer needed. The
file is written under a temporary name beside the destination and renamed into place
(:mod:`lightfall.usd.files`), so the destination never holds a partial file.
"""

from __future__ import annotations

import os
from pathlib import Path

from pxr import Sdf, Usd

from lightfall.errors import LightfallError
from lightfall.usd import files


def flatten(source: str | Path, destination: str | Path, *, format: str | None = None) -> Path:
    """Write the composed stage of ``source`` into the one file ``destination`` (.usdc/.usda/.usd;
    ``format`` as for ``lightfall run``); returns its path."""
    source, destination = Path(source), Path(destination)
    fmt = files.output_format(destination, format)
    if not source.is_file():
        raise LightfallError(f"flatten: {str(source)!r} is not a file; a .usdc/.usda/.usd written by lightfall run "
                             "is required")
    if destination.resolve() == source.resolve():
        raise LightfallError(f"flatten: the destination {str(destination)!r} is the source; name another file")
    stage = Usd.Stage.Open(str(source))
    if stage is None:
        raise LightfallError(f"flatten: {str(source)!r} could not be opened as USD")
    layer = stage.Flatten(addSourceFileComment=False)
    layer.customLayerData = dict(stage.GetRootLayer().customLayerData, **{"lightfall:flattened_from": source.name})
    tmp = files.temp_path(destination)
    try:
        if not layer.Export(str(tmp), args={"format": fmt}):
            raise LightfallError(f"flatten: could not write {str(tmp)!r}")
        os.replace(tmp, destination)
    except BaseException:
        files.remove(str(tmp))
        raise
    return destination


def clip_free(path: str | Path) -> bool:
    """Whether the file at ``path`` has no value clips and no external references (it reads no
    other file)."""
    layer = Sdf.Layer.FindOrOpen(str(path))
    return not layer.GetExternalReferences() and not any(
        layer.GetObjectAtPath(p).HasInfo("clips") for p in _prim_paths(layer))


def _prim_paths(layer):
    out = []
    layer.Traverse(Sdf.Path.absoluteRootPath, lambda p: out.append(p) if p.IsPrimPath() else None)
    return out
