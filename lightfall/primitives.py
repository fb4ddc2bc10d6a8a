"""Calibration constants of the primitive motions (paper Sect. 4.3; docs/design.md §5), in one place.

Each constant is a documented default; change it here and every body follows.
"""

from __future__ import annotations

from dataclasses import dataclass, field

#: Deviation coefficients c_i of Eq. 9 (D_i = c_i h), per primitive L1..L6. With Eq. 10 the
#: initial amplitude is A0 = D_i U / (h Omega) = c_i U / Omega = c_i l, l = U / Omega the body's
#: length scale, so c_i is the amplitude in length scales: the Eq. 7 radius A_e of SD, TH and
#: PS, and the glide length (the search key 2 c_i l) of PT, TC and PF. Calibrated to the paper's
#: Figs. 1, 8, 15-17: a coin flutters over about its diameter (PF 0.5), tumbling cards glide
#: farther (PT 0.8, TC 0.6), a leaf's helix and spiral span a couple of chords (TH 1.5,
#: PS 1.2: their horizontal speed A_e Omega is then 1.5 U and 1.2 U), a steady descent barely
#: moves (SD 0.05).
DEVIATION_COEFFICIENTS = {
    "SD": 0.05,
    "PT": 0.8,
    "TC": 0.6,
    "PF": 0.5,
    "TH": 1.5,
    "PS": 1.2,
}


@dataclass(frozen=True)
class MotionParams:
    """Constants of motion synthesis shared by every body."""

    #: C_Omega in Omega = C_Omega U / L (docs/design.md §5; 1 matches the paper's coin).
    c_omega: float = 1.0
    #: Eq. 7 aspect term epsilon_e of transitional helical motion (TH); PS and SD use 0.
    helical_epsilon: float = 0.3
    #: Eq. 7 ratio k of the helical rose (TH); PS uses 1 (Eq. 8).
    helical_k: float = 4.0
    #: Largest bank angle of PS / TH (rad): docs/design.md §5 caps it at 45 degrees.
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
    #: Ground height (m); bodies land there, lie flat and stay (see settle_time).
    ground_height: float = 0.0
    #: Landing settle time (s): from the lowest outline point's touchdown the body turns to
    #: lie flat on the side it lands on, slides and spins down, and is at rest after this long
    #: (lightfall.kernels.landing). 0.3 s: a plate of a few centimetres toppling about its
    #: touching edge under gravity takes a few times sqrt(L / g) ~ 0.05-0.1 s, slowed by the air
    #: squeezed out beneath it; 0.3 s is 7 frames at 24 fps (a per-frame turn of at most about
    #: 1.5 x 90 deg / 7). 0 snaps the reference point's landing flat and face up in the step
    #: it reaches the ground, ignoring the outline (the behaviour of lightfall.reference).
    settle_time: float = 0.3
    #: Share of the contact's horizontal velocity the settle's slide starts with (0..1); the
    #: impact's friction takes the rest (Coulomb: about mu times the vertical speed).
    settle_slide: float = 0.5
    #: Share of the contact's yaw rate the settle's spin starts with (0..1).
    settle_spin: float = 0.5
    #: Fastest spin a settle starts with (rad/s): one turn a second. The yaw rate at contact is
    #: the span's heading change over the contact step, which a fast tumble (confetti: Omega
    #: ~ 70 rad/s) can alias; capped, the spin adds at most 15 deg a frame at 24 fps.
    settle_spin_max: float = 6.283185307179586
    #: Gravity (m/s^2), for the bank angle atan(A_e Omega^2 / g).
    gravity: float = 9.81
    #: c_i per primitive (see :data:`DEVIATION_COEFFICIENTS`).
    deviation: dict = field(default_factory=lambda: dict(DEVIATION_COEFFICIENTS))
