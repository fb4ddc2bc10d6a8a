"""Warp's PCG random numbers (warp/native/rand.h) replicated in NumPy uint32 arithmetic, for the
tests that predict a body's random choices from its stream (tests/test_oracles.py): a body's
stream is ``rand_init(seed, body_id)`` and each ``wp.randf`` one :func:`randf` step."""

import numpy as np

U32 = np.uint32


def rand_pcg(state) -> np.ndarray:
    """``rand_pcg``: one PCG hash of a uint32 array (wrapping arithmetic)."""
    s = np.asarray(state, dtype=U32)
    b = s * U32(747796405) + U32(2891336453)
    c = ((b >> ((b >> U32(28)) + U32(4))) ^ b) * U32(277803737)
    return (c >> U32(22)) ^ c


def rand_init(seed, offset) -> np.ndarray:
    """``rand_init(seed, offset)`` = pcg(uint32(seed) + pcg(uint32(offset))) (int32 arguments)."""
    seed_u = np.asarray(seed).astype(np.int64).astype(np.int32).view(U32)
    off_u = np.atleast_1d(np.asarray(offset).astype(np.int64).astype(np.int32)).view(U32)
    return rand_pcg(seed_u + rand_pcg(off_u))


def randf(state) -> tuple[np.ndarray, np.ndarray]:
    """``randf``: (new state, float32 in [0, 1 - 2^-24]) = (pcg(state) >> 8) / 2^24."""
    s = rand_pcg(state)
    return s, (s >> U32(8)).astype(np.float32) * np.float32(1.0 / 16777216.0)


def draws(state, count: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` successive uniforms of each stream (N, count) float32 and the streams after."""
    out = []
    for _ in range(count):
        state, u = randf(state)
        out.append(u)
    return np.stack(out, axis=-1), state
