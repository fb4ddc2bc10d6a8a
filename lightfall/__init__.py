"""lightfall: GPU-parallel batch simulation of falling lightweight bodies for visual effects.

The pipeline, one module each:

- :mod:`lightfall.bodies`    body shape + fluid -> U, Re, I* (paper Sect. 4.1, Eqs. 1-3)
- :mod:`lightfall.phase`     the Re-I* phase diagram -> main regime L1..L6 (Fig. 3)
- :mod:`lightfall.database`  precomputed trajectory database (Sect. 4.2)
- :mod:`lightfall.wind`      fBm spectral wind field on a shared 2D grid (Sect. 6)
- :mod:`lightfall.simulator` Model / State / step: every body advanced in parallel (Sects. 4.3, 5)
- :mod:`lightfall.scene`     scene files (TOML) -> emitters and bodies
- :mod:`lightfall.usd`       streamed UsdGeom.PointInstancer output

Warp kernels live in :mod:`lightfall.kernels` (the ``kernels/`` folder of the source tree).
"""

from lightfall.errors import LightfallError

__version__ = "0.1.0"

__all__ = ["LightfallError", "__version__"]
