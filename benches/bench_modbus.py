"""Latencies of the real Modbus and serial drivers against the protocol simulators on loopback.

    .venv/bin/python benches/bench_modbus.py [--samples N] [--flips N] [--rate HZ] [--json]

Prints, in milliseconds (median, p99, max):
- interlock read: the round trip of one read_interlocks() over Modbus TCP;
- input flip seen: from an input flipping in the simulated PLC to the first reading that shows it,
  with readings at interlocks.rate as the interlock monitor takes them (half a period on average);
- trip to emission-off command: from the input flipping to the simulated scan head executing the
  stop command that the monitor sends when it sees the trip (target p99 < 25 ms at 100 Hz);
- serial read_state: the laser source's status, set-point and output power (three exchanges) over the pty.
Figures only: nothing here asserts a time, and the tests do not run it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fakes.protocol_cell import ProtocolCell, protocol_config, ready_for_laser


def summary(ms: list[float]) -> dict[str, float]:
    s = sorted(ms)
    p99 = s[min(len(s) - 1, int(round(0.99 * (len(s) - 1))))]
    return {"n": len(s), "median": statistics.median(s), "p99": p99, "max": s[-1]}


def interlock_rtt(cell: ProtocolCell, samples: int) -> list[float]:
    for _ in range(50):
        cell.enclosure.read_interlocks()
    out = []
    for _ in range(samples):
        t0 = time.perf_counter()
        cell.enclosure.read_interlocks()
        out.append((time.perf_counter() - t0) * 1000)
    return out


class Monitor:
    """The interlock monitor's loop in miniature: read at a fixed rate, stop the laser on a trip."""

    def __init__(self, cell: ProtocolCell, rate: float, trip_action: bool) -> None:
        self.cell, self.period, self.trip_action = cell, 1.0 / rate, trip_action
        self.first_bad: float | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-monitor")

    def __enter__(self) -> "Monitor":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def arm(self) -> None:
        self.first_bad = None

    def _run(self) -> None:
        next_at = time.monotonic()
        while not self._stop.is_set():
            reading = self.cell.enclosure.read_interlocks()
            if not reading.inputs["door_closed"] and self.first_bad is None:
                self.first_bad = reading.timestamp
                if self.trip_action:
                    self.cell.laser.emission_off()
            next_at += self.period
            delay = next_at - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_at = time.monotonic()


def flips(cell: ProtocolCell, rate: float, n: int, trip_action: bool) -> list[float]:
    sim = cell.plc_sim
    out = []
    with Monitor(cell, rate, trip_action) as mon:
        for _ in range(n):
            sim.faults.clear()
            time.sleep(0.02 + random.random() / rate)  # a random phase against the monitor's period
            mon.arm()
            stops_before = len(sim.scanhead.commands)
            sim.inject("door_open")
            flipped = sim.faults.since("door_open")
            deadline = time.monotonic() + 2.0
            if trip_action:
                while len(sim.scanhead.commands) == stops_before and time.monotonic() < deadline:
                    time.sleep(0.0005)
                t_end, name = sim.scanhead.commands[-1]
                assert name == "stop", name
            else:
                while mon.first_bad is None and time.monotonic() < deadline:
                    time.sleep(0.0005)
                t_end = mon.first_bad
            out.append((t_end - flipped) * 1000)
    sim.faults.clear()
    return out


def serial_rtt(cell: ProtocolCell, samples: int) -> list[float]:
    out = []
    for _ in range(samples):
        t0 = time.perf_counter()
        cell.laser_source.read_state()
        out.append((time.perf_counter() - t0) * 1000)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--samples", type=int, default=2000, help="interlock reads timed (default 2000)")
    p.add_argument("--flips", type=int, default=200, help="input flips timed, each way (default 200)")
    p.add_argument("--rate", type=float, default=None, help="monitor readings per second (default interlocks.rate)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = p.parse_args()

    from cellctl.runtime.log import configure

    configure("warning")
    with tempfile.TemporaryDirectory() as tmp:
        config = protocol_config(Path(tmp) / "laser")
        rate = args.rate or config.interlocks.rate
        with ProtocolCell(config) as cell:
            ready_for_laser(cell)
            results = {
                "interlock read": summary(interlock_rtt(cell, args.samples)),
                "input flip seen": summary(flips(cell, rate, args.flips, trip_action=False)),
                "trip to emission-off command": summary(flips(cell, rate, args.flips, trip_action=True)),
                "serial read_state (3 lines)": summary(serial_rtt(cell, min(args.samples, 500))),
            }
    import pymodbus

    env = {"python": platform.python_version(), "pymodbus": pymodbus.__version__, "cpus": os.cpu_count(),
           "machine": platform.machine(), "monitor_rate_hz": rate}
    if args.json:
        print(json.dumps({"env": env, "ms": results}, indent=2))
        return 0
    print(f"# loopback, python {env['python']}, pymodbus {env['pymodbus']}, {env['cpus']} CPUs, monitor at {rate:g} Hz")
    print(f"{'milliseconds':32s} {'n':>6s} {'median':>8s} {'p99':>8s} {'max':>8s}")
    for name, r in results.items():
        print(f"{name:32s} {r['n']:6d} {r['median']:8.3f} {r['p99']:8.3f} {r['max']:8.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
