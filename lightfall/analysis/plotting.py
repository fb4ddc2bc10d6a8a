"""Pictures for people: the phase diagram with a body marked (matplotlib, optional extra)."""

from __future__ import annotations

import math
import os
from pathlib import Path

from lightfall.errors import LightfallError
from lightfall.physics.phase import PHASE_DIAGRAM
from lightfall.physics.primitives import MOTIONS

#: Each regime's region colour in the phase diagram, from the motion table.
REGIME_COLOURS = {m.name: row.region_colour for m, row in MOTIONS.items()}


def pyplot():
    """matplotlib.pyplot on the Agg backend, or a clear error if the plot extra is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise LightfallError("--plot: matplotlib is not installed; install lightfall[plot]") from None
    return plt


def save_figure(fig, path: str | Path) -> Path:
    """Save a figure atomically (temporary file beside it, then rename)."""
    out = Path(path)
    if out.parent and not out.parent.exists():
        raise LightfallError(f"--plot: folder {str(out.parent)!r} does not exist")
    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}{out.suffix}")
    try:
        fig.savefig(tmp, dpi=110)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return out


def plot_phase_diagram(path: str | Path, classification=None, label: str | None = None, diagram=None) -> Path:
    """Draw the Re-I* phase diagram with labelled regions; mark ``classification`` if given."""


    diagram = diagram or PHASE_DIAGRAM
    plt = pyplot()
    from matplotlib.patches import Polygon

    xlim, ylim = (0.5, 6.0), (-4.0, 1.0)
    fig, ax = plt.subplots(figsize=(7.5, 5.5))
    for regime, poly in diagram.regions.items():
        ax.add_patch(Polygon(poly, closed=True, facecolor=REGIME_COLOURS[regime.name], edgecolor="k", lw=0.8, alpha=0.85))
        # label at the centre of the visible part of the region
        xs = poly[:, 0].clip(*xlim)
        ys = poly[:, 1].clip(*ylim)
        cx, cy = (xs.min() + xs.max()) / 2, (ys.min() + ys.max()) / 2
        if regime.name == "PT":
            cy = ylim[1] - 0.35  # clear of a body marked in the region
        if regime.name == "PF":
            cx, cy = (diagram.boundaries.log_re_steady + diagram.boundaries.log_re_3d) / 2, (ylim[0] + diagram.boundaries.log_i_chaos) / 2
        ax.text(cx, cy, f"L{int(regime)} {regime.name}\n{regime.long_name}", ha="center", va="center", fontsize=8,
                color="white" if regime.name == "PS" else "black")
    if classification is not None and classification.re and classification.i_star_disk:
        x, y = math.log10(classification.re), math.log10(classification.i_star_disk)
        ax.plot([x], [y], marker="*", ms=18, mec="k", mfc="gold", zorder=5)
        text = label or f"Re={classification.re:.3g}, I*={classification.i_star_disk:.3g}\n-> {classification.regime.name}"
        ax.annotate(text, (x, y), xytext=(12, 12), textcoords="offset points", fontsize=9,
                    bbox=dict(boxstyle="round", fc="white", alpha=0.9), zorder=6)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_xlabel("log10 Re")
    ax.set_ylabel("log10 I* (disk convention)")
    ax.set_title("lightfall phase diagram (after Xie & Miyata 2013, Fig. 3)")
    fig.tight_layout()
    try:
        return save_figure(fig, path)
    finally:
        plt.close(fig)
