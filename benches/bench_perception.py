"""Perception benchmark: one frame to a surface model at three resolutions against the reference
design's method (per-point k-d tree growth + scikit-learn cubic) in the same run, three-view
fusion, and surface accuracy against the true geometry.

    .venv/bin/python benches/bench_perception.py [--quick]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benches.reference import reference_perceive
from cellctl.core import geometry
from cellctl.perception.pipeline import perceive
from cellctl.runtime import log
from cellctl.runtime.config import load_config
from fakes.scenes import make_scene, scene_capture


def capture(scene_name: str, w: int, h: int, noise: float = 0.0005, view: int = 0, views: int = 1, seed: int = 0):
    scene = make_scene(scene_name)
    return scene, scene_capture(scene, width=w, height=h, view=view, views=views, depth_noise=noise, seed=seed)


def timed(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def speed(cfg, quick: bool) -> None:
    print("== one frame to a surface model (bent coupon, outlier removal included), median seconds ==")
    print(f"{'frame':>10s} {'pixels':>8s} {'cellctl':>8s} {'reference':>10s} {'speed-up':>9s}")
    perceive([capture("bent_coupon", 320, 240)[1]], cfg.perception)  # warm up imports and caches
    reference_perceive(capture("bent_coupon", 320, 240)[1])
    for w, h in ((320, 240), (640, 480), (1024, 768)):
        _, cap = capture("bent_coupon", w, h)
        ours = timed(lambda: perceive([cap], cfg.perception), 3 if quick else 7)
        ref = timed(lambda: reference_perceive(cap), 1)
        print(f"{w:4d}x{h:<4d} {w * h:8d} {ours:8.3f} {ref:10.2f} {ref / ours:8.1f}x")


def fusion(cfg) -> None:
    print("\n== three-view fusion, 1024x768 (robot poses + point-to-plane ICP) ==")
    caps = []
    rng = np.random.default_rng(1)
    for k in range(3):
        _, cap = capture("saddle_panel", 1024, 768, view=k, views=3, seed=k)
        if k:  # the robot's pose is a little off: hand-eye and joint errors
            dT = geometry.pose_to_matrix([*rng.normal(0, 0.002, 3), *rng.normal(0, 0.003, 3)])
            cap = type(cap)(**{**cap.__dict__, "T_base_camera": dT @ cap.T_base_camera})
        caps.append(cap)
    t0 = time.perf_counter()
    r = perceive(caps, cfg.perception)
    dt = time.perf_counter() - t0
    regs = [v.registration for v in r.views[1:]]
    print(f"3 views fused in {dt:.2f} s ({', '.join(f'{k}={v:.2f}' for k, v in r.timings.items())}); "
          + "; ".join(f"view {g.view}: fitness {g.fitness:.2f}, RMSE {g.rmse * 1000:.2f} mm" for g in regs))


def accuracy(cfg) -> None:
    print("\n== surface model against the true surface (0.5 mm depth noise), 1024x768 ==")
    print(f"{'scene':14s} {'model':7s} {'RMS mm':>7s} {'max mm':>7s} {'normal p99 deg':>15s}")
    for name in ("bent_coupon", "saddle_panel", "dome_panel", "steep_bend"):
        scene, cap = capture(name, 1024, 768)
        for model in ("spline", "poly3"):
            s = perceive([cap], cfg.perception.model_copy(update={"surface_model": model})).surface
            _, p_true, _ = scene.points_on_part(0.002)
            loc = s.to_local(p_true)
            err = loc[:, 2] - s.field.height(loc[:, 0], loc[:, 1])
            ang = np.degrees(np.arccos(np.clip(np.sum(scene.normal_at_base(p_true) * s.normal(loc[:, 0], loc[:, 1]), 1), -1, 1)))
            print(f"{name:14s} {model:7s} {np.sqrt(np.mean(err ** 2)) * 1000:7.3f} {np.abs(err).max() * 1000:7.3f} "
                  f"{np.percentile(ang, 99):15.2f}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    log.configure("error", "console")
    cfg = load_config().config
    speed(cfg, args.quick)
    fusion(cfg)
    accuracy(cfg)


if __name__ == "__main__":
    main()
