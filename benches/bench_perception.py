"""Perception benchmark: one frame to a surface model at three resolutions against the reference
design's method (per-point k-d tree growth + scikit-learn cubic) in the same run; three-view
fusion against cellctl's fusion before #12 (Open3D normals, ICP on every point); the models
against the true surface, deeply curved parts included; three views plus the model on those; and
the views the seen report proposes for what one view cannot see.

Times are wall seconds with the process's CPU seconds beside them: on a machine shared with
other work the wall time is the CPU time stretched by the load (printed with each section).

    .venv/bin/python benches/bench_perception.py [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import shapely

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benches.reference import reference_perceive
from cellctl.core import geometry
from cellctl.perception import cloud
from cellctl.perception.pipeline import perceive
from cellctl.perception.views import ViewParams, plan_views
from cellctl.runtime import log
from cellctl.runtime.config import load_config
from fakes.scenes import intrinsics_for, make_scene, render, scene_capture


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


def load() -> str:
    return "load average " + " ".join(f"{x:.1f}" for x in os.getloadavg())


def speed(cfg, quick: bool) -> None:
    print(f"== one frame to a surface model (bent coupon, outlier removal included), median seconds; {load()} ==")
    print(f"{'frame':>10s} {'pixels':>8s} {'cellctl':>8s} {'reference':>10s} {'speed-up':>9s}")
    perceive([capture("bent_coupon", 320, 240)[1]], cfg.perception)  # warm up imports and caches
    reference_perceive(capture("bent_coupon", 320, 240)[1])
    for w, h in ((320, 240), (640, 480), (1024, 768)):
        _, cap = capture("bent_coupon", w, h)
        ours = timed(lambda: perceive([cap], cfg.perception), 3 if quick else 7)
        ref = timed(lambda: reference_perceive(cap), 1)
        print(f"{w:4d}x{h:<4d} {w * h:8d} {ours:8.3f} {ref:10.2f} {ref / ours:8.1f}x")


# --- fusion: cellctl's before #12 and now ---------------------------------------------------------


def register_views_before(clouds, max_distance, min_fitness, sources=None, voxel=0.002, normals=None, **_):
    """cellctl's fusion as it was: Open3D normals over a 10 mm radius on the fused views, 40 ICP
    iterations on every point of the view, Open3D's evaluate_registration."""
    o3d = cloud._o3d()
    reg = o3d.pipelines.registration
    results = [cloud.Registration(0, 1.0, 0.0, np.eye(4))]
    reference = cloud.voxel_downsample(clouds[0], voxel)
    for i in range(1, len(clouds)):
        src_pts = cloud.voxel_downsample(clouds[i], voxel)
        src, dst = cloud._pcd(src_pts), cloud._pcd(reference)
        dst.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=max(0.01, 5 * voxel), max_nn=60))
        T = cloud.icp_point_to_plane(src_pts, reference, np.asarray(dst.normals), max_distance, voxel, iterations=40)
        r = reg.evaluate_registration(src, dst, max_distance, T)
        results.append(cloud.Registration(i, float(r.fitness), float(r.inlier_rmse), T))
        reference = np.vstack([reference, cloud.voxel_downsample(geometry.transform_points(T, clouds[i]), voxel)])
    return results


@contextlib.contextmanager
def fusion_before():
    now = cloud.register_views
    cloud.register_views = register_views_before
    try:
        yield
    finally:
        cloud.register_views = now


def _three_views(scene_name: str, w: int = 1024, h: int = 768, seed: int = 1):
    caps = []
    rng = np.random.default_rng(seed)
    for k in range(3):
        _, cap = capture(scene_name, w, h, view=k, views=3, seed=k)
        if k:  # the robot's pose is a little off: hand-eye and joint errors
            dT = geometry.pose_to_matrix([*rng.normal(0, 0.002, 3), *rng.normal(0, 0.003, 3)])
            cap = type(cap)(**{**cap.__dict__, "T_base_camera": dT @ cap.T_base_camera})
        caps.append(cap)
    return caps


def _perceive_timed(caps, p, repeat: int):
    walls, cpus, r = [], [], None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        r = perceive(caps, p)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus), r


def fusion(cfg, quick: bool) -> None:
    print(f"\n== three-view fusion, 1024x768, saddle panel (robot poses + point-to-plane ICP), median of "
          f"{1 if quick else 3}; {load()} ==")
    caps = _three_views("saddle_panel")
    perceive(caps, cfg.perception)  # warm up
    rows = []
    for label, ctx in (("before #12", fusion_before()), ("now", contextlib.nullcontext())):
        with ctx:
            wall, cpu, r = _perceive_timed(caps, cfg.perception, 1 if quick else 3)
        regs = r.views[1:]
        rows.append((label, wall, cpu, r))
        print(f"{label:11s} {wall:5.2f} s wall, {cpu:5.2f} s CPU; fuse {r.timings['fuse']:.2f} s "
              f"({', '.join(f'{k}={v:.2f}' for k, v in r.timings.items() if k != 'total')}); "
              + "; ".join(f"view {v.registration.view}: fitness {v.registration.fitness:.2f}, "
                          f"RMSE {v.registration.rmse * 1000:.2f} mm" for v in regs))
    b, n = rows
    print(f"fusion: {b[1]:.2f} -> {n[1]:.2f} s wall ({b[1] / n[1]:.1f}x), {b[2]:.2f} -> {n[2]:.2f} s CPU; "
          f"fuse step {b[3].timings['fuse']:.2f} -> {n[3].timings['fuse']:.2f} s")


# --- accuracy against the truth --------------------------------------------------------------------


def _against_truth(scene, s):
    """(RMS, p99, max distance in metres, normal p99 degrees, share of the true part in the outline)."""
    _, p_true, w = scene.points_on_part(0.002)
    uvd = s.project(p_true)
    inside = shapely.contains_xy(s.domain, uvd[:, 0], uvd[:, 1])
    e = np.abs(uvd[inside, 2])
    n_true = scene.normal_at_base(p_true[inside])
    ang = np.degrees(np.arccos(np.clip(np.sum(n_true * s.normal(uvd[inside, 0], uvd[inside, 1]), 1), -1, 1)))
    return float(np.sqrt(np.mean(e**2))), float(np.percentile(e, 99)), float(e.max()), \
        float(np.percentile(ang, 99)), float(w[inside].sum() / w.sum())


ACCURACY = [  # scene, views, models
    ("bent_coupon", 1, ("auto", "poly3")), ("saddle_panel", 1, ("auto", "poly3")), ("dome_panel", 1, ("auto", "poly3")),
    ("steep_bend", 1, ("auto", "poly3")),
    ("leading_edge", 1, ("auto", "spline")), ("leading_edge_r90", 1, ("auto", "spline")),
    ("leading_edge", 3, ("auto",)), ("fairing", 3, ("auto", "spline")), ("half_cylinder", 3, ("auto", "spline")),
]


def accuracy(cfg, quick: bool) -> None:
    print("\n== surface model against the true surface (0.5 mm depth noise), 1024x768: distance along the "
          "model's normal and normal error over the true part inside the model's outline ==")
    print(f"{'scene':16s} {'views':>5s} {'model':12s} {'RMS mm':>7s} {'p99 mm':>7s} {'max mm':>7s} "
          f"{'normal p99 deg':>15s} {'outline %':>9s}  gate")
    from cellctl.perception.pipeline import check_fit

    for name, views, models in ACCURACY[:4] + ACCURACY[4:6] if quick else ACCURACY:
        scene = make_scene(name)
        caps = [capture(name, 1024, 768, view=k, views=views, seed=k)[1] for k in range(views)]
        for model in models:
            s = perceive(caps, cfg.perception.model_copy(update={"surface_model": model})).surface
            rms, p99, mx, n99, cover = _against_truth(scene, s)
            try:
                check_fit(s, cfg.perception)
                gate = "ok"
            except Exception as exc:  # the gate's refusal, first words
                gate = "refused: " + str(exc)[:60]
            label = f"{model}->{s.model}" if model == "auto" else model
            print(f"{name:16s} {views:5d} {label:12s} {rms * 1000:7.3f} {p99 * 1000:7.3f} {mx * 1000:7.3f} "
                  f"{n99:15.2f} {cover * 100:9.1f}  {gate}")


def curved_speed(cfg, quick: bool) -> None:
    print(f"\n== three views plus the model, 1024x768, deeply curved parts (target 3 s); {load()} ==")
    for name in ("half_cylinder", "fairing", "leading_edge")[: 1 if quick else 3]:
        caps = _three_views(name)
        perceive(caps[:1], cfg.perception)
        wall, cpu, r = _perceive_timed(caps, cfg.perception, 1)
        print(f"{name:14s} {r.surface.model:6s} {wall:5.2f} s wall, {cpu:5.2f} s CPU "
              f"({', '.join(f'{k}={v:.2f}' for k, v in r.timings.items() if k != 'total')})")


def views(cfg, quick: bool) -> None:
    print(f"\n== what one view does not see, and the views proposed for it (640x480); {load()} ==")
    vp = ViewParams.from_config(cfg)
    vp = ViewParams(**{**vp.__dict__, "workspace_min": None, "workspace_max": None})
    for name, first, count in (("leading_edge", 0, 1), ("half_cylinder", 2, 3))[: 1 if quick else 2]:
        scene = make_scene(name)
        caps = [scene_capture(scene, width=640, height=480, view=first, views=count)]
        _, p_true, w = scene.points_on_part(0.002)
        for rnd in range(3):
            r = perceive(caps, cfg.perception)
            t0 = time.perf_counter()
            try:
                plan = plan_views(r.surface, [v.capture for v in r.views], vp)
            except Exception as exc:
                print(f"{name} round {rnd}: refused: {exc}")
                break
            dt = time.perf_counter() - t0
            rep = plan.report
            uvd = r.surface.project(p_true)
            inside = shapely.contains_xy(r.surface.domain, uvd[:, 0], uvd[:, 1]) & (np.abs(uvd[:, 2]) < 0.003)
            print(f"{name} round {rnd}: {len(caps)} view(s), {r.surface.model}; true part in the outline "
                  f"{w[inside].sum() / w.sum() * 100:.1f} %; seen {rep.seen_area:.4f} of {rep.part_area:.4f} m^2, "
                  f"grazing {rep.grazing_area:.4f}, unseen {rep.unseen_area:.4f} m^2, open outline "
                  f"{rep.open_edge_length:.2f} m; {len(plan.proposals)} view(s) proposed in {dt:.2f} s")
            if not plan.proposals:
                break
            for k, pr in enumerate(plan.proposals):
                caps.append(render(scene, pr.T_base_camera, intrinsics_for(640, 480), seed=10 * rnd + k + 1))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    log.configure("error", "console")
    cfg = load_config().config
    speed(cfg, args.quick)
    fusion(cfg, args.quick)
    accuracy(cfg, args.quick)
    curved_speed(cfg, args.quick)
    views(cfg, args.quick)


if __name__ == "__main__":
    main()
