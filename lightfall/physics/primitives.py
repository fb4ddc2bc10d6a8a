"""Calibration constants of the primitive motions (paper Sect. 4.3; docs/design.md §5), in one place.

Each constant is a documented default; change it here and every body follows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pydantic import field_validator, model_validator

from lightfall.kernels.flags import MOTION_COUNT, PLANAR_MOTIONS, Motion
from lightfall.validation import config_dataclass, fail


@dataclass(frozen=True)
class MotionRow:
    """One primitive motion's host-side constants: a row of :data:`MOTIONS`."""

    #: The motion (its code ``motion.name``, its paper name ``motion.long_name``).
    motion: Motion
    #: Its legend label in pictures of paths ("PF flutter").
    label: str
    #: Its colour in pictures of paths (lightfall.analysis.preview; matplotlib colour).
    colour: str
    #: Its region's colour in the phase diagram (lightfall.analysis.plotting).
    region_colour: str
    #: Deviation coefficient c_i of Eq. 9 (see :data:`MOTIONS`).
    deviation: float
    #: The Markov chain of the bodies whose main regime is this motion (the ``"regime"`` chains,
    #: lightfall.physics.markov): rows L1 .. L(this motion) over columns L1..L6, each row summing to 1.
    chain: tuple

    @property
    def planar(self) -> bool:
        """Whether the motion plays trajectory-database segments (else Eq. 7's rose)."""
        return self.motion in PLANAR_MOTIONS


#: Every primitive motion's row, indexed by :class:`~lightfall.kernels.flags.Motion`: a new motion
#: is a member of the enum, a row here and its kernel code.
#:
#: Deviation coefficients c_i of Eq. 9 (D_i = c_i h): with Eq. 10 the initial amplitude is
#: A0 = D_i U / (h Omega) = c_i U / Omega = c_i l, l = U / Omega the body's length scale, so c_i
#: is the amplitude in length scales: the Eq. 7 radius A_e of SD, TH and PS, and the glide length
#: (the search key 2 c_i l) of PT, TC and PF. Calibrated to the paper's Figs. 1, 8, 15-17: a coin
#: flutters over about its diameter (PF 0.5), tumbling cards glide farther (PT 0.8, TC 0.6), a
#: steady descent barely moves (SD 0.05). A leaf's helix and spiral (TH 0.55, PS 0.45) move
#: sideways at A_e Omega = c_i U, about half the fall speed, so that with the per-body and
#: per-segment amplitude factors and the rose's swing the sideways speed stays below the fall
#: speed; at helical_rate 0.7 their radius is c_i / 0.7 chords (0.8 and 0.65 L). (The paper's
#: figures were read as TH 1.5, PS 1.2: sideways at 1.5 U.)
#:
#: Chains (docs/design.md §6): the first motion is short: SD stays with probability 0.3 a half
#: period (mean 1.4 half periods of steady descent after release), then goes to the regime's
#: motion. TH's bodies pass through a flutter that grows into the helix (PF stays 0.6, 2.5 half
#: periods on average); PS's pass through flutter and helix before the spiral. The weights are
#: chosen, not measured: Table 1 gives the order of motions, not their durations per regime.
MOTIONS = {row.motion: row for row in (
    MotionRow(Motion.SD, "SD steady", "#7f7f7f", "#d9d9d9", 0.05,
              ((1.0, 0, 0, 0, 0, 0),)),
    MotionRow(Motion.PT, "PT tumble", "#d62728", "#f4a582", 0.8,
              ((0.3, 0.7, 0, 0, 0, 0), (0, 1.0, 0, 0, 0, 0))),
    MotionRow(Motion.TC, "TC chaotic", "#ff7f0e", "#fddbc7", 0.6,
              ((0.3, 0, 0.7, 0, 0, 0), (0, 0, 1.0, 0, 0, 0), (0, 0, 1.0, 0, 0, 0))),
    MotionRow(Motion.PF, "PF flutter", "#1f77b4", "#92c5de", 0.5,
              ((0.3, 0, 0, 0.7, 0, 0), (0, 0, 0, 1.0, 0, 0), (0, 0, 0, 1.0, 0, 0), (0, 0, 0, 1.0, 0, 0))),
    MotionRow(Motion.TH, "TH helical", "#9467bd", "#b2abd2", 0.55,
              ((0.2, 0, 0, 0.4, 0.4, 0), (0, 0, 0, 0, 1.0, 0), (0, 0, 0, 0, 1.0, 0), (0, 0, 0, 0.6, 0.4, 0),
               (0, 0, 0, 0, 1.0, 0))),
    MotionRow(Motion.PS, "PS spiral", "#2ca02c", "#5e3c99", 0.45,
              ((0.2, 0, 0, 0.3, 0.2, 0.3), (0, 0, 0, 0, 0, 1.0), (0, 0, 0, 0, 0, 1.0), (0, 0, 0, 0.5, 0.2, 0.3),
               (0, 0, 0, 0, 0.6, 0.4), (0, 0, 0, 0, 0, 1.0))),
)}
assert list(MOTIONS) == list(Motion) and all(len(r.chain) == r.motion and all(len(c) == MOTION_COUNT for c in r.chain)
                                            for r in MOTIONS.values()), "MOTIONS: one row per Motion, in order"

#: c_i per motion code (the default of :attr:`MotionParams.deviation`), from :data:`MOTIONS`.
DEVIATION_COEFFICIENTS = {m.name: row.deviation for m, row in MOTIONS.items()}



@config_dataclass("params.")
class MotionParams:
    """Constants of motion synthesis shared by every body."""

    #: C_Omega in Omega = C_Omega U / L (docs/design.md §5; 1 matches the paper's coin).
    c_omega: float = 1.0
    #: Eq. 7 aspect term epsilon_e of transitional helical motion (TH); PS and SD use 0. The
    #: rose r = A_e (1 + eps sin k psi) has no loops, its heading turning forward all the way
    #: round, while eps < 1 / (1 + k^2) (the curvature's sign: r^2 + 2 r'^2 - r r'' > 0):
    #: 0.12 with k = 2 (0.3 with k = 4 made the heading spin back and forth several times a
    #: revolution).
    helical_epsilon: float = 0.12
    #: Eq. 7 ratio k of the helical rose (TH), a whole number (the phase is wrapped at splices);
    #: PS uses 1 (Eq. 8).
    helical_k: float = 2.0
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
    #: 1.5 x 90 deg / 7).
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

    # Every body its own motion (docs/design.md §5, variety). Per-body factors are log-normal,
    # exp(sigma n - sigma^2 / 2) (mean 1: an emitter's mean keeps today's value), drawn on the
    # host from the population's hash streams of (scene seed, body id)
    # (lightfall.simulation.simulator.body_variety); per-segment factors exp(sigma n) come from the body's
    # own PCG stream at each splice. Each sigma's "off" value is 0.

    #: Per-body sigma of the descent speed factor on U (dimensionless). Identical bodies differ
    #: in small asymmetries of shape, mass and release, and drops of one body take different
    #: paths (docs/design.md §6); no measured spread was found, so 0.09 is our calibration: a
    #: descent CV of about 9 % between identical bodies (at least 3 % is asked of same-point
    #: drops, 8 % of real leaves of one emitter).
    speed_sigma: float = 0.09
    #: The same for bodies whose main regime tumbles (PT, TC): a tumbling plate's descent
    #: depends strongly on its tumbling rate and glide angle, so that pieces of one burst of
    #: confetti spread out in height as they fall.
    tumbling_speed_sigma: float = 0.18
    #: Per-body sigma of the Omega factor (on top of the speed's, which scales Omega as C_Omega
    #: U / L does): period CV about 12 % between identical bodies.
    omega_sigma: float = 0.12
    #: Per-body sigma of the amplitude factor (glide length of planar motions, A_e of Eq. 7).
    amplitude_sigma: float = 0.15
    #: Per-body sigma of the bank factor of TH and PS (on atan's argument A_e Omega^2 / g).
    bank_sigma: float = 0.2
    #: Per-body sigma of the wind lean factor on W (Eq. 19).
    lean_sigma: float = 0.35
    #: Per-body sigma (rad) of the lean axis' turn about z from the normal to the wind (Eq. 19).
    lean_axis_sigma: float = 0.5
    #: Per-body sigma of the flutter's drift over U: a fluttering body (PF segments) drifts
    #: along its plane of flutter at U sigma n (n a per-body normal; its sign the direction),
    #: so that its landing point moves off linearly with the release height (the paper's Eq. 9,
    #: D = c h). Real zigzags are not symmetric about a vertical line. 0.25: 1-yen coins dropped
    #: 50 cm in water land about 11 cm (std per axis) apart, as observed (docs/design.md §6).
    flutter_drift_sigma: float = 0.38
    #: Per-segment sigma of the segment's Omega factor: no two cycles alike.
    segment_rate_sigma: float = 0.1
    #: Per-segment sigma of the segment's amplitude factor.
    segment_amplitude_sigma: float = 0.12
    #: Sigma (rad) of the plane azimuth's turn between planar segments (a random walk): PT, TC
    #: and PF turn their vertical plane, tumbling and fluttering in 3D.
    plane_walk: float = 0.5
    #: Largest tilt (rad) of the random release pose about a random horizontal axis, turning
    #: out into the first segment's orientation over the blend window; 0: released level.
    release_tilt: float = 0.6
    #: Omega of TH and PS segments over the body's Omega (1: the body's). A helix rotates near
    #: the autorotation rate, |omega| ~ 0.7 U / L (Smith 1970: Omega L / 2U ~ 0.35 for
    #: autorotating plates), which with Omega = U / L is 0.7.
    helical_rate: float = 0.7
    #: Soft bank limit (rad): the bank is L tanh(x / L) (L its tan) of x = A_e Omega^2 / g
    #: (with the glide inclination) times the body's factor, so that bodies and segments keep
    #: their own bank (docs/design.md §5).
    bank_limit: float = 1.0471975511965976
    #: Relative swing of the bank within a revolution: tan(bank) (1 + w sin k psi), its rate
    #: part of the angular velocity. 0: constant within a segment.
    bank_wobble: float = 0.25
    #: Inclination of an Eq. 7 body along its path (TH, PS): a
    #: plate that moves sideways glides, inclined toward its motion, tan = glide_tilt x its
    #: sideways speed over its fall speed (A_e Omega / U), combined with the centripetal bank
    #: (tan = hypot of the two) before the body's factor and the soft limit. It is what tilts a
    #: slow spiral in water, whose centripetal bank A_e Omega^2 / g is under a degree; a leaf
    #: in air banks by tens of degrees and barely changes. 0.5: a spiral moving sideways at half
    #: its fall speed is inclined by about 13 degrees (docs/design.md §5).
    glide_tilt: float = 0.5
    #: The release transient (lightfall.kernels.transient): a released body starts with the
    #: velocity it has (at rest, its launch, its source's) and relaxes by quadratic drag with
    #: its own U toward the steady descent before the Markov synthesis takes over. False: the
    #: synthesis from the release on (the paper's model).
    transient: bool = True
    #: The transient ends once the velocity relative to the air is within this share of U of
    #: the steady descent (0, 0, -U) (dimensionless): 0.1, reached from rest after about
    #: 1.5 U / g (atanh 0.9), when the drag has taken 90 % of gravity.
    transient_handover: float = 0.1

    @field_validator("*", mode="before")
    @classmethod
    def _allowed(cls, value, info):
        """Refuse a value the kernels cannot use, with one line naming it (the only check)."""
        if info.field_name == "deviation":
            if not isinstance(value, dict) or set(value) != set(DEVIATION_COEFFICIENTS) or not all(
                    _is_real(v) and math.isfinite(v) and v >= 0 for v in value.values()):
                raise fail(f"{value!r} is not allowed; allowed: a finite c_i >= 0 "
                           f"for each of {', '.join(DEVIATION_COEFFICIENTS)}")
            return value
        if info.field_name == "transient":
            if not isinstance(value, bool):
                raise fail(f"{value!r} is not allowed; allowed: True or False")
            return value
        low, high, what = _RANGES.get(info.field_name, (0.0, math.inf, "a finite number >= 0"))
        if not (_is_real(value) and math.isfinite(value) and low <= value <= high):
            raise fail(f"{value!r} is not allowed; allowed: {what}")
        if info.field_name == "helical_k" and value != math.floor(value):
            raise fail(f"{value!r} is not allowed; allowed: a whole number >= 1 (Eq. 7's phase is wrapped at splices)")
        return value

    @model_validator(mode="after")
    def _ordered(self):
        if self.chaos_min > self.chaos_max:
            raise fail(f"{self.chaos_min!r} is not allowed; allowed: <= chaos_max ({self.chaos_max!r})", at="chaos_min")
        return self


def _is_real(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


#: Allowed ranges (low, high, in words) of the MotionParams fields that are not "a finite number
#: >= 0"; every field is checked against one of them.
_RANGES = {
    "c_omega": (1e-6, math.inf, "a finite number > 0"),
    "helical_k": (1.0, math.inf, "a whole number >= 1"),
    "bank_limit": (1e-6, math.pi / 2 - 1e-6, "0 .. pi/2 rad (exclusive)"),
    "settle_time": (1e-6, math.inf, "a finite number > 0 (s)"),
    "blend_fraction": (1e-6, math.inf, "a finite number > 0"),
    "transient_handover": (1e-3, 1.0, "0.001 .. 1 (a share of U)"),
    "chaos_min": (1e-6, math.inf, "a finite number > 0"),
    "chaos_max": (1e-6, math.inf, "a finite number > 0"),
    "chaos_tumble_probability": (0.0, 1.0, "0 .. 1"),
    "ground_height": (-math.inf, math.inf, "a finite number (m)"),
    "gravity": (1e-6, math.inf, "a finite number > 0 (m/s^2)"),
    "settle_slide": (0.0, 1.0, "0 .. 1"),
    "settle_spin": (0.0, 1.0, "0 .. 1"),
    "helical_rate": (1e-6, math.inf, "a finite number > 0"),
    "release_tilt": (0.0, math.pi, "0 .. pi rad"),
    "bank_wobble": (0.0, 0.99, "0 .. 0.99"),
    "glide_tilt": (0.0, 10.0, "0 .. 10"),
}
