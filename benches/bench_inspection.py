"""Inspect-and-rework on the simulated paint: the whole multi-layer job per scene (scan, plan, fire
every tile in the coating model, rescan, inspect, rework, next layer), scored against the paint's
truth, with today's repeat-the-whole-plan passes measured in the same run as the baseline.

    .venv/bin/python benches/bench_inspection.py [--scenes layered_panel,...] [--seed 0] [--width 1024 --height 768]

Figures per layer and pass: tiles, rastered area against the residue-plus-margin region it was
planned on, the share of the true residue it rastered, the share of the part judged right after
it, paint left, bare substrate rastered; then per scene the goals of docs/inspection.md and the
times: the first scan (render and perception), the first plan, and each inspection of one capture
to its rework plan (observe, classify, plan).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cellctl.runtime import log
from cellctl.runtime.config import load_config
from fakes.coating import Variation
from fakes.rework_loop import run_layers, run_repeat

# inspect_s: the processor time of the slowest inspection of one capture to its rework plan (the
# wall time on this shared machine follows the load; both are printed)
GOALS = {"accuracy": 0.99, "coverage": 0.995, "ratio": 1.5, "final": 0.005, "bare": 0.05, "inspect_s": 2.0}


def _row(cells, widths):
    return "  ".join(str(c).rjust(w) for c, w in zip(cells, widths))


def bench_scene(config, name: str, width: int, height: int, seed: int) -> dict:
    var = Variation.from_config(config.sim)
    t0 = time.perf_counter()
    r = run_layers(config, name, "aero_3layer", width=width, height=height, seed=seed, variation=var)
    wall = time.perf_counter() - t0
    A = r.part_area_m2
    print(f"\n== {name}: part {A * 1e4:.0f} cm2, stack aero_3layer, {width} x {height}, seed {seed} ==")
    head = ["layer", "pass", "tiles", "raster cm2", "region cm2", "ratio", "residue cov %", "judged right %",
            "left %", "bare raster %", "inspect cpu s", "wall s"]
    widths = [10, 4, 5, 10, 10, 5, 13, 14, 7, 13, 13, 6]
    print(_row(head, widths))
    for p in r.passes:
        ratio = p.rastered_m2 / p.rework_region_m2 if p.rework_region_m2 > 0 else float("nan")
        print(_row([p.layer, p.pass_, p.tiles, f"{p.rastered_m2 * 1e4:.1f}", f"{p.rework_region_m2 * 1e4:.1f}",
                    f"{ratio:.2f}" if p.rework_region_m2 > 0 else "-", f"{p.true_residue_covered * 100:.2f}",
                    f"{p.accuracy * 100:.2f}", f"{p.remaining_after_m2 / A * 100:.3f}",
                    f"{p.bare_rastered_m2 / A * 100:.2f}", f"{p.timings.get('cpu', 0.0):.2f}", f"{p.inspect_s:.2f}"],
                   widths))
    planned = [p for p in r.passes if p.rework_region_m2 > 0]
    rework = [p for p in planned if p.pass_ > 1]
    res_true = sum(p.true_residue_m2 for p in rework)
    cov = (sum(p.true_residue_m2 * p.true_residue_covered for p in rework) / res_true) if res_true else 1.0
    worst_ratio = max((p.rastered_m2 / p.rework_region_m2 for p in planned), default=0.0)
    acc = min(p.accuracy for p in r.passes)
    times = [p.inspect_s for p in r.passes]
    cpu = [p.timings.get("cpu", 0.0) for p in r.passes]
    figures = {"accuracy": acc, "coverage": cov, "ratio": worst_ratio, "final": r.final_paint_fraction,
               "bare": r.bare_rastered_fraction, "inspect_s": max(cpu)}
    once = run_repeat(config, name, "aero_3layer", 1, var)
    full = run_repeat(config, name, "aero_3layer", 1 + config.inspect.max_rework_passes, var)
    print(f"baseline, no inspection: whole plan once per layer: {once.final_paint_fraction * 100:.2f} % paint left, "
          f"{once.bare_rastered_fraction * 100:.1f} % of the part rastered bare; whole plan "
          f"{1 + config.inspect.max_rework_passes}x per layer: {full.final_paint_fraction * 100:.3f} % left, "
          f"{full.bare_rastered_fraction * 100:.1f} % rastered bare")
    print(f"inspect and rework: {r.final_paint_fraction * 100:.3f} % paint left, "
          f"{r.bare_rastered_fraction * 100:.2f} % rastered bare, {len(r.passes)} passes, "
          f"{sum(p.tiles for p in r.passes)} tiles (whole plan {1 + config.inspect.max_rework_passes}x: "
          f"{sum(p.tiles for p in full.passes)} tiles)")
    timing = {k: statistics.median(p.timings.get(k, 0.0) for p in r.passes) for k in ("observe", "classify", "plan")}
    load = os.getloadavg()[0]
    print(f"times (wall, load average {load:.1f} on {os.cpu_count()} cores): first scan (render + perception) "
          f"{r.scan_s:.2f} s, first plan {r.plan_s:.2f} s; inspection of one {width} x {height} capture to a rework "
          f"plan: cpu median {statistics.median(cpu):.2f} s, max {max(cpu):.2f} s; wall median "
          f"{statistics.median(times):.2f} s, max {max(times):.2f} s (observe {timing['observe']:.2f}, classify "
          f"{timing['classify']:.2f}, plan {timing['plan']:.2f}); scene wall {wall:.0f} s")
    for key, goal in GOALS.items():
        v = figures[key]
        ok = v >= goal if key in ("accuracy", "coverage") else v <= goal
        unit = " s" if key == "inspect_s" else ""
        shown = f"{v * 100:.3f} %" if key in ("accuracy", "coverage", "final", "bare") else f"{v:.2f}{unit}"
        limit = f"{goal * 100:g} %" if key in ("accuracy", "coverage", "final", "bare") else f"{goal:g}{unit}"
        print(f"  {'ok  ' if ok else 'MISS'} {key:10s} {shown:>10s}  (goal {'>=' if key in ('accuracy', 'coverage') else '<='} {limit})")
    return figures


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", default="layered_panel,layered_holes_panel,layered_steep_bend")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--width", type=int, default=1024)
    p.add_argument("--height", type=int, default=768)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args()
    log.configure("warning", "console")
    config = load_config(None, args.overrides).config
    for name in args.scenes.split(","):
        bench_scene(config, name, args.width, args.height, args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
