"""The bit layout of ``State.flags`` and the segment kinds, shared by the host
(:mod:`lightfall.types`, :mod:`lightfall.simulator`), the kernels and the NumPy reference
(:mod:`lightfall.reference`): one definition, as Python enums, and the ``wp.constant`` copies
derived from them that the kernels read.

``State.flags`` (int32 per body):

- bits 0-2 (:attr:`BodyFlags.STATE_MASK`): the Markov state, primitive motion 1..6
  (SD, PT, TC, PF, TH, PS);
- bit 3 (:attr:`BodyFlags.SIDE`): glide side +1 when set, -1 when clear; the spin direction of
  Eq. 7 motions;
- bit 4 (:attr:`BodyFlags.LANDED`): on the ground, at rest;
- bit 5 (:attr:`BodyFlags.RELEASED`): released (moving);
- bit 6 (:attr:`BodyFlags.SLERP`): the splice orientation offset of the last planar <-> Eq. 7
  splice is still turning out;
- bit 7 (:attr:`BodyFlags.SETTLING`): touched the ground, settling flat (LANDED once at rest);
- bits 8-10 (from :data:`REGIME_SHIFT`): the main regime k, 1..6.
"""

from enum import IntEnum, IntFlag

import warp as wp


class BodyFlags(IntFlag):
    """Bits of ``State.flags``."""

    STATE_MASK = 7
    SIDE = 8
    LANDED = 16
    RELEASED = 32
    SLERP = 64
    SETTLING = 128


#: Shift of the main regime k (bits 8-10) in ``State.flags``.
REGIME_SHIFT_BITS = 8


class SegmentKind(IntEnum):
    """Kind of a trajectory-database segment (``Database.segment_kind``)."""

    FLUTTER = 0
    TUMBLE = 1


# the kernels' copies (wp.constant takes plain ints)
FLAG_STATE_MASK = wp.constant(int(BodyFlags.STATE_MASK))
FLAG_SIDE = wp.constant(int(BodyFlags.SIDE))
FLAG_LANDED = wp.constant(int(BodyFlags.LANDED))
FLAG_RELEASED = wp.constant(int(BodyFlags.RELEASED))
FLAG_SLERP = wp.constant(int(BodyFlags.SLERP))
FLAG_SETTLING = wp.constant(int(BodyFlags.SETTLING))
REGIME_SHIFT = wp.constant(REGIME_SHIFT_BITS)
KIND_FLUTTER = wp.constant(int(SegmentKind.FLUTTER))
KIND_TUMBLE = wp.constant(int(SegmentKind.TUMBLE))
