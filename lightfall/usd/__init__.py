"""The USD output: an animated ``UsdGeom.PointInstancer`` per emitter (docs/design.md §9).

This package is the only one that imports ``pxr``. Its modules, by concern:

- :mod:`~lightfall.usd.writer`     :class:`InstancerWriter`: the frames of a run into one file
  or value clips, moved into place atomically
- :mod:`~lightfall.usd.stage`      stage metadata, PointInstancers, prototype prims, constants
- :mod:`~lightfall.usd.prototypes` prototype geometry (no pxr)
- :mod:`~lightfall.usd.samples`    the per-frame time samples and the layer that receives them
- :mod:`~lightfall.usd.clips`      the value-clip writer processes and their shared frame ring
- :mod:`~lightfall.usd.axes`       simulator frame (z up, metres, rad/s) to the stage's, and back
  (no pxr)
- :mod:`~lightfall.usd.extent`     the instances' extent at a frame (no pxr)
- :mod:`~lightfall.usd.files`      temporary names, the atomic rename, clean-up
- :mod:`~lightfall.usd.reader`     validation, and written stages read back into the simulator's
  frame (for stats and preview)
- :mod:`~lightfall.usd.device`     the writer's per-frame arrays prepared on the simulator's device
  (Warp, no pxr)
- :mod:`~lightfall.usd.flatten`    one self-contained file from an output (``lightfall flatten``)
- :mod:`~lightfall.usd.source`     the user's Mesh, Points and PointInstancer prims read as sources
- :mod:`~lightfall.usd.detach`     the layers that hide detached instances on their source
- ``blender_import.py``            the import script for Blender (``lightfall blender-script``;
  run under Blender's Python, never imported by lightfall)

The names below load on first use, so that the modules without pxr (prototypes, axes,
extent, device) import where usd-core is not installed.
"""

from __future__ import annotations

import importlib

#: Public name -> the module that defines it.
_API = {
    "InstancerWriter": "writer",
    "SAVE_EVERY_BYTES": "writer",
    "EmitterSpec": "stage",
    "WriterProcessError": "clips",
    "frame_layout": "clips",
    "instance_extent": "extent",
    "validation_errors": "reader",
    "read_tracks": "reader",
}

__all__ = sorted(_API)


def usd_version() -> str:
    """The version of the USD library that writes the output (usd-core), e.g. "0.25.11";
    ImportError where it is not installed."""
    from pxr import Usd

    return ".".join(map(str, Usd.GetVersion()))


def __getattr__(name: str):
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_API))
