"""The look of the bundled scenes, measured from their USD output as a supervisor would see it
(``lightfall stats``): the table of ``docs/look.md``.

    python -m benchmarks.look [--device cpu] [--out DIR] [--filter REGEX]

Each case runs ``lightfall run`` on a bundled scene (single-body scenes scaled to 200 drops from
one point, the big ones scaled down), then ``lightfall stats --json`` on the file, and prints one
Markdown row per emitter with the metrics the goals are stated in (``GOALS``; definitions in
:mod:`lightfall.analysis.stats`). The JSON of every file goes to ``DIR/look-<scene>.json``.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: (label, scene file, extra ``lightfall run`` arguments).
CASES = [
    ("leaf_in_air x200", "leaf_in_air", ["--count-scale", "200"]),
    ("paper_in_air x200", "paper_in_air", ["--count-scale", "200"]),
    ("coin_in_water x200", "coin_in_water", ["--count-scale", "200"]),
    ("tree", "tree", []),
    ("confetti_burst x0.01", "confetti_burst", ["--count-scale", "0.01"]),
    ("autumn_forest x0.001 (wind)", "autumn_forest", ["--count-scale", "0.001"]),
    ("card_in_air", "card_in_air", []),
    ("disk_in_water", "disk_in_water", []),
    ("helical_leaves", "helical_leaves", []),
]

#: (metric key, the goal it is checked against).
GOALS = [
    ("descent_speed_mean", "within 15 % of U"),
    ("descent_speed_cv", ">= 3 % (same point)"),
    ("period_cv_bodies", ">= 10 %"),
    ("period_cv_cycles", "> 0"),
    ("landing_time_spread", ">= 3 %"),
    ("landing_scatter", "coin: ~0.11 m (experiments)"),
    ("rotation_ratio_median", "<= 1.5 (helices)"),
    ("sideways_ratio_p95", "<= 1 (still air)"),
    ("tilt_robust_std_mean", ">= 3 deg"),
    ("coherence_4p", "low"),
    ("landing_turn_p95", "<= 45 deg/frame"),
    ("lowest_outline", ">= -5 mm"),
    ("heading_turn_share", ">= 50 % (tumbling)"),
    ("spread_z_ratio", ">= 2 (burst)"),
]


def measure(label: str, scene: str, extra: list[str], device: str, out: Path, work: Path) -> list[tuple]:
    """Run one case; its rows (label, emitter, {metric: value})."""
    usd = work / f"{scene}.usdc"
    run = [sys.executable, "-m", "lightfall", "run", str(ROOT / "scenes" / f"{scene}.toml"), "-o", str(usd),
           "--device", device, "--no-progress", *extra]
    subprocess.run(run, check=True, capture_output=True, text=True)
    stats = subprocess.run([sys.executable, "-m", "lightfall", "stats", str(usd), "--json", "--bodies", "0"],
                           check=True, capture_output=True, text=True)
    result = json.loads(stats.stdout)
    (out / f"look-{scene}.json").write_text(json.dumps(result, indent=1))
    return [(label, name, {k: v["value"] for k, v in e["metrics"].items()}) for name, e in result["emitters"].items()]


def table(rows: list[tuple]) -> str:
    def fmt(v):
        return "-" if v is None else f"{v:.3g}"

    lines = ["| scene | emitter | " + " | ".join(k for k, _ in GOALS) + " |",
             "|---|---|" + "---:|" * len(GOALS),
             "| goal | | " + " | ".join(g for _, g in GOALS) + " |"]
    lines += [f"| {label} | {name} | " + " | ".join(fmt(m.get(k)) for k, _ in GOALS) + " |" for label, name, m in rows]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.look", description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"), help="folder for the JSON of each file")
    p.add_argument("--filter", default="", help="run only cases whose label matches this regex")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    with tempfile.TemporaryDirectory(prefix="lightfall-look-") as tmp:
        for label, scene, extra in CASES:
            if re.search(args.filter, label):
                rows += measure(label, scene, extra, args.device, out, Path(tmp))
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
