"""The Markov chain of primitive motions (paper Sect. 5.2, Table 1; docs/design.md §6).

States are the primitive motions L1..L6 (SD, PT, TC, PF, TH, PS). A body's sequence of states
is non-decreasing (the paper's hypothesis, Sect. 5.1), so a transition matrix is upper
triangular, and a body whose main regime is k only visits states <= k (state k absorbing). One
step is taken at every segment boundary (a half period pi / Omega).

Two sources of chains, one per main regime k (the kernels index a table per k):

- ``"regime"`` (the default, :data:`REGIME_CHAINS`): each regime's own chain over the motions a
  body of that regime shows in experiments: a short steady descent after release, then its
  regime's motion (PT, TC, PF), or for TH and PS the flutter that grows into the helix and the
  helix / flutter that tightens into the spiral (Sect. 5.1's order). A fluttering coin never
  tumbles: in Table 1 restricted to <= 4 the SD row sends 38 % of the bodies into PT, so a
  fluttering coin would tumble for a third of its fall and land upside down half the time.
- ``"paper"``: Table 1 restricted to <= k (each row renormalised over the columns <= k; a row
  with no mass left there jumps to k), or an explicit 6 x 6 matrix restricted the same way.
"""

from __future__ import annotations

import numpy as np

from lightfall.errors import LightfallError
from lightfall.kernels.flags import MOTION_COUNT, Motion
from lightfall.physics.primitives import MOTIONS

M = MOTION_COUNT  # the number of states: every table here is M, M x M or M x M x M

#: Table 1 of the paper: P[i, j] = probability of L(i+1) -> L(j+1).
TABLE_1 = np.array([
    [0.1538, 0.3462, 0.0385, 0.0385, 0.3077, 0.1154],
    [0.0, 0.3261, 0.0217, 0.0870, 0.3043, 0.2609],
    [0.0, 0.0, 0.4444, 0.0833, 0.2500, 0.2222],
    [0.0, 0.0, 0.0, 0.6957, 0.0870, 0.2174],
    [0.0, 0.0, 0.0, 0.0, 0.9231, 0.0769],
    [0.0, 0.0, 0.0, 0.0, 0.0, 1.0000],
])

#: Per main regime k (a :class:`~lightfall.kernels.flags.Motion`), its chain over L1..Lk: the
#: ``chain`` of the regime's row of the motion table (:data:`lightfall.physics.primitives.MOTIONS`, where
#: the weights are explained).
REGIME_CHAINS = {m: [list(row) for row in MOTIONS[m].chain] for m in Motion}

#: Names of the built-in chains a scene's ``[markov] table`` may give.
TABLE_NAMES = ("regime", "paper")

#: Rows of Table 1 sum to 1 only to its printed 4 digits; sums within this are accepted.
ROW_SUM_TOLERANCE = 1e-3

#: Released in SD (L1) unless the scene gives another initial distribution.
DEFAULT_INITIAL = np.eye(M)[Motion.SD - 1]


def validate_matrix(matrix, name: str = "markov.matrix") -> np.ndarray:
    """Return ``matrix`` as a float64 (M, M) upper-triangular stochastic matrix with rows
    normalised exactly, or raise naming the first offending entry."""
    try:
        m = np.asarray(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        raise LightfallError(f"{name}: not a {M} x {M} table of numbers") from None
    if m.shape != (M, M):
        raise LightfallError(f"{name}: shape {m.shape} must be ({M}, {M}) (rows and columns L1..L{M})")
    bad = ~np.isfinite(m)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise LightfallError(f"{name}[{i}][{j}]: {m[i, j]!r} is not a finite number")
    if (m < 0).any():
        i, j = np.argwhere(m < 0)[0]
        raise LightfallError(f"{name}[{i}][{j}]: {m[i, j]!r} must be >= 0 (a probability)")
    below = np.tril(m, -1) != 0
    if below.any():
        i, j = np.argwhere(below)[0]
        raise LightfallError(
            f"{name}[{i}][{j}]: {m[i, j]!r} must be 0: the matrix must be upper triangular "
            f"(primitive motions never go back, L{i + 1} -> L{j + 1} is not allowed)"
        )
    sums = m.sum(axis=1)
    off = np.abs(sums - 1.0) > ROW_SUM_TOLERANCE
    if off.any():
        i = int(np.argmax(off))
        raise LightfallError(f"{name}[{i}]: row sums to {sums[i]:.6g}; each row must sum to 1 (within {ROW_SUM_TOLERANCE:g})")
    return m / sums[:, None]


def validate_initial(initial, name: str = "markov.initial") -> np.ndarray:
    """Return an initial distribution over L1..LM (M,), normalised, or raise."""
    try:
        p = np.asarray(initial, dtype=np.float64)
    except (TypeError, ValueError):
        raise LightfallError(f"{name}: not a list of {M} numbers") from None
    if p.shape != (M,):
        raise LightfallError(f"{name}: shape {p.shape} must be ({M},) (probabilities of L1..L{M})")
    if not np.all(np.isfinite(p)) or (p < 0).any():
        raise LightfallError(f"{name}: {p.tolist()} must be finite probabilities >= 0")
    if abs(p.sum() - 1.0) > ROW_SUM_TOLERANCE:
        raise LightfallError(f"{name}: sums to {p.sum():.6g}; must sum to 1")
    return p / p.sum()


def restricted(matrix: np.ndarray, k: int) -> np.ndarray:
    """The chain of a body of main regime ``k``: states <= k, rows renormalised over the
    columns <= k (state k absorbing). A row with no mass left at or below k jumps to k.
    Returns (M, M); rows and columns above k are zero."""
    m = np.zeros((M, M))
    for i in range(k):
        row = matrix[i, :k].copy()
        s = row.sum()
        if s > 0:
            m[i, :k] = row / s
        else:
            m[i, k - 1] = 1.0
    return m


def restricted_initial(initial: np.ndarray, k: int) -> np.ndarray:
    """The initial distribution of a body of main regime ``k``, renormalised over states <= k
    (a distribution with no mass there starts in k)."""
    p = np.zeros(M)
    s = initial[:k].sum()
    if s > 0:
        p[:k] = initial[:k] / s
    else:
        p[k - 1] = 1.0
    return p


def regime_chain(k: int) -> np.ndarray:
    """:data:`REGIME_CHAINS`' chain of main regime ``k`` as (M, M); rows above k zero."""
    m = np.zeros((M, M))
    rows = np.asarray(REGIME_CHAINS[k], dtype=np.float64)
    m[:len(rows)] = rows
    return m


def chains(table="regime") -> np.ndarray:
    """The chain of every main regime, (M, M, M) indexed [k-1, i-1, j-1]: ``table`` is
    ``"regime"`` (:data:`REGIME_CHAINS`), ``"paper"`` (Table 1 restricted to <= k) or an M x M
    matrix (validated, restricted to <= k)."""
    if isinstance(table, str):
        if table not in TABLE_NAMES:
            raise LightfallError(f"markov.table: {table!r} is not allowed; allowed: {', '.join(TABLE_NAMES)}")
        if table == "regime":
            return np.stack([regime_chain(k) for k in Motion])
        table = TABLE_1
    m = validate_matrix(table)
    return np.stack([restricted(m, k) for k in Motion])


def cdf_tables(per_regime: np.ndarray, initial: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative tables for the device from the chains of :func:`chains` (M, M, M): transitions
    (M, M, M) indexed [k-1, i-1, j-1] and initial states (M, M) indexed [k-1, j-1], both
    float32, the last column of each row 1."""
    trans = np.zeros((M, M, M))
    init = np.zeros((M, M))
    for k in Motion:
        trans[k - 1] = np.cumsum(per_regime[k - 1], axis=1)
        init[k - 1] = np.cumsum(restricted_initial(initial, k))
    # rows at or below k end exactly at 1 so a draw u < 1 always finds a state
    for k in Motion:
        trans[k - 1, :k, k - 1:] = 1.0
        init[k - 1, k - 1:] = 1.0
    return trans.astype(np.float32), init.astype(np.float32)
