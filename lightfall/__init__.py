"""lightfall: GPU-parallel batch simulation of falling lightweight bodies for visual effects.

The pipeline, one layer a package, lowest first (docs/design.md §21):

- :mod:`lightfall.physics`     bodies, the phase diagram, the six motions and their chains, the
  trajectory database (paper Sects. 4.1-4.3)
- :mod:`lightfall.shot`        the user's files: assets, terrain and colliders, wind, USD sources
- :mod:`lightfall.scene`       the scene's schema and the bodies drawn from it
- :mod:`lightfall.simulation`  Model / State / step: every body advanced in parallel (Sects. 4.3, 5)
- :mod:`lightfall.output`      frame sinks: the streamed UsdGeom.PointInstancer, clips, farm chunks
- :mod:`lightfall.analysis`    written files read back: stats, previews, the live view
- :mod:`lightfall.cli`         the command line

Warp kernels live in :mod:`lightfall.kernels` (the ``kernels/`` folder of the source tree).
"""

from lightfall.errors import LightfallError

__version__ = "0.1.0"

__all__ = ["LightfallError", "__version__"]
