"""``lightfall stats OUT.usdc [--json]``: a QA report of a written animation, per emitter."""

from __future__ import annotations

import json

from lightfall.analysis import stats
from lightfall.analysis.reader import read_tracks
from lightfall.errors import LightfallError

#: Bodies measured per emitter unless --bodies says otherwise.
DEFAULT_BODIES = 20000


def register(sub) -> None:
    p = sub.add_parser("stats", help="measure the motion in a USD file written by lightfall run",
                       description="Per emitter (PointInstancer), from the USD file alone: descent speed, "
                       "lateral oscillation, rotation rate against 0.7 U/L, tilt, phase coherence of same-point "
                       "drops, landing time spread, landing turn, lowest outline point, heading changes and "
                       "cloud spread. The definitions are in the lightfall.analysis.stats module documentation.")
    p.add_argument("input", help="a .usdc/.usda/.usd file written by lightfall run")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--bodies", type=int, default=DEFAULT_BODIES, metavar="N",
                   help=f"measure at most N bodies an emitter, spread evenly over its instances (default "
                   f"{DEFAULT_BODIES}; 0 for all: memory grows with bodies x frames)")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.bodies < 0:
        raise LightfallError(f"--bodies: {args.bodies} is not allowed; allowed: an integer >= 1, or 0 for all")
    tracks, info = read_tracks(args.input, args.bodies or None)
    result = stats.file_metrics(tracks, ground=info.ground)
    head = {"file": info.path, "up_axis": info.up_axis, "meters_per_unit": info.meters_per_unit,
            "fps": info.time_codes_per_second, "frames": int(len(info.time_codes))}
    if args.json:
        print(json.dumps({**head, **stats.to_json(result)}, indent=2))
    else:
        print(stats.format_table(result, f"{info.path}: {head['frames']} frames at {info.time_codes_per_second:g} fps, "
                                 f"up axis {info.up_axis}, {info.meters_per_unit:g} m per unit"))
    return 0
