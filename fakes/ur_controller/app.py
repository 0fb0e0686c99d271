"""Running one emulated controller: in a child process for ``URControllerEmulator`` (a control
channel of JSON lines on stdin/stdout), or in the foreground for ``cellctl fake robot``."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cellctl.runtime import log as cellctl_log
from fakes.ur_controller.model import Controller, Settings
from fakes.ur_controller.servers import Loop

if TYPE_CHECKING:
    from cellctl.runtime.config import CellConfig


def settings_from_config(config: "CellConfig", **overrides: Any) -> Settings:
    """The emulator of the cell ``config`` describes: its time scale, and safety planes that match
    the cell's workspace limits (an assumption about how the real robot is commissioned)."""
    base: dict[str, Any] = {
        "time_scale": config.sim.time_scale,
        "safety_box_min": tuple(config.limits.workspace_min),
        "safety_box_max": tuple(config.limits.workspace_max),
    }
    analog = analog_settings(config)
    if analog is not None:
        base["analog"] = analog
    base.update(overrides)
    return Settings(**base)


def analog_settings(config: "CellConfig") -> dict[str, Any] | None:
    """The distance sensors on the emulated controller's analog inputs, when the cell reads them
    over RTDE (``devices.distance_sensors = "rtde://..."``): geometry, signal mapping, the scene."""
    from drivers.registry import parse_url

    section = config.distance_sensors
    if not section.sensors or parse_url(config.devices.distance_sensors).scheme != "rtde":
        return None
    from drivers.rtde_distance import RTDEDistanceOptions
    from fakes.scenes import make_scene

    options = RTDEDistanceOptions.model_validate(config.driver.get("distance_sensors", {}))
    sensors = []
    for sensor, ch in zip(section.sensors, options.channels):
        sensors.append({"input": ch.input, "position": list(sensor.position), "direction": list(sensor.direction),
                        "signal_at_min": ch.signal_at_min, "signal_at_max": ch.signal_at_max,
                        "no_target": ch.signal(None, section.min_range, section.max_range)})
    scene = make_scene(config.sim.scene)
    return {"sensors": sensors, "min_range": section.min_range, "max_range": section.max_range,
            "scene": config.sim.scene, "T_base_part": scene.T_base_part.tolist(),
            "noise": config.sim.truth.distance_noise, "seed": config.sim.seed}


def serve_child(settings: Settings) -> int:
    """Child-process entry: bind, report ready (or the error) on stdout, serve until told to stop."""
    out = sys.stdout
    controller = Controller(settings)
    loop = Loop(controller, control_in=sys.stdin, control_out=out)
    try:
        loop.bind()
    except OSError as exc:
        out.write(json.dumps({"ready": False, "error": f"cannot listen on {settings.host}: {exc}"}) + "\n")
        out.flush()
        return 1
    out.write(json.dumps({"ready": True, "host": settings.host}) + "\n")
    out.flush()
    try:
        loop.run()
    finally:
        loop.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="cellctl fake robot",
        description="Emulated UR controller (RTDE 30004, dashboard 29999, script ports 30001-30003) "
        "that the real ur-rtde client connects to. Runs until SIGINT or SIGTERM.",
    )
    parser.add_argument("--config", "-c", type=Path, default=None, help="cell config (default: the simulated cell)")
    parser.add_argument("--host", default=None,
                        help="address to listen on (default 127.0.0.1); auto: a free loopback address 127.0.0.x")
    parser.add_argument("--arm", choices=["UR10e", "UR5e"], default=None)
    parser.add_argument("--rate", type=float, default=None, help="control and RTDE rate in Hz (default 500)")
    parser.add_argument("--time-scale", type=float, default=None, help="real s per simulated s (default: sim.time_scale)")
    parser.add_argument("--unlock-delay", type=float, default=None, help="simulated s before a protective stop may be unlocked")
    parser.add_argument("--log-level", choices=["debug", "info", "warning", "error"], default="info")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--settings", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    cellctl_log.configure(args.log_level, "auto", stream=sys.stderr)

    if args.child:
        return serve_child(Settings.from_json(json.loads(args.settings)))

    from cellctl.runtime.config import load_config

    loaded = load_config(args.config)
    overrides = {k: v for k, v in {
        "host": args.host or "127.0.0.1", "arm": args.arm, "rate": args.rate, "time_scale": args.time_scale,
        "unlock_delay": args.unlock_delay,
    }.items() if v is not None}
    settings = settings_from_config(loaded.config, **overrides)
    controller = Controller(settings)
    loop = Loop(controller)
    try:
        loop.bind()
    except OSError as exc:
        print(f"cellctl fake robot: cannot listen on {settings.host}: {exc}", file=sys.stderr)
        return 2
    stop = {"now": False}

    def _stop(signum: int, frame: Any) -> None:
        stop["now"] = True

    old = {sig: signal.signal(sig, _stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    print(f"emulated {settings.arm} controller on {settings.host} (ur-rtde://{settings.host}): RTDE {settings.rtde_port}, dashboard "
          f"{settings.dashboard_port}, scripts {', '.join(map(str, settings.script_ports))}; Ctrl-C stops", file=sys.stderr)
    try:
        loop.run(lambda: stop["now"])
    finally:
        loop.close()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    return 0
