"""``lightfall flatten``: one self-contained USD file from an output (docs/design.md §12).

The output's composed stage (value clips, referenced prototype assets) is flattened by
``Usd.Stage.Flatten``: every time sample the clips hold becomes a sample of the file's own
attributes, references are copied in, and the clip folder and assets are no longer needed. The
file is written under a temporary name beside the destination and renamed into place
(:mod:`lightfall.output.files`), so the destination never holds a partial file.
"""

from __future__ import annotations

from pathlib import Path

from pxr import Sdf, Tf, Usd

from lightfall.errors import LightfallError
from lightfall.output import files
from lightfall.shot.assets import check_not_input, replacing, usd_error_text, usd_layers


def flatten(source: str | Path, destination: str | Path, *, format: str | None = None) -> Path:
    """Write the composed stage of ``source`` into the one file ``destination`` (.usdc/.usda/.usd;
    ``format`` as for ``lightfall run``); returns its path. Every file the source's composition
    opens is checked first as a regular USD file (lightfall.shot.assets.usd_layers: no FIFO pulled in
    by a sublayer blocks it), the destination must be none of them, and any problem (a file that
    is not USD, a read-only or full file system) is one line; the destination is never partial."""
    source, destination = Path(source), Path(destination)
    fmt = files.output_format(destination, format)
    destination = files.output_target(destination)
    if not destination.parent.is_dir():
        raise LightfallError(f"flatten: {str(destination)!r} cannot be written: the folder {str(destination.parent)!r} "
                             "does not exist")
    layers = usd_layers(source, "flatten", "a .usdc/.usda/.usd written by lightfall run")
    check_not_input(destination, layers, "flatten")
    files.remove_stale(destination)  # what killed flattens into this file left behind
    try:
        stage = Usd.Stage.Open(str(source))
    except Tf.ErrorException as e:
        raise LightfallError(f"flatten: {str(source)!r} could not be opened as USD ({usd_error_text(e)})") from None
    if stage is None:
        raise LightfallError(f"flatten: {str(source)!r} could not be opened as USD")
    try:
        layer = stage.Flatten(addSourceFileComment=False)
    except Tf.ErrorException as e:
        raise LightfallError(f"flatten: {str(source)!r} could not be flattened ({usd_error_text(e)})") from None
    layer.customLayerData = dict(stage.GetRootLayer().customLayerData, **{"lightfall:flattened_from": source.name})
    with replacing(destination, "flatten") as tmp:
        try:
            ok = layer.Export(str(tmp), args={"format": fmt})
        except Tf.ErrorException as e:
            raise LightfallError(f"flatten: could not write {str(destination)!r} ({usd_error_text(e)}); nothing was written "
                                 "there") from None
        if not ok:
            raise LightfallError(f"flatten: could not write {str(destination)!r}; nothing was written there")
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
