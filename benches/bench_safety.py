"""Safety benchmarks on the fakes: trip latencies and supervisor overhead per tile.

    .venv/bin/python benches/bench_safety.py [--trips 300] [--tiles 10000] [--rate 100] [--json out.json]

1. Trips. A job of long tiles; again and again, while a tile is firing, an interlock breaks (door
   open, or every fifth time the e-stop); after each trip the run recovers (close, decide skip,
   unsuspend; or clear, reset, start). The hardwired chain of the simulated PLC is bypassed, so
   the beam goes off only when cellctl says so. Printed, p50 / p99 / max:
   - trip -> emission-off command, and trip -> robot-stop command: from the monitor's detection to
     cellctl's first command (targets: p99 < 10 ms and < 25 ms);
   - fault onset -> detection, -> emission-off command, -> robot-stop command as the fakes saw them
     arrive, and -> the beam really off: these include the monitor's sampling period (1/rate);
   - baseline: the raw cost of the emission-off and robot-stop calls alone.
2. Overhead per tile: a synthetic plan of ``--tiles`` small tiles on zero-time fakes (time_scale 0,
   so motion and firing take no emulated time): each tile's wall time in the supervisor, journal
   commits and device calls included (target p99 < 5 ms); baselines measured in the same run: one
   fsync in the journal's folder, the same journal writes alone (with the same syncs) and the same
   fake device calls alone. The tile's firing record needs one full sync, so the figure is mostly
   the disk's: it is measured again with the journal in /dev/shm (RAM), where a sync costs nothing,
   to show the supervisor's own share.

No assertions: the figures are printed (and written with --json).
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from cellctl.core.vocab import State
from cellctl.runtime.config import load_config
from cellctl.runtime.journal import Journal
from cellctl.sim.cell import SimCell
from fakes.plans import grid_plan, write_grid_plan


def pct(xs, q):
    return float(np.percentile(np.asarray(xs, dtype=float), q)) if xs else float("nan")


def row(name: str, xs_s, target: float | None = None) -> dict:
    ms = [x * 1000.0 for x in xs_s]
    r = {"n": len(ms), "p50_ms": round(pct(ms, 50), 3), "p99_ms": round(pct(ms, 99), 3),
         "max_ms": round(max(ms), 3) if ms else None}
    mark = ""
    if target is not None:
        r["target_ms"] = target
        mark = f"   target p99 < {target:g} ms: {'met' if r['p99_ms'] < target else 'NOT MET'}"
    print(f"  {name:<44} n={r['n']:<6} p50 {r['p50_ms']:8.3f}  p99 {r['p99_ms']:8.3f}  max {r['max_ms']:8.3f} ms{mark}")
    return r


def wait_for(pred, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.0005)
    return False


# --- 1. trips ------------------------------------------------------------------------------------------
def bench_trips(n: int, rate: float, out: Path) -> dict:
    plan = write_grid_plan(out / "trip-plan.json", 20, 25, tile_size=0.01, overlap=0.0)  # 500 tiles, 0.2 x 0.25 m
    loaded = load_config(REPO / "config" / "sim.toml", [
        "camera.width=320", "camera.height=240", "sim.time_scale=0.01", f"interlocks.rate={rate:g}",
        "driver.enclosure.bypass_chain=true", "laser.tile_size=0.01", "plan.overlap=0.0", "laser.tile_time=4",
        "laser.fire_timeout=60", "devices.distance_sensors='none://'"])
    rng = random.Random(1)
    rec = {k: [] for k in ("detect_off", "detect_stop", "onset_detect", "onset_off_cmd", "onset_stop_cmd",
                           "onset_beam_off")}
    kinds = {"door": 0, "estop": 0}
    with SimCell(loaded, out / "trips") as cell:
        sup, world = cell.supervisor, cell.world()
        laser, robot, enclosure = world.devices["laser"], world.devices["robot"], world.devices["enclosure"]
        cell.command("reset")
        cell.wait(lambda s: s == State.IDLE, 5)
        cell.command("load", job={"name": "trip bench", "plan": str(plan)})
        cell.command("start")
        for i in range(n):
            if not wait_for(lambda: laser.emitting(), 10):
                raise SystemExit(f"trip {i}: the laser never fired (state {sup.machine.state.label}); last faults: "
                                 + "; ".join(f"{f['cause']}: {f['detail']}" for f in sup.faults[-3:]))
            time.sleep(rng.uniform(0.0, 0.02))  # somewhere inside the 40 ms tile
            kind = "estop" if i % 5 == 4 else "door_open"
            kinds["estop" if kind == "estop" else "door"] += 1
            n_faults = len(sup.faults)
            onset = enclosure.faults.inject(kind)
            want = State.ABORTED if kind == "estop" else State.SUSPENDED
            if not cell.wait(lambda s: s == want, 5):
                raise SystemExit(f"trip {i}: state {sup.machine.state.label}")
            shot = laser.shots[-1]
            wait_for(lambda: shot.end is not None or not laser.emitting(), 1)
            f = sup.faults[n_faults]
            rec["detect_off"].append(f["t_emission_off"] - f["t_detected"])
            rec["detect_stop"].append(f["t_robot_stop"] - f["t_detected"])
            rec["onset_detect"].append(f["t_detected"] - onset)
            rec["onset_off_cmd"].append(min(t for t in laser.off_commands if t >= onset) - onset)
            rec["onset_stop_cmd"].append(min(t for t in robot.stop_commands if t >= onset) - onset)
            if shot.end is not None and shot.start < onset:
                rec["onset_beam_off"].append(shot.end - onset)
            enclosure.faults.clear(kind)
            for t in cell.journal.tiles(sup.job.id):
                if t.state == "in_doubt":
                    cell.command("decide", tile=t.seq, decision="skip")
            cmds = ["clear", "reset", "start"] if kind == "estop" else ["unsuspend"]
            for c in cmds:
                deadline = time.monotonic() + 2
                while not sup.run_command(c)["ok"] and time.monotonic() < deadline:
                    time.sleep(0.002)
                cell.wait(lambda s: s not in (State.CLEARING, State.RESETTING, State.UNSUSPENDING), 5)
        # baseline: the raw calls that make up the emission-off and robot-stop commands
        t_off, t_stop = [], []
        for _ in range(2000):
            t0 = time.perf_counter()
            sup.devices.laser.emission_off()
            t_off.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            sup.devices.robot.stop()
            t_stop.append(time.perf_counter() - t0)
    print(f"\nTrips: {n} ({kinds['door']} door, {kinds['estop']} e-stop) while firing; monitor at {rate:g} Hz, "
          f"fakes in-process, hardwired chain bypassed")
    res = {"trips": n, "rate_hz": rate, "kinds": kinds}
    res["trip_to_emission_off_command"] = row("trip -> emission-off command", rec["detect_off"], 10)
    res["trip_to_robot_stop_command"] = row("trip -> robot-stop command", rec["detect_stop"], 25)
    res["onset_to_detection"] = row("fault onset -> detection (sampling)", rec["onset_detect"])
    res["onset_to_emission_off_command_at_fake"] = row("fault onset -> emission-off at the fake", rec["onset_off_cmd"])
    res["onset_to_robot_stop_command_at_fake"] = row("fault onset -> robot stop at the fake", rec["onset_stop_cmd"])
    res["onset_to_beam_off"] = row("fault onset -> beam really off", rec["onset_beam_off"])
    res["baseline_emission_off_call"] = row("baseline: one emission_off() call", t_off)
    res["baseline_robot_stop_call"] = row("baseline: one robot stop() call", t_stop)
    return res


# --- 2. overhead per tile ---------------------------------------------------------------------------------
def fsync_baseline(folder: Path, n: int = 300) -> list[float]:
    import os

    path = folder / "fsync-probe"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o600)
    ts = []
    try:
        for _ in range(n):
            os.write(fd, b"x" * 4096)
            t = time.perf_counter()
            os.fsync(fd)
            ts.append(time.perf_counter() - t)
    finally:
        os.close(fd)
        os.unlink(path)
    return ts


def bench_overhead(n_tiles: int, rate: float, out: Path) -> dict:
    cols = 100
    rows = max(1, (n_tiles + cols - 1) // cols)
    plan_obj = grid_plan(rows, cols, tile_size=0.005, overlap=0.0)
    plan_obj = type(plan_obj)(**{**plan_obj.__dict__, "tiles": plan_obj.tiles[:n_tiles]})
    plan_path = plan_obj.save(out / "overhead-plan.json")
    overrides = ["camera.width=320", "camera.height=240", "sim.time_scale=0", f"interlocks.rate={rate:g}",
                 "devices.distance_sensors='none://'"]  # a synthetic plan: nowhere near the simulated part
    loaded = load_config(REPO / "config" / "sim.toml", overrides)
    t0 = time.perf_counter()
    with SimCell(loaded, out / "overhead") as cell:
        sup = cell.supervisor
        cell.command("reset")
        cell.wait(lambda s: s == State.IDLE, 5)
        cell.command("load", job={"name": "overhead bench", "plan": str(plan_path)})
        cell.command("start")
        if not cell.wait(lambda s: s == State.COMPLETE, 3600):
            raise SystemExit(f"the job did not complete: {sup.machine.state.label}")
        tile_s = list(sup.job.tile_seconds)
        phase = dict(sup.job.phase_times)
        counts = cell.journal.tile_counts(sup.job.id)
    wall = time.perf_counter() - t0
    assert counts == {"done": n_tiles}, counts

    # baseline a: the journal writes of one tile alone, same syncs, same journal size
    j = Journal(out / "baseline-journal.sqlite")
    job = j.create_job("bench", "baseline", {})
    j.store_plan(job, plan_obj.to_json(), [(t.id, t.pass_) for t in plan_obj.tiles])
    journal_s = []
    for seq in range(n_tiles):
        t = time.perf_counter()
        j.tile(job, seq, "moving")
        j.tile(job, seq, "settled")
        j.tile(job, seq, "firing", f"tile #{seq} firing")
        j.tile(job, seq, "done", f"tile #{seq} done")
        journal_s.append(time.perf_counter() - t)
    j.close()

    # baseline b: the fake device calls of one tile alone
    from cellctl.runtime.supervisor import Devices
    from drivers.registry import DriverContext

    ctx = DriverContext(loaded.base_dir)
    d = Devices(loaded.config, ctx)
    d.connect()
    d.enclosure.write_heartbeat()
    d.enclosure.lock_door(True)
    d.enclosure.set_laser_permit(True)
    device_s = []
    for k, tile in enumerate(plan_obj.tiles):
        if k % 100 == 0:
            d.enclosure.write_heartbeat()  # the monitor's job in the real run; not timed here
        t = time.perf_counter()
        d.robot.check_reachable(tile.pose)
        d.robot.read_state()
        d.robot.move_linear(tile.pose, 0.25, 1.2)
        d.robot.read_state()
        d.robot.read_state()
        d.laser.load_pattern(tile.pattern())
        d.laser_source.set_power(0.8)
        d.laser.read_state()
        d.robot.read_state()
        d.laser_source.emission_on()
        d.laser.arm()
        d.laser.fire()
        d.laser.read_state()
        d.laser.emission_off()
        d.laser_source.emission_off()
        device_s.append(time.perf_counter() - t)
    d.close()

    print(f"\nOverhead per tile: {n_tiles} tiles on zero-time fakes, journal in {out}, monitor at {rate:g} Hz; "
          f"whole job {wall:.1f} s, tiles phase {phase.get('tiles', 0):.1f} s")
    res = {"tiles": n_tiles, "rate_hz": rate, "journal_dir": str(out), "wall_s": round(wall, 2),
           "tiles_phase_s": round(phase.get("tiles", 0), 2)}
    res["baseline_fsync"] = row("baseline: one fsync() in this folder", fsync_baseline(out))
    res["supervisor_per_tile"] = row("supervisor, per tile (all of it)", tile_s, 5)
    res["baseline_journal_per_tile"] = row("baseline: the 4 journal writes alone", journal_s)
    res["baseline_devices_per_tile"] = row("baseline: the 15 fake device calls alone", device_s)
    base = statistics.median(journal_s) + statistics.median(device_s)
    sup50 = statistics.median(tile_s)
    res["ratio_p50"] = round(sup50 / base, 2)
    res["supervisor_own_p50_ms"] = round((sup50 - base) * 1000, 3)
    print(f"  supervisor p50 / (journal p50 + devices p50) = {res['ratio_p50']:.2f}; "
          f"the supervisor's own share at p50: {res['supervisor_own_p50_ms']:.3f} ms per tile")
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trips", type=int, default=300)
    ap.add_argument("--tiles", type=int, default=10000)
    ap.add_argument("--rate", type=float, default=100.0, help="interlock monitor rate, Hz (config default 100)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--dir", type=Path, default=None, help="where journals go (default: a temporary folder)")
    ap.add_argument("--no-ram", dest="ram", action="store_false",
                    help="skip the second overhead run with the journal in /dev/shm")
    args = ap.parse_args(argv)
    from cellctl.runtime import log

    log.configure("error", "console")
    out = Path(args.dir or tempfile.mkdtemp(prefix="cellctl-bench-"))
    out.mkdir(parents=True, exist_ok=True)
    results = {"python": sys.version.split()[0]}
    if args.trips:
        results["trips"] = bench_trips(args.trips, args.rate, out)
    if args.tiles:
        results["overhead"] = bench_overhead(args.tiles, args.rate, out)
        ram = Path("/dev/shm")
        if args.ram and ram.is_dir():  # the same in RAM: what is left when a sync costs nothing
            ram_dir = Path(tempfile.mkdtemp(prefix="cellctl-bench-", dir=ram))
            try:
                results["overhead_ram"] = bench_overhead(args.tiles, args.rate, ram_dir)
            finally:
                import shutil

                shutil.rmtree(ram_dir, ignore_errors=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
