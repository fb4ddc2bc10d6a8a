"""``lightfall db``: build and inspect the precomputed trajectory database (Sect. 4.2, Figs. 5-6)."""

from __future__ import annotations

import json
import math
import sys
import time

import numpy as np
import warp as wp

from lightfall.analysis.plotting import pyplot, save_figure
from lightfall.errors import LightfallError
from lightfall.physics.database import KIND_FLUTTER, KIND_TUMBLE, SIDE_RIGHT, DatabaseParams, cache_path, load_database


def register(sub) -> None:
    p = sub.add_parser(
        "db",
        help="build or inspect the precomputed trajectory database",
        description="The trajectory database of paper Sect. 4.2: Eq. 6 flutter glides with Eq. 4 / APW "
        "orientations and tumbling half-turns, k-means classes, cached under $LIGHTFALL_CACHE "
        "(default ~/.cache/lightfall).",
    )
    dsub = p.add_subparsers(dest="db_command", metavar="ACTION", parser_class=type(p))
    common = dict(cache_dir=dict(metavar="DIR", help="cache folder (default $LIGHTFALL_CACHE or ~/.cache/lightfall)"),
                  device=dict(default="cpu", help="Warp device of the ODE runs (default cpu)"))

    b = dsub.add_parser("build", help="build the database and write it to the cache",
                        description="Build the default trajectory database (RK4 of Eq. 4 and APW in a Warp "
                        "kernel, Eq. 6 sweep, k-means) and cache it. Rebuilding gives the same bytes.")
    b.add_argument("--cache-dir", **common["cache_dir"])
    b.add_argument("--device", **common["device"])
    b.add_argument("--force", action="store_true", help="rebuild even if the cache holds it")
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    b.set_defaults(func=run_build)

    i = dsub.add_parser("info", help="counts per kind and class, ranges and hash (builds it if missing)",
                        description="Describe the cached trajectory database; --plot draws its segments "
                        "coloured by class (like the paper's Fig. 5) and the orientation along a few "
                        "spliced glides (like Fig. 6).")
    i.add_argument("--cache-dir", **common["cache_dir"])
    i.add_argument("--device", **common["device"])
    i.add_argument("--json", action="store_true", help="print one JSON object")
    i.add_argument("--plot", metavar="FILE.png", help="draw the segments and orientations")
    i.set_defaults(func=run_info)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _quiet_warp():
    wp.config.quiet = True
    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)


def _load(args, force=False, progress=True):
    """The default database from the cache (built and cached if missing); whether it was cached."""

    params = DatabaseParams()
    path = cache_path(params, args.cache_dir)
    before = path.stat().st_mtime_ns if path.exists() and not force else None
    if before is None:
        _quiet_warp()
    t0 = time.perf_counter()
    try:
        db = load_database(params, cache_dir=args.cache_dir, device=args.device, progress=progress, rebuild=force)
    except LightfallError as e:
        raise LightfallError(f"--{e}" if str(e).startswith("device:") else str(e)) from None
    cached = before is not None and path.stat().st_mtime_ns == before
    return db, path, cached, time.perf_counter() - t0


def run_build(args) -> int:
    db, path, cached, seconds = _load(args, force=args.force, progress=not args.no_progress)
    what = "cached" if cached else f"built in {seconds:.2f} s"
    print(f"trajectory database v{db.version}: {db.num_segments} segments, {db.num_classes} classes, "
          f"{db.num_samples} samples ({what})")
    print(f"hash      {db.content_hash}")
    print(f"file      {path}")
    return 0


def run_info(args) -> int:
    db, path, cached, seconds = _load(args, progress=sys.stderr.isatty())
    s = db.summary()
    s["file"] = str(path)
    if args.plot:
        plot_database(db, args.plot)
    if args.json:
        if args.plot:
            s["plot"] = args.plot
        print(json.dumps(s))
        return 0
    print(f"trajectory database v{s['version']} ({'cached' if cached else f'built in {seconds:.2f} s'})")
    print(f"file      {path}")
    print(f"hash      {s['content_hash']}")
    print(f"params    {s['params_key'][:20]} (sha256 of the build parameters)")
    print(f"size      {s['segments']} segments x {s['samples_per_segment']} samples = {s['samples']} samples, "
          f"{s['classes']} classes")
    print("units     lengths in L = U/Omega, time tau = Omega t (rad); a glide or half-turn lasts pi")
    for kind, d in s["kinds"].items():
        src = ", ".join(f"{k} {v}" for k, v in d["by_source"].items())
        print(f"{kind:<9} {d['segments']} segments (right {d['by_side']['right']}, left {d['by_side']['left']}; "
              f"{src}), {d['classes']} classes")
        print(f"          delta s {d['delta_s'][0]:+.3f} .. {d['delta_s'][1]:+.3f}   delta z {d['delta_z'][0]:.3f} .. "
              f"{d['delta_z'][1]:.3f}   duration {d['duration'][0]:.4f} .. {d['duration'][1]:.4f}   "
              f"descent rate {d['descent_rate'][0]:.4f} .. {d['descent_rate'][1]:.4f}")
        if "theta_amplitude_deg" in d:
            a = d["theta_amplitude_deg"]
            print(f"          tilt amplitude {a[0]:.1f} .. {a[1]:.1f} deg")
        else:
            a = d["theta_turn_deg"]
            print(f"          turn per segment {a[0]:.1f} .. {a[1]:.1f} deg")
    print("classes   id  kind     side   members  centroid (ds, dz)     delta s range")
    for c in s["classes_detail"]:
        print(f"          {c['class']:>2}  {c['kind']:<8} {c['side']:<6} {c['members']:>7}  "
              f"({c['centroid'][0]:+7.3f}, {c['centroid'][1]:+.3f})   {c['delta_s'][0]:+.3f} .. {c['delta_s'][1]:+.3f}")
    if args.plot:
        print(f"plot      {args.plot}")
    return 0


def plot_database(db, path):
    """Four panels: flutter segments by class (Fig. 5), tumble segments by class, a few spliced
    glides with the plate drawn at its interpolated tilt (Fig. 6), and theta(tau) of a few segments."""

    plt = pyplot()
    n = db.samples_per_segment
    pos = db.sample_pos.reshape(-1, n, 2)
    th = db.sample_theta.reshape(-1, n)
    cmap = plt.get_cmap("tab20")
    fig, axes = plt.subplots(2, 2, figsize=(12, 9))

    for ax, kind, title in ((axes[0, 0], KIND_FLUTTER, "flutter glides (Eq. 6) by k-means class (cf. Fig. 5)"),
                            (axes[0, 1], KIND_TUMBLE, "tumble half-turns by k-means class")):
        for i in np.nonzero(db.segment_kind == kind)[0]:
            c = int(db.segment_class[i])
            ax.plot(pos[i, :, 0], pos[i, :, 1], color=cmap(c % 20), lw=0.7, alpha=0.6)
        for c in np.nonzero(db.class_kind == kind)[0]:
            cx, cz = db.class_centroid[c]
            ax.annotate("", xy=(cx, cz), xytext=(0, 0), arrowprops=dict(arrowstyle="->", color=cmap(int(c) % 20), lw=1.6))
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("s / L")
        ax.set_ylabel("z / L")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)

    # Fig. 6: a few glides spliced end to end, the plate drawn at every other sample
    ax = axes[1, 0]
    flutter = db.segment_kind == KIND_FLUTTER
    right = np.nonzero(flutter & (db.segment_side == SIDE_RIGHT))[0]
    if len(right):
        pick = right[np.argsort(np.abs(th[right]).max(axis=1))[len(right) // 2]]
        chain = [pick, int(db.segment_mirror[pick])] * 2
        origin = np.zeros(2)
        half = 0.35
        for k, i in enumerate(chain):
            p = pos[i] + origin
            ax.plot(p[:, 0], p[:, 1], color="tab:red", lw=1.2)
            for j in range(0, n, 2):
                # sample_theta > 0 lowers the +s edge (right-handed about n = z x s)
                d = half * np.array([math.cos(th[i, j]), -math.sin(th[i, j])])
                ax.plot([p[j, 0] - d[0], p[j, 0] + d[0]], [p[j, 1] - d[1], p[j, 1] + d[1]], color="k", lw=0.9)
            ax.annotate("", xy=p[-1], xytext=p[0], arrowprops=dict(arrowstyle="->", color="tab:blue", lw=1.0))
            origin = p[-1]
        ax.set_title(f"spliced glides of segment {pick} and its mirror, plate at interpolated tilt (cf. Fig. 6)",
                     fontsize=10)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("s / L")
        ax.set_ylabel("z / L")
        ax.grid(alpha=0.3)

    ax = axes[1, 1]
    tau = np.linspace(0.0, math.pi, n)
    if len(right):
        amps = np.abs(th[right]).max(axis=1)
        for q in np.linspace(0, len(right) - 1, 5).round().astype(int):
            i = right[np.argsort(amps)[q]]
            ax.plot(tau, np.degrees(th[i]), lw=1.2, label=f"flutter {i} (source {db.segment_source[i]})")
    tumble_right = np.nonzero((db.segment_kind == KIND_TUMBLE) & (db.segment_side == SIDE_RIGHT))[0]
    for i in tumble_right[:: max(1, len(tumble_right) // 3)][:3]:
        ax.plot(np.linspace(0.0, float(db.segment_duration[i]), n), np.degrees(th[i]), ls="--", lw=1.2,
                label=f"tumble {i} (source {db.segment_source[i]})")
    ax.set_xlabel("tau = Omega t (rad)")
    ax.set_ylabel("theta (deg)")
    ax.set_title("orientation along right glides (source 0 Eq. 4, 1 APW, 2 Eq. 4 tumble)", fontsize=10)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.suptitle(f"lightfall trajectory database v{db.version} ({db.num_segments} segments, {db.num_classes} classes, "
                 f"hash {db.content_hash[:12]})", fontsize=11)
    fig.tight_layout()
    try:
        return save_figure(fig, path)
    finally:
        plt.close(fig)

