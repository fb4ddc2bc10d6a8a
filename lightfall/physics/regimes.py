"""Intermittent regimes near the flutter-tumble boundary (docs/design.md §19), the host's side.

Experiments show no sharp line between fluttering and tumbling: periodic motion turns chaotic
through intermittency (Field et al. 1997), and paper and leaves near the boundary flutter for a
while, tumble for a while and switch. A body's place relative to the boundary, in decades of its
disk-convention I* (docs/design.md §2-3), gives the share of its fall it spends tumbling,

    p_T = 1 / (1 + exp(-(log10 I* - y_c) / w)),

y_c the diagram's tumbling line (a body on it tumbles half the time) and w the width of the
mixed band; a body with p_T between ``min_share`` and 1 - ``min_share`` (and Re above the
steady line, outside the helical and spiral regions) is *intermittent*: its main regime is TC,
and its fall is a sequence of flutter (PF) and tumble (PT) episodes, geometric in segments, of
means m_F = m0 / (2 p_T) and m_T = m0 / (2 (1 - p_T)) (so that the tumbling share is p_T and a
body at p_T = 0.5 switches every m0 segments), half the switches passing through one chaotic
TC segment (lightfall.kernels.regime). The kernels receive (1 / m_F, 1 / m_T), the per-segment
probabilities that an episode ends.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lightfall.errors import LightfallError
from lightfall.kernels.flags import Motion
from lightfall.physics.phase import PhaseBoundaries


@dataclass(frozen=True)
class IntermittencyParams:
    """The mixed band around the flutter-tumble boundary (docs/design.md §19)."""

    #: log10 I* (disk convention) at which a body tumbles half of its fall: the diagram's
    #: tumbling line (lightfall.physics.phase.PhaseBoundaries.log_i_tumble).
    log_i_center: float = PhaseBoundaries.log_i_tumble
    #: Logistic width w of the band (decades of I*): the tumbling share goes from 10 % to 90 %
    #: over +-2.2 w = +-0.33 decades, half of Field et al.'s (1997) chaotic band between
    #: periodic flutter and tumbling (10^-2 .. 4 10^-2, 0.6 decades) on either side of the line.
    width: float = 0.15
    #: Mean episode length m0 (segments, half periods) of a body that tumbles half of its fall:
    #: two flutter periods or one full tumble turn before it switches. A calibration: the
    #: experiments report intermittent switching, not its rate.
    mean_episode: float = 4.0
    #: Bodies that would tumble less than this share of their fall (or more than 1 - it) keep
    #: the phase diagram's regime.
    min_share: float = 0.05

    def __post_init__(self):
        for name, low, high in (("width", 1e-6, 10.0), ("mean_episode", 1.0, 1e6), ("min_share", 0.0, 0.5)):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and low <= value <= high):
                raise LightfallError(f"intermittency.{name}: {value!r} is not allowed; allowed: {low:g} .. {high:g}")


#: The default band.
INTERMITTENCY = IntermittencyParams()

#: The regimes of the diagram a body may come from to be intermittent: the planar band from
#: flutter to tumbling (steady descent and the 3D helix and spiral keep theirs).
PLANAR_BAND = (int(Motion.PF), int(Motion.TC), int(Motion.PT))


def tumble_share(log_i_star, params: IntermittencyParams = INTERMITTENCY) -> np.ndarray:
    """The share of its fall (0..1) a body of log10 I* (disk) ``log_i_star`` spends tumbling."""
    x = (np.asarray(log_i_star, dtype=np.float64) - params.log_i_center) / params.width
    return 0.5 * (1.0 + np.tanh(0.5 * x))  # the logistic, without overflow


def intermittent(log_i_star, regime, params: IntermittencyParams = INTERMITTENCY) -> tuple[np.ndarray, np.ndarray]:
    """The main regimes (int32, 1..6) and the episode end probabilities (N, 2) float64
    (p_F, p_T) per segment of bodies of log10 I* ``log_i_star`` (the classifier's value, with the
    body's own boundary jitter) and phase-diagram regimes ``regime``: intermittent bodies get TC
    and their (1 / m_F, 1 / m_T), the others keep their regime and (0, 0)."""
    regime = np.asarray(regime, dtype=np.int32).copy()
    p = tumble_share(log_i_star, params)
    mixed = np.isin(regime, PLANAR_BAND) & (p >= params.min_share) & (p <= 1.0 - params.min_share)
    episode = np.zeros((len(regime), 2))
    pm = p[mixed]
    m0 = params.mean_episode
    episode[mixed, 0] = np.minimum(1.0, 2.0 * pm / m0)  # 1 / m_F
    episode[mixed, 1] = np.minimum(1.0, 2.0 * (1.0 - pm) / m0)  # 1 / m_T
    regime[mixed] = int(Motion.TC)
    return regime, episode
