"""Warp kernels of lightfall, installed as ``lightfall.kernels``.

This package holds only ``@wp.kernel`` and ``@wp.func`` definitions and the constants they read
(:mod:`lightfall.kernels.flags`); host code in :mod:`lightfall` allocates the arrays and
launches them. Never import it as a bare ``kernels`` (an unrelated PyPI package has that name).
"""
