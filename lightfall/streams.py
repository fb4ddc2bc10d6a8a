"""Per-body random streams: every random value of a body a pure function of (scene seed,
body id, stream), so a body keeps its draws whatever the other bodies, the count scale, the
batch, the shard or the machine (docs/design.md §1, identity and randomness).

Determinism. Every random draw of body ``i`` is ``uniform(seed, i, stream)``, a stateless
counter-based hash of (scene seed, body id, stream) and nothing else, so a body keeps its
values when other bodies are added or removed after it, when only a subset of ids is sampled
(``sample_population(scene, ids=...)``), and on any machine. The hash, in uint64 arithmetic
(wrapping mod 2^64), is splitmix64 (Steele, Lea & Flood 2014; Vigna's constants)::

    G       = 0x9E3779B97F4A7C15                      # the golden-ratio increment
    mix(z)  = z ^= z >> 30; z *= 0xBF58476D1CE4E5B9;
              z ^= z >> 27; z *= 0x94D049BB133111EB; z ^ (z >> 31)
    key     = mix(mix(seed + G) + (stream + 1) * G)    # one per (seed, stream)
    h       = mix(key + (id + 1) * G)                  # output id+1 of splitmix64 seeded with key
    uniform = (h >> 11) * 2^-53                        # in [0, 1), 53 random bits

Streams 0 .. 63 are the population's (:data:`STREAMS`, lightfall.scene.population); other parts of lightfall that draw per
body (plane azimuth, Markov steps, ...) use streams >= :data:`FIRST_FREE_STREAM`.
"""

from __future__ import annotations

import numpy as np

from lightfall.threads import run_all, setup_workers

_MASK = (1 << 64) - 1
GOLDEN = 0x9E3779B97F4A7C15
_M1 = 0xBF58476D1CE4E5B9
_M2 = 0x94D049BB133111EB

#: The draw streams of the population (one per random quantity).
STREAMS = {
    "position_0": 0,
    "position_1": 1,
    "position_2": 2,
    "release_time": 3,
    "size_a": 4,  # diameter, length or mesh scale
    "size_b": 5,  # width
    "thickness": 6,
    "density": 7,  # density or mass
    "color_0": 8,  # red, or the palette entry
    "color_1": 9,
    "color_2": 10,
    "prototype": 11,
    "regime_re": 12,  # the fuzzy phase-diagram boundary (lightfall.physics.phase.classify_fuzzy)
    "regime_i_star": 13,
    "surface_heading": 20,  # a body's heading about the normal of the surface it starts on (lightfall.shot.sources)
}
#: First stream other modules may use for their own per-body draws.
FIRST_FREE_STREAM = 64


def _mix_int(z: int) -> int:
    """splitmix64 finaliser on a Python int (mod 2^64)."""
    z &= _MASK
    z = ((z ^ (z >> 30)) * _M1) & _MASK
    z = ((z ^ (z >> 27)) * _M2) & _MASK
    return z ^ (z >> 31)


#: Bodies per block of the vectorised hash: a block's uint64 temporaries stay in cache and are
#: reused, where a pass over all N bodies at once would allocate (and page in) each of them anew.
HASH_BLOCK = 1 << 16


def _mix(z: np.ndarray, tmp: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser, in place on a uint64 array (wraps mod 2^64); ``tmp`` is scratch of
    the same shape."""
    np.right_shift(z, np.uint64(30), out=tmp)
    z ^= tmp
    z *= np.uint64(_M1)
    np.right_shift(z, np.uint64(27), out=tmp)
    z ^= tmp
    z *= np.uint64(_M2)
    np.right_shift(z, np.uint64(31), out=tmp)
    z ^= tmp
    return z


def stream_key(seed: int, stream: int) -> int:
    """The 64-bit key of one (seed, stream) pair."""
    if int(seed) < 0 or int(stream) < 0:
        raise ValueError(f"seed {seed} and stream {stream} must be >= 0")
    return _mix_int(_mix_int(int(seed) + GOLDEN) + (int(stream) + 1) * GOLDEN)


def _hash_blocks(seed: int, ids, stream: int):
    """The 64 random bits of each body id, block by block (:data:`HASH_BLOCK`): yields (a, b, h),
    h the uint64 hashes of ``ids.ravel()[a:b]`` in a scratch buffer the next block overwrites."""
    ids = np.asarray(ids)
    if ids.size and (not np.issubdtype(ids.dtype, np.integer) or ids.min() < 0):
        raise ValueError("body ids must be integers >= 0")
    key = np.uint64(stream_key(seed, stream))
    flat = ids.reshape(-1)
    z = np.empty(min(HASH_BLOCK, flat.size), dtype=np.uint64)
    tmp = np.empty_like(z)
    with np.errstate(over="ignore"):
        for a in range(0, flat.size, HASH_BLOCK):
            b = min(a + HASH_BLOCK, flat.size)
            h, t = z[:b - a], tmp[:b - a]
            h[...] = flat[a:b]
            h += np.uint64(1)
            h *= np.uint64(GOLDEN)
            h += key  # key + (id + 1) G
            yield a, b, _mix(h, t)


def for_blocks(fn, n: int, block: int = HASH_BLOCK) -> None:
    """``fn(a, b)`` for the consecutive ranges a..b-1 of ``block`` rows covering 0..n-1, on the
    set-up's threads (lightfall.threads.setup_workers; numpy releases the GIL in its array
    loops): each range is computed the same way whatever the others, so the result is the same
    on any machine."""
    ranges = [(a, min(a + block, n)) for a in range(0, n, block)]
    run_all(fn, ranges, setup_workers(len(ranges)), "lightfall-blocks")


def hash_u64(seed: int, ids, stream: int) -> np.ndarray:
    """64 random bits for each body id (uint64 array shaped like ``ids``)."""
    ids = np.asarray(ids)
    out = np.empty(ids.size, dtype=np.uint64)
    for a, b, h in _hash_blocks(seed, ids, stream):
        out[a:b] = h
    return out.reshape(ids.shape)


def uniform(seed: int, ids, stream: int) -> np.ndarray:
    """A uniform float64 in [0, 1) for each body id, from (seed, id, stream) only."""
    ids = np.asarray(ids)
    out = np.empty(ids.size, dtype=np.float64)
    for a, b, h in _hash_blocks(seed, ids, stream):
        h >>= np.uint64(11)
        np.multiply(h, 1.0 / 9007199254740992.0, out=out[a:b])  # 53 bits, exactly as float64
    return out.reshape(ids.shape)
