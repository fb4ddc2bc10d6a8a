"""The six primitive motions, the bit layout of ``State.flags`` and the segment kinds, shared
by the host (:mod:`lightfall.physics.primitives`' motion table, :mod:`lightfall.simulation.types`,
:mod:`lightfall.simulation.simulator`) and the kernels: one definition, as Python enums, and the
``wp.constant`` copies derived from them that the kernels read (``MOTION_SD`` .. ``MOTION_PS``,
``FLAG_*``, ``KIND_*``).

:class:`Motion` is the one name of a primitive motion everywhere: a body's Markov state, its
main regime (:data:`lightfall.physics.phase.Regime` is this enum), the rows and columns of the Markov
tables, the keys of the host's motion table (:data:`lightfall.physics.primitives.MOTIONS`: names,
colours, deviation coefficients, each regime's chain) from which every per-motion table shape
is derived (:data:`MOTION_COUNT`). Two families of path (docs/design.md §5):

- *planar* motions (:data:`PLANAR_MOTIONS`: PT, TC, PF) play trajectory-database segments in a
  vertical plane;
- *rose* motions (SD, TH, PS) follow the closed-form path of the paper's Eq. 7 (a rose about a
  centre falling at U: a circle for SD and PS, a rose of k petals for TH).

``State.flags`` (int32 per body):

- bits 0-2 (:attr:`BodyFlags.STATE_MASK`): the Markov state, a :class:`Motion` 1..6;
- bit 3 (:attr:`BodyFlags.SIDE`): glide side +1 when set, -1 when clear; the spin direction of
  Eq. 7 motions;
- bit 4 (:attr:`BodyFlags.LANDED`): on the ground, at rest;
- bit 5 (:attr:`BodyFlags.RELEASED`): released (moving);
- bit 6 (:attr:`BodyFlags.SLERP`): the splice orientation offset of the last planar <-> Eq. 7
  splice is still turning out;
- bit 7 (:attr:`BodyFlags.SETTLING`): touched the ground, settling flat (LANDED once at rest);
- bits 8-10 (from :data:`REGIME_SHIFT`): the main regime k, 1..6;
- bit 11 (:attr:`BodyFlags.TRANSIENT`): in its release transient, relaxing by drag from its
  release velocity before the Markov synthesis takes over (lightfall.kernels.transient);
- bit 12 (:attr:`BodyFlags.DEFERRED`): between the two launches of a split step only
  (lightfall.simulation.types.LaunchOptions.split): the body's step is the second launch's;
- bit 13 (:attr:`BodyFlags.AHEAD`): within a step of the split "ahead" only: the step's splices
  are committed to the records, the rest of the step waits in State.pending
  (lightfall.kernels.motion.splice_ahead).
"""

from enum import IntEnum, IntFlag

import numpy as np
import warp as wp

from lightfall.errors import LightfallError


class Motion(IntEnum):
    """The primitive motions L1..L6 (paper Sect. 5.1), in the order of the Markov chain (a body's
    sequence of motions never decreases)."""

    SD = 1  #: steady descent (rose path, no swing)
    PT = 2  #: periodic tumbling (planar)
    TC = 3  #: transitional chaotic (planar: tumbles and glides at random scales)
    PF = 4  #: periodic fluttering (planar)
    TH = 5  #: transitional helical (rose path of k petals)
    PS = 6  #: periodic spiral (rose path: a circle)

    @property
    def long_name(self) -> str:
        """The paper's name of the motion ("periodic fluttering")."""
        return _LONG_NAMES[self]

    @classmethod
    def parse(cls, value, name: str = "regime") -> "Motion":
        """A motion from its code (``"PF"``), its index (4 or ``"L4"``) or its long name; else
        :class:`~lightfall.errors.LightfallError` naming ``name``, the value and what is allowed."""
        if isinstance(value, Motion):
            return value
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            if 1 <= int(value) <= len(cls):
                return cls(int(value))
        elif isinstance(value, str):
            key = value.strip().upper().replace("-", " ").replace("_", " ")
            if key in cls.__members__:
                return cls[key]
            if key.startswith("L") and key[1:].isdigit() and 1 <= int(key[1:]) <= len(cls):
                return cls(int(key[1:]))
            for m, long_name in _LONG_NAMES.items():
                if key == long_name.upper():
                    return m
        allowed = ", ".join(f"{m.name} (L{m.value})" for m in cls)
        raise LightfallError(f"{name}: {value!r} is not a regime; allowed: {allowed}")


_LONG_NAMES = {
    Motion.SD: "steady descent",
    Motion.PT: "periodic tumbling",
    Motion.TC: "transitional chaotic",
    Motion.PF: "periodic fluttering",
    Motion.TH: "transitional helical",
    Motion.PS: "periodic spiral",
}


#: Number of primitive motions: the size of every per-motion table (the Markov chains are
#: MOTION_COUNT^3, the initial distributions MOTION_COUNT^2, the deviations MOTION_COUNT + 1
#: indexed by the motion's value).
MOTION_COUNT = wp.constant(len(Motion))
#: The motions that play trajectory-database segments in a vertical plane; the others follow
#: Eq. 7's rose (the kernels' copy: lightfall.kernels.motion.is_planar, tested equal).
PLANAR_MOTIONS = (Motion.PT, Motion.TC, Motion.PF)
#: The motions whose path is Eq. 7's rose at the helical rate (Omega times helical_rate; the
#: kernels' copy: lightfall.kernels.motion.is_helical).
HELICAL_MOTIONS = (Motion.TH, Motion.PS)


class BodyFlags(IntFlag):
    """Bits of ``State.flags``."""

    STATE_MASK = 7
    SIDE = 8
    LANDED = 16
    RELEASED = 32
    SLERP = 64
    SETTLING = 128
    TRANSIENT = 2048  # above the regime's bits 8-10
    DEFERRED = 4096  # within a split step only: the second launch's (never seen outside a step)
    AHEAD = 8192  # within a step only: its splices committed ahead (never seen outside a step)


#: Shift of the main regime k (bits 8-10) in ``State.flags``.
REGIME_SHIFT_BITS = 8

assert len(Motion) <= BodyFlags.STATE_MASK, "a Motion must fit the state's bits (and the regime's)"


class SegmentKind(IntEnum):
    """Kind of a trajectory-database segment (``Database.segment_kind``)."""

    FLUTTER = 0
    TUMBLE = 1


# the kernels' copies (wp.constant takes plain ints)
MOTION_SD = wp.constant(int(Motion.SD))
MOTION_PT = wp.constant(int(Motion.PT))
MOTION_TC = wp.constant(int(Motion.TC))
MOTION_PF = wp.constant(int(Motion.PF))
MOTION_TH = wp.constant(int(Motion.TH))
MOTION_PS = wp.constant(int(Motion.PS))
FLAG_STATE_MASK = wp.constant(int(BodyFlags.STATE_MASK))
FLAG_SIDE = wp.constant(int(BodyFlags.SIDE))
FLAG_LANDED = wp.constant(int(BodyFlags.LANDED))
FLAG_RELEASED = wp.constant(int(BodyFlags.RELEASED))
FLAG_SLERP = wp.constant(int(BodyFlags.SLERP))
FLAG_SETTLING = wp.constant(int(BodyFlags.SETTLING))
FLAG_TRANSIENT = wp.constant(int(BodyFlags.TRANSIENT))
FLAG_DEFERRED = wp.constant(int(BodyFlags.DEFERRED))
FLAG_AHEAD = wp.constant(int(BodyFlags.AHEAD))
REGIME_SHIFT = wp.constant(REGIME_SHIFT_BITS)
KIND_FLUTTER = wp.constant(int(SegmentKind.FLUTTER))
KIND_TUMBLE = wp.constant(int(SegmentKind.TUMBLE))
