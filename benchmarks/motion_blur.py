"""Motion-blur error of the USD output across the shutter, against the same scene run at 16x
the frame rate: the table of docs/performance.md ("Motion blur").

    python -m benchmarks.motion_blur [--bodies N] [--out DIR]

For each scene (confetti_burst, leaf_in_wind_3ms, tree) and each way of writing the motion
(1 sample with velocities and angular velocities, as before motion samples existed; 1 sample
with accelerations; 2 and 3 motion samples) the scene is written with ``lightfall run``'s code
path and read back with pxr. At frame k + o (o = +-1/4: the shutter's ends; +-1/8: inside it)
what a renderer draws is

- one sample: the frame's sample moved on by its rates, p + v o/fps (+ a (o/fps)^2 / 2 with
  accelerations) and q turned by the angular velocity, exp(w o/fps) q;
- several samples: USD's value at the time code (positions interpolated linearly, orientations
  by slerp between the samples that bracket it),

compared with the 16x run's frame 16 (k + o), relative to the simulated pose at the frame itself (a streak is drawn
around where the body is at the frame, the same in every way of writing; the two runs' paths drift apart slowly in wind, whose
integration depends on the step): position error |(p(k + o) - p(k)) - (p_ref(k + o) -
p_ref(k))| over the body's length L, rotation error the angle (degrees) between the turns
q(k + o) q(k)^-1 of the two. ``floor``: the two runs' difference at the frames themselves. Bodies counted: released before the
shutter ends and not yet at rest when it opens. Also the file size (bytes per body-frame) and
the USD write time of each run (CPU here; docs/performance.md states where).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

#: (scene, bodies, frames) of the measurement (the bodies scaled down; enough frames for the
#: releases, the fall and the landings the scene shows).
SCENES = [("confetti_burst", 400, 48), ("leaf_in_wind_3ms", 200, 60), ("tree", 400, 96)]
#: (label, motion_samples, accelerations).
CONFIGS = [("1 sample (v, w): before", 1, False), ("1 sample + accelerations", 1, True),
           ("2 samples", 2, True), ("3 samples", 3, True)]
#: Fine run frames per frame.
FINE = 16
OFFSETS = (-0.25, -0.125, 0.125, 0.25)


def _axis_angle_quat(w: np.ndarray) -> np.ndarray:
    """xyzw quaternions of rotation vectors w (N, 3) (rad)."""
    angle = np.linalg.norm(w, axis=1)
    s = np.where(angle > 1e-12, np.sin(0.5 * angle) / np.maximum(angle, 1e-30), 0.5)
    return np.column_stack([w * s[:, None], np.cos(0.5 * angle)])


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = np.abs(np.sum(a * b, axis=1)) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(2.0 * np.arccos(np.clip(d, 0.0, 1.0)))


def _scene(name: str, bodies: int, frames: int, **overrides):
    from lightfall.scene.schema import load_scene, scaled

    scene = load_scene(ROOT / "scenes" / f"{name}.toml", {"scene.frames": frames, **overrides})
    return scaled(scene, bodies / scene.total_count) if scene.total_count != bodies else scene


def reference(name: str, bodies: int, frames: int, offsets=OFFSETS) -> dict:
    """The 16x-fps run's states at every frame k + o (o in ``offsets`` and 0): {(k, o): frame}."""
    from lightfall.simulation.build import scene_simulator

    base = _scene(name, bodies, frames)
    fine = _scene(name, bodies, frames * FINE, **{"scene.fps": base.fps * FINE, "scene.substeps": 1})
    want = {}
    for k in range(frames):
        for o in (0.0, *offsets):
            j = round((k + o) * FINE)
            if 0 <= j < frames * FINE:
                want.setdefault(j, []).append((k, o))
    sim = scene_simulator(fine)
    out = {}
    for j in range(frames * FINE):
        if j:
            sim.step()
        if j in want:
            f = sim.frame_arrays()
            for key in want[j]:
                out[key] = f
    return out


def _read(stage, paths, attr, t) -> np.ndarray:
    return np.concatenate([np.asarray(stage.GetPrimAtPath(p).GetAttribute(attr).Get(t), dtype=np.float64)
                           for p in paths])


def measure(name: str, bodies: int, frames: int, ref: dict, work: Path) -> list[dict]:
    from pxr import Usd

    from lightfall.output.run import run_scene
    from lightfall.scene.population import sample_population
    from lightfall.shot.axes import quat_mul, quat_y_to_z, y_to_z

    rows = []
    anchors = {}  # frame k: the simulated pose at the frame (positions, orientations), from a 1-sample run
    for label, samples, acc in CONFIGS:
        scene = _scene(name, bodies, frames, **{"output.accelerations": acc})
        out = work / f"{name}-{samples}-{int(acc)}.usdc"
        summary = run_scene(scene, out, progress=False, motion_samples=samples)
        stage = Usd.Stage.Open(str(out))
        paths = [f"{scene.output.root}/{e.name}" for e in scene.emitters]
        pop = sample_population(scene)
        length = pop.length
        mpu = scene.meters_per_unit
        y_up = scene.up_axis == "Y"

        def z(v):
            return y_to_z(v) if y_up else v

        def zq(q):
            return quat_y_to_z(q) if y_up else q

        def quats(t):
            q = _read(stage, paths, "orientations", t)
            return zq(q)

        errs = {o: ([], []) for o in OFFSETS}
        floor = ([], [])
        for k in range(1, frames - 1):
            code = scene.start_frame + k
            t_close = (k + 0.25) / scene.fps
            moving = (pop.release_time <= t_close) & ~ref[(k, -0.25)].landed
            if not moving.any():
                continue
            if samples == 1:  # the frame's own sample: the same in every run (the path at the frames)
                anchors[k] = (z(_read(stage, paths, "positions", code)) * mpu, quats(code))
            p0, q0 = anchors[k]
            if samples == 1:
                v0 = z(_read(stage, paths, "velocities", code)) * mpu
                w0 = np.radians(z(_read(stage, paths, "angularVelocities", code)))
                a0 = z(_read(stage, paths, "accelerations", code)) * mpu if acc else 0.0
            r0 = ref[(k, 0.0)]
            q0_inv = q0 * [-1, -1, -1, 1]
            r0_inv = r0.orientation.astype(np.float64) * [-1, -1, -1, 1]
            floor[0].append((np.linalg.norm(p0 - r0.position, axis=1) / length)[moving])
            floor[1].append(_angle_deg(q0, r0.orientation.astype(np.float64))[moving])
            for o in OFFSETS:
                if (k, o) not in ref:
                    continue
                r = ref[(k, o)]
                if samples == 1:
                    tau = o / scene.fps
                    p = p0 + v0 * tau + 0.5 * a0 * tau * tau
                    q = quat_mul(_axis_angle_quat(w0 * tau), q0)
                else:
                    p = z(_read(stage, paths, "positions", code + o)) * mpu
                    q = quats(code + o)
                dp = np.linalg.norm((p - p0) - (r.position - r0.position), axis=1) / length
                dq = _angle_deg(quat_mul(q, q0_inv), quat_mul(r.orientation.astype(np.float64), r0_inv))
                errs[o][0].append(dp[moving])
                errs[o][1].append(dq[moving])
        row = {"scene": name, "config": label, "motion_samples": samples, "accelerations": acc,
               "bodies": scene.total_count, "frames": frames,
               "bytes_per_body_frame": summary["file_bytes"] / (scene.total_count * frames),
               "write_s": summary["write_s"], "simulate_copy_s": summary["simulate_s"] + summary["copy_s"]}
        row["floor_pos_median"] = float(np.median(np.concatenate(floor[0])))
        row["floor_rot_median"] = float(np.median(np.concatenate(floor[1])))
        for group, offs in (("ends", (-0.25, 0.25)), ("inside", (-0.125, 0.125))):
            dp = np.concatenate([np.concatenate(errs[o][0]) for o in offs])
            dq = np.concatenate([np.concatenate(errs[o][1]) for o in offs])
            row[f"{group}_pos_median"], row[f"{group}_pos_p95"] = float(np.median(dp)), float(np.percentile(dp, 95))
            row[f"{group}_rot_median"], row[f"{group}_rot_p95"] = float(np.median(dq)), float(np.percentile(dq, 95))
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def table(rows: list[dict]) -> str:
    head = ("| scene | output | pos. error at +-1/4 frame (median / p95, body lengths) | rot. error at +-1/4 "
            "(median / p95, deg) | pos. at +-1/8 | rot. at +-1/8 | floor (pos. / rot. median) | B per body-frame "
            "| USD write (s) |")
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['config']} | {r['ends_pos_median']:.3f} / {r['ends_pos_p95']:.3f} | "
                     f"{r['ends_rot_median']:.1f} / {r['ends_rot_p95']:.1f} | {r['inside_pos_median']:.3f} / "
                     f"{r['inside_pos_p95']:.3f} | {r['inside_rot_median']:.1f} / {r['inside_rot_p95']:.1f} | "
                     f"{r['floor_pos_median']:.3f} / {r['floor_rot_median']:.1f} | "
                     f"{r['bytes_per_body_frame']:.0f} | {r['write_s']:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"), help="folder of motion-blur.{json,md}")
    p.add_argument("--filter", default="", help="only scenes whose name contains this")
    args = p.parse_args(argv)
    rows = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for name, bodies, frames in SCENES:
            if args.filter not in name:
                continue
            ref = reference(name, bodies, frames)
            rows += measure(name, bodies, frames, ref, Path(tmp))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    import platform

    meta = {"machine": platform.processor() or platform.machine(), "device": "cpu", "wall_s": time.perf_counter() - t0}
    (out / "motion-blur.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    (out / "motion-blur.md").write_text("# Motion-blur error across the shutter (python -m benchmarks.motion_blur)\n\n"
                                        + table(rows) + "\n")
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
