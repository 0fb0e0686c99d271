"""The speed a user feels: `cellctl plan` on one 1024x768 capture as a whole process, with its phase
breakdown, and capture -> plan ready for approval inside the simulated cell with the planner worker
already warm. Targets (issue 12): whole process <= 2.5 s; daemon capture -> approval <= 1.5 s.

Both wall and CPU seconds are printed: on a shared machine the wall clock says more about the
neighbours than about cellctl. The baseline measured in the same run is the interpreter itself
(`python -c pass`) and the scientific stack's import (`import numpy, scipy.ndimage, shapely`), which no
change to cellctl can make faster.

    .venv/bin/python benches/bench_latency.py [--repeat N]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def child_run(argv: list[str]) -> tuple[float, float]:
    """(wall, CPU) seconds of one child process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(argv, check=True, capture_output=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def median_run(argv: list[str], repeat: int) -> tuple[float, float]:
    runs = [child_run(argv) for _ in range(repeat)]
    return statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs)


def phases(capture_dir: Path, out: Path) -> dict[str, float]:
    """The steps of `cellctl plan`, timed in this process (imports already done)."""
    from cellctl.perception.pipeline import check_fit, perceive
    from cellctl.perception.sources import load_captures
    from cellctl.planning.outputs import write_plan_files
    from cellctl.planning.planner import PlanParams, plan_surface
    from cellctl.runtime.config import load_config

    t = {"start": time.perf_counter()}
    loaded = load_config(None)
    t["config"] = time.perf_counter()
    caps = load_captures([capture_dir])
    t["load capture"] = time.perf_counter()
    result = perceive(caps, loaded.config.perception, [None])
    check_fit(result.surface, loaded.config.perception)
    t["perceive"] = time.perf_counter()
    plan = plan_surface(result.surface, PlanParams.from_config(loaded.config))
    t["plan"] = time.perf_counter()
    write_plan_files(plan, out, loaded.config, result.cloud, "bench")
    t["files (json, pictures, script)"] = time.perf_counter()
    keys = list(t)
    return {k: t[k] - t[p] for p, k in zip(keys, keys[1:])}


def daemon_latency(capture_dir: Path, out: Path, jobs: int) -> list[dict[str, float]]:
    """Capture -> plan ready for approval in the simulated cell, the worker warm (as the daemon
    keeps it): the job's plan phase, from its start to the plan stored with its pictures."""
    from cellctl.core.vocab import State
    from cellctl.runtime import log
    from cellctl.runtime.config import load_config
    from cellctl.sim.cell import SimCell
    from fakes.testing import wait_for

    log.configure("error")
    loaded = load_config(None, ["sim.time_scale=0", "plan.approval=operator"])
    rows = []
    with SimCell(loaded, out) as cell:
        sup = cell.supervisor
        sup.planner.start()
        for k in range(jobs + 1):
            if sup.machine.state != State.IDLE:
                cell.command("reset")
            assert cell.wait(lambda s: s == State.IDLE, 30)
            cell.command("load", job={"name": f"bench {k}", "captures": [str(capture_dir)]})
            cell.command("start")
            assert wait_for(lambda: sup.job.phase == "approval" or sup.machine.state in (State.STOPPED, State.ABORTED), 120)
            times = dict(sup.job.phase_times)
            cell.command("abort")
            assert cell.wait(lambda s: s == State.ABORTED, 10)
            cell.command("clear")
            assert cell.wait(lambda s: s == State.STOPPED, 10)
            if k:  # the first job also waits for the worker's imports
                rows.append(times)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    py = sys.executable
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cap = tmp / "cap"
        subprocess.run([py, "-m", "cellctl", "fake", "capture", "--scene", "bent_coupon", "--out", str(cap),
                        "--width", "1024", "--height", "768"], check=True, capture_output=True)
        print("== whole processes, median of", args.repeat, "(wall s / CPU s) ==")
        base = median_run([py, "-c", "pass"], args.repeat)
        stack = median_run([py, "-c", "import numpy, scipy.ndimage, scipy.interpolate, shapely"], args.repeat)
        cli = median_run([py, "-m", "cellctl", "--help"], args.repeat)
        plan = median_run([py, "-m", "cellctl", "plan", "--capture", str(cap), "--out", str(tmp / "plan")], args.repeat)
        for name, (w, c) in (("python -c pass (baseline)", base), ("import numpy, scipy, shapely (baseline)", stack),
                             ("cellctl --help", cli), ("cellctl plan, one 1024x768 capture", plan)):
            print(f"{name:44s} {w:6.2f} / {c:5.2f}")
        print(f"cellctl plan: {plan[0]:.2f} s wall (target <= 2.5 s), {plan[0] / stack[0]:.1f}x the scientific "
              "stack's import alone")
        print("\n== cellctl plan's steps, in process (imports done), seconds ==")
        phases(cap, tmp / "warm")  # warm caches
        steps = phases(cap, tmp / "p")
        for k, v in steps.items():
            print(f"  {k:34s} {v:6.3f}")
        print(f"  {'total':34s} {sum(steps.values()):6.3f}")
        print("\n== simulated cell: capture -> plan ready for approval, worker warm, seconds ==")
        rows = daemon_latency(cap, tmp / "sim", max(args.repeat, 2))
        plan_s = [r.get("plan", float("nan")) for r in rows]
        for i, r in enumerate(rows, 1):
            print(f"  job {i}: " + ", ".join(f"{k} {v:.3f}" for k, v in r.items()))
        print(f"plan phase median {statistics.median(plan_s):.2f} s (target <= 1.5 s)")


if __name__ == "__main__":
    main()
