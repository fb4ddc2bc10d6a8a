"""``lightfall preview``: a picture of a scene or a written USD file, to see at a glance whether
bodies flutter, tumble or spiral: side and top views of a sample of paths coloured by primitive
motion, and a strip of frames showing the instances themselves (their tilt, side view).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lightfall.analysis.plotting import pyplot, save_figure
from lightfall.analysis.reader import read_tracks
from lightfall.analysis.stats import body_extent, quat_rotate
from lightfall.output.run import simulate
from lightfall.output.sinks import PathsSink
from lightfall.physics.primitives import MOTIONS
from lightfall.scene.population import sample_population

#: Each motion's colour and legend label, from the motion table (0: a landed or unknown motion).
MOTION_COLOURS = {int(m): row.colour for m, row in MOTIONS.items()}
LANDED_COLOUR = "#bcbd22"
MOTION_NAMES = {0: "landed / unknown", **{int(m): row.label for m, row in MOTIONS.items()}}


@dataclass
class Paths:
    """Sampled trajectories, z up, metres."""

    times: np.ndarray  # (F,) s
    position: np.ndarray  # (F, B, 3) m
    orientation: np.ndarray  # (F, B, 4) xyzw
    motion: np.ndarray  # (F, B) int, 0 = unknown
    visible: np.ndarray  # (F, B) bool
    size: np.ndarray  # (B, 2) (length, chord) m
    title: str


def scene_paths(scene, bodies: int = 48, device="cpu", frames: int | None = None) -> Paths:
    """Simulate ``bodies`` bodies of the scene spread over its ids (each follows exactly the
    path it has in the full run: draws depend only on seed and id): the pipeline of every run
    into a :class:`~lightfall.output.sinks.PathsSink`."""
    n = scene.total_count
    ids = scene.body_ids[np.unique(np.linspace(0, n - 1, min(bodies, n)).round().astype(np.int64))]
    pop = sample_population(scene, ids)
    sink = PathsSink(frames)
    simulate(scene, [sink], device=device, population=pop)
    frames = len(sink.position)
    return Paths(np.arange(frames) / scene.fps, np.array(sink.position), np.array(sink.orientation),
                 np.array(sink.motion), np.array(sink.visible), np.stack([pop.length, pop.chord], axis=1),
                 f"{scene.name}: {len(ids)} of {n} bodies")


def usd_paths(path: str | Path, bodies: int = 48) -> Paths:
    """Read a sample of instances' positions and orientations back from a lightfall USD file."""
    tracks, _ = read_tracks(path, max_bodies=bodies, who="preview")
    frames = max(len(t.times) for t in tracks)
    tracks = [t for t in tracks if len(t.times) == frames]  # the instancers sampled at every frame
    per = max(1, bodies // len(tracks))
    picks = [np.unique(np.linspace(0, t.count - 1, min(per, t.count)).round().astype(int)) for t in tracks]

    def cat(values):
        return np.concatenate([v[:, k] for v, k in zip(values, picks)], axis=1)

    position = cat([t.position for t in tracks])
    size = np.concatenate([body_extent(t)[k, :2] for t, k in zip(tracks, picks)])
    return Paths(tracks[0].times, position, cat([t.orientation for t in tracks]), np.zeros(position.shape[:2], dtype=int),
                 cat([t.visible for t in tracks]), size, f"{Path(path).name}: {position.shape[1]} instances")


def _outlines(paths: Paths, t: int, bodies, side_dir: np.ndarray, view: str, enlarge: float = 1.0):
    """The outlines of ``bodies`` at frame ``t`` (each an ellipse of its (length, chord) under its
    orientation, ``enlarge`` times its size), projected on the side view (along ``side_dir``, z)
    or the top view (x, y): (polygons, their motion colours)."""
    ring = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    unit = np.stack([np.cos(ring), np.sin(ring)], 1) * 0.5
    polys, colours = [], []
    for b in bodies:
        if not paths.visible[t, b]:
            continue
        local = np.column_stack([unit[:, 0] * paths.size[b, 0], unit[:, 1] * paths.size[b, 1], np.zeros(len(unit))])
        world = quat_rotate(np.broadcast_to(paths.orientation[t, b], (len(unit), 4)), local * enlarge)
        p = paths.position[t, b]
        if view == "side":
            h = p[0] * side_dir[0] + p[1] * side_dir[1]
            polys.append(np.column_stack([h + world[:, 0] * side_dir[0] + world[:, 1] * side_dir[1], p[2] + world[:, 2]]))
        else:
            polys.append(np.column_stack([p[0] + world[:, 0], p[1] + world[:, 1]]))
        colours.append(MOTION_COLOURS.get(int(paths.motion[t, b]), LANDED_COLOUR))
    return polys, colours


def draw(paths: Paths, output: str | Path, snapshots: int = 4, strobe: int = 2) -> Path:
    """Side view, top view, time spent per motion; ``strobe`` bodies drawn to scale at every
    frame (side and top view, as photographs of falling bodies are); a strip of frames of the
    instances."""
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.lines import Line2D


    plt = pyplot()
    P, M, Vis = paths.position, paths.motion, paths.visible
    F, B, _ = P.shape
    # the horizontal axis of the side view: the direction of largest horizontal spread
    xy = P[..., :2].reshape(-1, 2)[Vis.reshape(-1)] if Vis.any() else P[..., :2].reshape(-1, 2)
    d = np.linalg.svd(xy - xy.mean(axis=0), full_matrices=False)[2][0] if len(xy) > 2 else np.array([1.0, 0.0])
    side = P[..., 0] * d[0] + P[..., 1] * d[1]

    strobe = max(0, min(int(strobe), B))
    fig = plt.figure(figsize=(15, 13 if strobe else 9))
    gs = fig.add_gridspec(3, 3, height_ratios=[3, 3, 2]) if strobe else fig.add_gridspec(2, 3, height_ratios=[3, 2])
    ax_side, ax_top, ax_bar = fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[0, 1]), fig.add_subplot(gs[0, 2])
    for b in range(B):
        seg_side = np.stack([np.column_stack([side[:-1, b], P[:-1, b, 2]]), np.column_stack([side[1:, b], P[1:, b, 2]])], 1)
        seg_top = np.stack([P[:-1, b, :2], P[1:, b, :2]], 1)
        keep = Vis[1:, b]
        colours = [MOTION_COLOURS.get(int(m), LANDED_COLOUR) for m in M[1:, b][keep]]
        ax_side.add_collection(LineCollection(seg_side[keep], colors=colours, linewidths=1.0))
        ax_top.add_collection(LineCollection(seg_top[keep], colors=colours, linewidths=1.0))
    for ax, xs, ys, title, xl, yl in ((ax_side, side, P[..., 2], "side view", "horizontal (m)", "height z (m)"),
                                      (ax_top, P[..., 0], P[..., 1], "top view", "x (m)", "y (m)")):
        ax.autoscale_view()
        ax.set_title(title)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.set_aspect("equal", adjustable="datalim")
    handles = [Line2D([], [], color=c, lw=2, label=MOTION_NAMES[k]) for k, c in MOTION_COLOURS.items()]
    handles.append(Line2D([], [], color=LANDED_COLOUR, lw=2, label=MOTION_NAMES[0]))
    ax_side.legend(handles=handles, fontsize=7, loc="lower left")
    counts = np.array([(M[Vis] == k).sum() for k in MOTIONS], dtype=float)
    if counts.sum() > 0:
        ax_bar.barh([MOTION_NAMES[k] for k in MOTIONS], counts / counts.sum(),
                    color=[MOTION_COLOURS[k] for k in MOTIONS])
        ax_bar.set_xlabel("fraction of airborne time")
    else:
        ax_bar.text(0.5, 0.5, "primitive motions are not stored in USD;\npreview the scene file to see them",
                    ha="center", va="center", transform=ax_bar.transAxes)
    ax_bar.set_title("time in each primitive motion")

    if strobe:
        # the bodies airborne longest, drawn to scale at every frame: what tumbling, fluttering
        # and spiralling look like, frame by frame
        airborne = [(Vis[:, b] & (np.abs(np.diff(P[:, b, 2], prepend=P[0, b, 2])) > 0)).sum() for b in range(B)]
        chosen = np.argsort(airborne, kind="stable")[::-1][:strobe]
        ax_ss, ax_st = fig.add_subplot(gs[1, 0:2]), fig.add_subplot(gs[1, 2])
        for ax, view in ((ax_ss, "side"), (ax_st, "top")):
            polys, colours = [], []
            for t in range(F):
                pt, ct = _outlines(paths, t, chosen, d, view)
                polys += pt
                colours += ct
            ax.add_collection(PolyCollection(polys, facecolors=colours, edgecolors="k", linewidths=0.2, alpha=0.8))
            ax.set_aspect("equal", adjustable="datalim")
            ax.autoscale_view()
            ax.tick_params(labelsize=7)
        ax_ss.set_title(f"{strobe} {'body' if strobe == 1 else 'bodies'} to scale at every frame ({1.0 / max(np.median(np.diff(paths.times)), 1e-9):.0f} fps), side view",
                        fontsize=9)
        ax_ss.set_xlabel("horizontal (m)")
        ax_ss.set_ylabel("height z (m)")
        ax_st.set_title("the same, top view", fontsize=9)
        ax_st.set_xlabel("x (m)")
        ax_st.set_ylabel("y (m)")

    # a strip of frames: each instance drawn as its outline under its orientation, side view,
    # enlarged so that a body is a few percent of the fall height
    t_idx = np.unique(np.linspace(0, F - 1, snapshots + 2).round().astype(int))[1:-1] if F > 2 else np.arange(F)
    height = max(float(np.ptp(P[..., 2])), 1e-3)
    enlarge = max(1.0, 0.05 * height / max(float(paths.size.max()), 1e-9))
    for j, t in enumerate(t_idx):
        ax = fig.add_subplot(gs[-1, :].subgridspec(1, len(t_idx))[0, j])
        for b in range(B):
            ax.plot(side[:, b], P[:, b, 2], color="0.85", lw=0.6, zorder=1)
        polys, colours = _outlines(paths, t, range(B), d, "side", enlarge)
        ax.add_collection(PolyCollection(polys, facecolors=colours, edgecolors="k", linewidths=0.3, zorder=2))
        ax.set_aspect("equal", adjustable="datalim")
        ax.autoscale_view()
        ax.set_title(f"t = {paths.times[t]:.2f} s", fontsize=9)
        ax.tick_params(labelsize=7)
    fig.text(0.5, 0.02, f"instances at a few frames, side view (shapes enlarged {enlarge:.0f}x)", ha="center")
    fig.suptitle(paths.title)
    fig.tight_layout()
    try:
        return save_figure(fig, output)
    finally:
        plt.close(fig)
