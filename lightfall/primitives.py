"""Calibration constants of the primitive motions (paper Sect. 4.3; SPEC section 5), in one place.

Each constant is a documented default; change it here and every body follows.
"""

from __future__ import annotations

from dataclasses import dataclass, field

#: Mean lateral deviation at landing per unit release height, c_i in D_i = c_i h (Eq. 9), per
#: primitive L1..L6. With Eq. 10, A0 = D_i U / (h Omega) = c_i U / Omega: the initial amplitude
#: is c_i length scales l = U / Omega. Values: calibrated to the paper's Figs. 1, 8, 15-17 and
#: to Razavi (2010)'s leaf deviations (order one release height for tumbling, a few tenths for
#: fluttering, small for steady descent).
DEVIATION_COEFFICIENTS = {
    "SD": 0.05,
    "PT": 0.8,
    "TC": 0.6,
    "PF": 0.5,
    "TH": 0.7,
    "PS": 0.6,
}


@dataclass(frozen=True)
class MotionParams:
    """Constants of motion synthesis shared by every body."""

    #: C_Omega in Omega = C_Omega U / L (SPEC section 5; 1 matches the paper's coin).
    c_omega: float = 1.0
    #: Eq. 7 aspect term epsilon_e of transitional helical motion (TH); PS and SD use 0.
    helical_epsilon: float = 0.3
    #: Eq. 7 ratio k of the helical rose (TH); PS uses 1 (Eq. 8).
    helical_k: float = 4.0
    #: Largest bank angle of PS / TH (rad): SPEC section 5 caps it at 45 degrees.
    max_bank: float = 0.7853981633974483
    #: Splice blend time constant as a fraction of a half period pi / Omega (Sect. 5.3).
    blend_fraction: float = 0.12
    #: Box-Muller log-normal spread of the chaotic scale r (Sect. 4.3.3): r = exp(sigma n).
    chaos_sigma: float = 0.5
    #: Clip range of r (Sect. 4.3.3: r in [0.1, 10]).
    chaos_min: float = 0.1
    chaos_max: float = 10.0
    #: Probability that a TC segment is a tumbling half-turn (else a flutter glide).
    chaos_tumble_probability: float = 0.5
    #: Ground height (m); bodies land there, lie flat and stay.
    ground_height: float = 0.0
    #: Gravity (m/s^2), for the bank angle atan(A_e Omega^2 / g).
    gravity: float = 9.81
    #: c_i per primitive (see :data:`DEVIATION_COEFFICIENTS`).
    deviation: dict = field(default_factory=lambda: dict(DEVIATION_COEFFICIENTS))
