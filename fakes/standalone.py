"""What the protocol simulators share when `cellctl fake NAME` runs one in the foreground: the
common options, faults given on the command line, and running until SIGINT or SIGTERM."""

from __future__ import annotations

import argparse
import signal
import threading
from collections.abc import Callable, Sequence
from typing import Any

from cellctl.core.errors import ConfigError
from fakes.world import SimClock, SimWorld


def parser(prog: str, description: str, fault_kinds: Sequence[str]) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--config", "-c", default=None, help="cell config TOML (default: the simulated cell)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config key (repeatable)")
    p.add_argument("--time-scale", type=float, default=None, help="real seconds per simulated second (default: sim.time_scale)")
    p.add_argument("--fault", action="append", default=[], metavar="KIND[@AT[+DURATION]]",
                   help=f"inject a fault, times in simulated seconds; kinds: {', '.join(fault_kinds)}")
    return p


def cell(args: argparse.Namespace) -> tuple[Any, SimWorld]:
    """The config the options name and a simulated world at its (or the given) time scale."""
    from cellctl.runtime.config import load_config
    from cellctl.runtime.log import configure

    configure("info")
    config = load_config(args.config, args.overrides).config
    scale = config.sim.time_scale if args.time_scale is None else args.time_scale
    return config, SimWorld.build(config.sim, SimClock(scale))


def parse_fault(spec: str) -> tuple[str, float, float | None]:
    """``door_open@2+1.5`` -> ("door_open", 2.0, 1.5): from 2 s on, for 1.5 s (simulated seconds)."""
    kind, _, when = spec.partition("@")
    at_text, _, dur_text = when.partition("+")
    try:
        return kind, float(at_text or 0.0), float(dur_text) if dur_text else None
    except ValueError:
        raise ConfigError(f"--fault {spec!r}: expected KIND[@AT[+DURATION]] with times in seconds") from None


def serve(sim: Any, args: argparse.Namespace, banner: Callable[[], list[str]]) -> int:
    """Inject the command line's faults, start ``sim``, print where it is, stop it on a signal."""
    for spec in args.fault:
        kind, at, duration = parse_fault(spec)
        sim.inject(kind, at=at, duration=duration)
    done = threading.Event()
    previous = {s: signal.signal(s, lambda *_: done.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        sim.start()
        for line in banner():
            print(line, flush=True)
        while not done.wait(0.2):
            pass
    finally:
        sim.stop()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0
