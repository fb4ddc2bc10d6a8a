"""Set-up of `lightfall run` (everything before the first frame: bodies sampled, simulator and
wind built, writer started) at a given number of bodies, split by phase.

Each timing is one :func:`lightfall.output.run.run_scene` of ``frames`` frames in this process (imports
and the kernel cache warm: a first untimed run builds it). The phases are timed by wrapping the
pipeline's own functions for the run, so the figures are those of the code users run; a nested
phase (``build_model.body_variety``) is part of its parent, a ``beside.`` one runs on a thread of
its own while the others run (``beside.wind_synthesis``, the wind's FFTs, beside the bodies and the
model; on fewer than lightfall.threads.BESIDE_MIN_CORES cores before them, its time then in
``other``), ``other`` is the set-up less the top-level phases (the memory check, outlines, sums of
small steps). The ``cpu`` figures are those of the top-level phases (``other`` has none)."""

from __future__ import annotations

import contextlib
import functools
import statistics
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: (module, attribute, phase name): top-level phases of the set-up (run_scene -> simulate ->
#: scene_simulator) and the nested ones reported inside them.
PHASES = (
    ("lightfall.output.run", "check_memory", "check_memory"),
    ("lightfall.output.run", "sample_population", "sample_population"),
    ("lightfall.output.sinks", "UsdSink.begin", "writer_begin"),
    ("lightfall.output.clips", "ClipWriters.__init__", "writer_begin.clip_writers"),
    ("lightfall.simulation.build", "scene_bodies", "scene_bodies"),
    ("lightfall.simulation.build", "load_database", "load_database"),
    ("lightfall.simulation.build", "build_model", "build_model"),
    ("lightfall.simulation.simulator", "body_variety", "build_model.body_variety"),
    ("lightfall.simulation.build", "scene_wind", "scene_wind"),
    ("lightfall.simulation.build", "scene_wind_synthesis", "beside.wind_synthesis"),
    ("lightfall.simulation.build", "scene_colliders", "scene_colliders"),
    ("lightfall.simulation.build", "scene_pile", "scene_pile"),
    ("lightfall.simulation.build", "Simulator", "simulator_init"),
    ("lightfall.output.sinks", "UsdSink.attach", "writer_attach"),
)


@contextlib.contextmanager
def phase_timers(totals: dict):
    """Wrap each phase of :data:`PHASES` so that its wall seconds add up in ``totals[name]`` and
    its process CPU seconds (all threads) in ``totals[name + ".cpu"]``."""
    import importlib

    undo = []
    try:
        for module, attr, name in PHASES:
            owner = importlib.import_module(module)
            *path, leaf = attr.split(".")
            for part in path:
                owner = getattr(owner, part)
            original = getattr(owner, leaf)

            def timed(*a, _f=original, _n=name, **k):
                t0, c0 = time.perf_counter(), time.process_time()
                try:
                    return _f(*a, **k)
                finally:
                    totals[_n] = totals.get(_n, 0.0) + time.perf_counter() - t0
                    totals[_n + ".cpu"] = totals.get(_n + ".cpu", 0.0) + time.process_time() - c0

            if not isinstance(original, type):
                timed = functools.wraps(original)(timed)
            setattr(owner, leaf, timed)
            undo.append((owner, leaf, original))
        yield totals
    finally:
        for owner, leaf, original in reversed(undo):
            setattr(owner, leaf, original)


def setup_once(scene, device, out: Path, writers: int = 1) -> dict:
    """One run of ``scene`` with ``writers`` writer processes: its set-up seconds (``setup_s``
    of the run's summary) and each phase's."""
    import shutil

    from lightfall.output.run import run_scene

    totals: dict = {}
    with phase_timers(totals):
        s = run_scene(scene, out, device=device, progress=False, writers=writers)
    out.unlink(missing_ok=True)
    if s.get("clip_folder"):
        shutil.rmtree(s["clip_folder"], ignore_errors=True)
    top = [name for _, _, name in PHASES if "." not in name]
    totals["other"] = s["setup_s"] - sum(totals.get(name, 0.0) for name in top)
    totals["phases.cpu"] = sum(totals.get(name + ".cpu", 0.0) for name in top)
    return {"setup_s": s["setup_s"], "bodies": s["bodies"], **totals}


def cap_threads(k: int, most: int | None = None) -> None:
    """The set-up as on a host of ``k`` cores (lightfall.threads.available_cores: whether the
    wind runs beside the model, and the threads of each pool of blocks) with at most ``most``
    threads a pool (lightfall.threads.SETUP_THREADS; None: as it is)."""
    import lightfall.threads

    lightfall.threads.available_cores = lambda: k
    if most is not None:
        lightfall.threads.SETUP_THREADS = most


def run(device="cpu", scene: str = "autumn_forest", n_values=(100_000, 1_000_000), frames: int = 2,
        repeat: int = 3, writers: int = 1) -> list[dict]:
    """Set-up seconds of ``scene`` scaled to each body count of ``n_values`` (median of
    ``repeat`` runs), and the median seconds of each phase (``setup.<n>.<phase>``); with
    ``writers`` > 1 writer processes (value clips) ``setup_w<writers>.<n>...``."""
    from lightfall.scene.schema import load_scene, scaled

    base = load_scene(ROOT / "scenes" / f"{scene}.toml", {"scene.frames": frames})
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "setup.usdc"
        setup_once(scaled(base, 1000 / base.total_count), device, out, writers)  # kernels built, caches warm
        prefix = "setup" if writers == 1 else f"setup_w{writers}"
        for n in n_values:
            sc = scaled(base, n / base.total_count)
            runs = [setup_once(sc, device, out, writers) for _ in range(repeat)]
            bodies = runs[0]["bodies"]
            names = ["setup_s"] + [k for k in runs[0] if k not in ("setup_s", "bodies") and not k.endswith(".cpu")]
            for name in names:
                v = [r.get(name, 0.0) for r in runs]
                cpu = [r.get("phases.cpu" if name == "setup_s" else name + ".cpu", 0.0) for r in runs]
                full = name == "setup_s"
                rows.append({"name": f"{prefix}.{n}" if full else f"{prefix}.{n}.{name}", "metric": "s",
                             "value": statistics.median(v), "min": min(v), "median": statistics.median(v),
                             "max": max(v), "cpu_s": statistics.median(cpu), "bodies": bodies, "frames": frames,
                             **({"note": f"{scene}, {bodies} bodies, {frames} frames, {writers} writer(s); cpu_s: "
                                         "process CPU seconds of the phases (all threads)"} if full else {})})
    return rows


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--n", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--writers", type=int, default=1)
    ap.add_argument("--cores", type=int, default=None,
                    help="the set-up as on a host of this many cores (lightfall.threads.available_cores)")
    ap.add_argument("--most-threads", type=int, default=None,
                    help="at most this many threads a pool of the set-up's blocks (lightfall.threads.SETUP_THREADS)")
    args = ap.parse_args()
    if args.cores is not None or args.most_threads is not None:
        from lightfall.threads import available_cores

        cap_threads(args.cores or available_cores(), args.most_threads)
    for r in run(device=args.device, n_values=args.n, repeat=args.repeat, writers=args.writers):
        print(f"{r['name']:40s} {r['median']:8.3f} s  (min {r['min']:.3f}, max {r['max']:.3f})  cpu {r['cpu_s']:.3f} s")
