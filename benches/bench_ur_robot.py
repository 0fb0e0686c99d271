"""Per-move command overhead of the ur-rtde robot driver on the emulated UR controller, with the
in-memory fake robot in the same run as the baseline.

The emulator runs with ``time_scale = 0``: every move completes on the control tick after it
starts, so what is timed is everything except motion: the reach check (isPoseWithinSafetyLimits,
IK has-solution, IK: three register handshakes), the moveL handshake, and noticing that the move
ended (async-progress register and the rtde_receive stream). "check then move" is the
supervisor's pattern per tile, ``check_reachable`` and then ``move_linear`` to the same pose: the
driver does not repeat the three reach handshakes for a pose it has just checked.

    .venv/bin/python benches/bench_ur_robot.py --moves 200
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cellctl.runtime import log as cellctl_log
from cellctl.runtime.config import load_config


def _stats(xs: list[float]) -> tuple[float, float]:
    xs = sorted(xs)
    p99 = xs[min(len(xs) - 1, int(round(0.99 * (len(xs) - 1))))]
    return statistics.median(xs) * 1e3, p99 * 1e3


def run_moves(robot, start, moves: int, distance: float, speed: float, accel: float,
              check_first: bool = False) -> dict[str, list[float]]:
    """``check_first``: check_reachable(pose) then move_linear(pose), as the supervisor does per tile."""
    out: dict[str, list[float]] = {"command": [], "completion": [], "total": []}
    for i in range(moves):
        target = list(start)
        target[2] -= distance if i % 2 == 0 else 0.0
        t0 = time.perf_counter()
        if check_first:
            assert robot.check_reachable(target) is None
        robot.move_linear(target, speed, accel)
        t1 = time.perf_counter()
        while robot.read_state().moving:
            time.sleep(0.0002)
        t2 = time.perf_counter()
        out["command"].append(t1 - t0)
        out["completion"].append(t2 - t1)
        out["total"].append(t2 - t0)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--moves", type=int, default=200)
    ap.add_argument("--distance", type=float, default=0.01, help="m between the two alternating poses")
    ap.add_argument("--receive-frequency", type=float, default=None, help="rtde_receive rate in Hz (driver default 125)")
    args = ap.parse_args(argv)
    cellctl_log.configure("warning", "console")
    from fakes.ur_cell import URCell

    overrides = [f"driver.robot.receive_frequency={args.receive_frequency}"] if args.receive_frequency else []
    results: dict[str, dict[str, list[float]]] = {}
    with URCell(*overrides, time_scale=0.0) as cell:
        robot = cell.robot
        loaded = cell.loaded
        limits = loaded.config.limits
        start = robot.read_state().tcp_pose
        run_moves(robot, start, 10, args.distance, limits.speed, limits.acceleration)  # warm up
        results["ur-rtde driver on emulator"] = run_moves(robot, start, args.moves, args.distance, limits.speed, limits.acceleration)
        results["ur-rtde, check then move"] = run_moves(robot, start, args.moves, args.distance, limits.speed,
                                                        limits.acceleration, check_first=True)
        reach = []
        for _ in range(50):
            t0 = time.perf_counter()
            robot.check_reachable(start)
            reach.append(time.perf_counter() - t0)

    fake_loaded = load_config(None, ["sim.time_scale=0", 'devices.robot="fake://"'])
    from fakes.compose import open_configured

    fake = open_configured("robot", fake_loaded.config)
    fake.connect()
    fstart = fake.read_state().tcp_pose
    run_moves(fake, fstart, 10, args.distance, limits.speed, limits.acceleration)
    results["fake robot (in memory)"] = run_moves(fake, fstart, args.moves, args.distance, limits.speed, limits.acceleration)
    results["fake, check then move"] = run_moves(fake, fstart, args.moves, args.distance, limits.speed,
                                                 limits.acceleration, check_first=True)
    fake.close()

    rate = loaded.config.driver.get("robot", {}).get("receive_frequency", 125.0)
    print(f"per-move overhead over {args.moves} moves (emulated motion time excluded: time_scale = 0; "
          f"emulator 500 Hz, rtde_receive {rate:g} Hz)")
    print(f"{'':28s} {'':12s} {'median ms':>10s} {'p99 ms':>10s}")
    for name, r in results.items():
        for part in ("command", "completion", "total"):
            med, p99 = _stats(r[part])
            print(f"{name:28s} {part:12s} {med:10.3f} {p99:10.3f}")
    med_reach, p99_reach = _stats(reach)
    print(f"{'check_reachable alone':28s} {'':12s} {med_reach:10.3f} {p99_reach:10.3f}")
    for a, b in (("ur-rtde driver on emulator", "fake robot (in memory)"), ("ur-rtde, check then move", "fake, check then move")):
        ratio = statistics.median(results[a]["total"]) / statistics.median(results[b]["total"])
        print(f"ratio {a} / {b} (median total): {ratio:.0f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
