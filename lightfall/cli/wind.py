"""``lightfall wind``: synthesise the wind field of Sect. 6.1 and report it, or draw it like the
paper's Fig. 12 (the speed relative to the mean wind in four classes, at two heights)."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import warp as wp

from lightfall.analysis.plotting import pyplot, save_figure
from lightfall.cli import finite_float, positive_float
from lightfall.shot.wind import BETA, Wind, WindSettings, height_scale, radial_power_spectrum

#: Fig. 12's colour classes of |V| / U: black <= 1/2 < blue <= 1 < pink <= 2 < red.
CLASS_EDGES = (0.5, 1.0, 2.0)
CLASS_COLOURS = ("black", "#3b6fd6", "#f29ad8", "#d7191c")
CLASS_LABELS = ("V <= U/2", "U/2 < V <= U", "U < V <= 2U", "V > 2U")


def _non_negative(text: str) -> float:

    x = finite_float(text)
    if x < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return x


def register(sub) -> None:
    p = sub.add_parser(
        "wind",
        help="synthesise the fBm wind field and report or draw it (Fig. 12)",
        description="Build the wind of Sect. 6.1: the log law (Eq. 14) from a mean speed at a height, "
        "fBm fluctuations by spectral synthesis (Eqs. 16-17) scaled to sigma_u = 2.5 u*, on a periodic "
        "grid advected with the mean wind; print its numbers, and with --plot draw the speed relative "
        "to the mean at two heights (Eq. 18) in the four classes of the paper's Fig. 12.",
    )
    p.add_argument("--speed", type=_non_negative, default=3.0, help="mean wind speed at --height (m/s), default 3")
    p.add_argument("--height", type=positive_float, default=2.0,
                   help="reference (release) height the speed is given at and the grid holds (m), default 2")
    p.add_argument("--direction", type=finite_float, default=0.0,
                   help="direction the wind blows towards, degrees counter-clockwise from +x (default 0)")
    p.add_argument("--z0", type=positive_float, default=0.3, help="roughness length z0 (m), default 0.3")
    p.add_argument("--cells", type=int, default=128, help="grid nodes per side (periodic), default 128")
    p.add_argument("--cell-size", type=positive_float, default=0.5, help="node spacing (m), default 0.5")
    p.add_argument("--period", type=positive_float, default=None,
                   help="evolution period T (s), default 6 pi T_L (T_L = 0.5 h0 / sigma_w, the gusts' Lagrangian time)")
    p.add_argument("--seed", type=int, default=0, help="random seed, default 0")
    p.add_argument("--time", type=finite_float, default=0.0, help="time of the frame shown (s), default 0")
    p.add_argument("--plot", metavar="FILE.png", help="draw the field like Fig. 12")
    p.add_argument("--plot-heights", type=positive_float, nargs=2, metavar=("H1", "H2"),
                   help="the two heights drawn (m); default the reference height and a lower one "
                   "(half of it, or halfway down to z0 when half is at or below z0)")
    p.add_argument("--device", help="Warp device (default: Warp's preferred device)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def plot_wind(path, wind, heights, time_s: float):
    """Fig. 12: |V(h)| / U(h0) in four classes over the grid at each of ``heights`` (m)."""
    from matplotlib.colors import BoundaryNorm, ListedColormap
    from matplotlib.patches import Patch


    plt = pyplot()
    g = wind.numpy().astype(np.float64)
    nx, ny = wind.shape
    ox, oy = float(wind.origin[0]), float(wind.origin[1])
    extent = (ox - 0.5 * wind.cell_size, ox + (nx - 0.5) * wind.cell_size,
              oy - 0.5 * wind.cell_size, oy + (ny - 0.5) * wind.cell_size)
    U = wind.mean_speed
    cmap = ListedColormap(CLASS_COLOURS)
    norm = BoundaryNorm((0.0, *CLASS_EDGES, np.inf), cmap.N)
    fig, axes = plt.subplots(1, len(heights), figsize=(5.2 * len(heights), 5.4), squeeze=False)
    step = max(1, nx // 16)
    for ax, h in zip(axes[0], heights):
        s = height_scale(h, wind.reference_height, wind.z0)
        speed = s * np.linalg.norm(g, axis=-1)
        ratio = speed / U if U > 0 else np.zeros_like(speed)
        ax.imshow(ratio.T, origin="lower", extent=extent, cmap=cmap, norm=norm, interpolation="nearest")
        xs = ox + np.arange(0, nx, step) * wind.cell_size
        ys = oy + np.arange(0, ny, step) * wind.cell_size
        sub = s * g[::step, ::step]
        ax.quiver(xs[:, None].repeat(len(ys), 1), ys[None, :].repeat(len(xs), 0), sub[..., 0], sub[..., 1],
                  color="white", alpha=0.7, width=0.003)
        ax.set_title(f"HEIGHT = {h:.3g} m   (mean {s * U:.3g} m/s)", fontsize=10)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    fig.legend(handles=[Patch(color=c, label=lab) for c, lab in zip(CLASS_COLOURS, CLASS_LABELS)],
               loc="lower center", ncol=4, fontsize=9, frameon=False)
    fig.suptitle(f"Wind field, U = {U:.3g} m/s at h0 = {wind.reference_height:.3g} m, "
                 f"direction {wind.settings.direction:.3g} deg, t = {time_s:.3g} s "
                 f"(Xie & Miyata 2013, Fig. 12)", fontsize=10)
    fig.tight_layout(rect=(0, 0.06, 1, 0.95))
    try:
        return save_figure(fig, path)
    finally:
        plt.close(fig)


def run(args) -> int:


    settings = WindSettings(speed=args.speed, reference_height=args.height, direction=args.direction, z0=args.z0,
                            cells=args.cells, cell_size=args.cell_size, evolution_period=args.period, seed=args.seed)
    wp.config.quiet = True  # older Warp
    if hasattr(wp, "LOG_WARNING"):
        wp.config.log_level = wp.LOG_WARNING  # Warp >= 1.1x: no greeting, no module-load lines
    wp.init()
    device = wp.get_device(args.device) if args.device else wp.get_preferred_device()
    wind = Wind(settings, device)
    wind.update(args.time)
    fl = wind.fluctuation()
    sig = fl.std(axis=(0, 1))
    slope = float("nan")
    if wind.mean_speed > 0:
        f, P = radial_power_spectrum(fl[..., 0], wind.cell_size)
        slope = float(np.polyfit(np.log(f), np.log(P), 1)[0])
    mean = wind.numpy().astype(np.float64).mean(axis=(0, 1))
    heights = args.plot_heights
    if heights is None:
        h0 = wind.reference_height
        heights = (h0, h0 / 2 if h0 / 2 > wind.z0 else 0.5 * (h0 + wind.z0))
    if args.plot:
        plot_wind(args.plot, wind, heights, args.time)
    us = wind.friction_velocity
    if args.json:
        print(json.dumps({
            "friction_velocity": us, "mean_speed": wind.mean_speed, "reference_height": wind.reference_height,
            "z0": wind.z0, "amplitudes": list(wind.amplitudes), "sigma_target": list(wind.sigmas),
            "sigma": [float(x) for x in sig], "mean_velocity": [float(x) for x in mean],
            "spectrum_slope": slope if math.isfinite(slope) else None, "spectrum_slope_expected": -(BETA + 1), "cells": list(wind.shape),
            "cell_size": wind.cell_size, "time": args.time, "device": str(device),
        }))
        return 0
    nx, ny = wind.shape
    print(f"grid      {nx} x {ny} nodes of {wind.cell_size:.4g} m (periodic, {nx * wind.cell_size:.4g} x "
          f"{ny * wind.cell_size:.4g} m), on {device}")
    print(f"u*        {us:.4g} m/s   (Eq. 14: kappa U / ln(h / z0), z0 = {wind.z0:.4g} m)")
    print(f"U(h0)     {wind.mean_speed:.4g} m/s at h0 = {wind.reference_height:.4g} m, towards "
          f"{settings.direction:.4g} deg from +x")
    print("A_u,v,w   " + ", ".join(f"{a:.4g}" for a in wind.amplitudes) + "   (Eq. 16, shape only)")
    print("sigma     " + ", ".join(f"{s:.4g}" for s in sig) + " m/s (u along, v across, w up); target "
          + ", ".join(f"{s:.4g}" for s in wind.sigmas) + " (2.5 u*, x 0.88, x 0.55)")
    print(f"mean      ({mean[0]:.4g}, {mean[1]:.4g}, {mean[2]:.3g}) m/s at t = {args.time:.4g} s")
    if math.isfinite(slope):
        print(f"spectrum  slope {slope:.3f} of the radial power spectrum of u' (rings 1..N/2) "
              f"(Eq. 17 with n = 2: {-(BETA + 1):.3f})")
    if args.plot:
        print(f"plot      {args.plot} (heights {heights[0]:.3g} m and {heights[1]:.3g} m)")
    return 0
