"""`cellctl sim`: one whole job on the simulated cell, with a progress bar, a summary and files.

The simulated devices are reached through their driver URLs like any other; protocol simulators
the config lists under ``sim.servers`` are started here first, so the real drivers talk to them.
"""

from __future__ import annotations

import importlib
import json
import time
from pathlib import Path
from typing import Any

from cellctl import log
from cellctl.config import LoadedConfig
from cellctl.journal import Journal
from cellctl.machine import State
from cellctl.supervisor import Supervisor
from drivers.base import CellError

_log = log.get(__name__)

FINAL = (State.COMPLETE, State.STOPPED, State.ABORTED)


class SimCell:
    """The simulated cell around one supervisor: protocol servers, devices, journal."""

    def __init__(self, loaded: LoadedConfig, out_dir: Path, journal_path: Path | None = None):
        """Starts the protocol simulators the config lists (each where it is free) and points the
        drivers at them: ``self.loaded`` is the config as run, with those device URLs."""
        self.out_dir = out_dir
        out_dir.mkdir(parents=True, exist_ok=True)
        self.shared: dict[str, Any] = {}
        self.servers, self.loaded = start_simulators(loaded, self.shared)
        try:
            self.journal = Journal(journal_path or out_dir / "journal.sqlite")
            try:
                self.supervisor = Supervisor(self.loaded, self.journal, out_dir=out_dir, flat_out=True,
                                             time_scale=loaded.config.sim.time_scale, shared=self.shared)
            except BaseException:
                self.journal.close()
                raise
        except BaseException:
            stop_servers(self.servers)
            raise

    def world(self):
        return importlib.import_module("fakes.world").SimWorld.of(self.supervisor.ctx)

    def __enter__(self) -> "SimCell":
        try:
            self.supervisor.start()
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        try:
            self.supervisor.shutdown("simulation finished")
        finally:
            stop_servers(self.servers)
            self.servers = []
            self.journal.close()

    def __exit__(self, *exc) -> None:
        self.close()

    def command(self, name: str, **args) -> dict:
        reply = self.supervisor.run_command(name, args, operator="sim")
        if not reply["ok"]:
            raise CellError(reply["error"])
        return reply

    def wait(self, predicate, timeout: float) -> bool:
        return self.supervisor.wait_until(predicate, timeout)


def start_simulators(loaded: LoadedConfig, shared: dict[str, Any]) -> tuple[list[Any], LoadedConfig]:
    """Start the protocol simulators the config lists under ``sim.servers`` in the simulated world
    kept in ``shared`` (`cellctl sim` and `cellctl run`), before the drivers are opened. Each
    listens where it is free (the UR emulator on a loopback address 127.0.0.x of its own, see
    fakes/placement.py), so several simulated cells and test runs share one machine; returns them
    and the config with the device URLs that reach them, for the Supervisor (with the same
    ``shared``)."""
    if not loaded.config.sim.servers:
        return [], loaded
    from drivers.registry import DriverContext

    world = importlib.import_module("fakes.world").SimWorld.of(DriverContext(loaded.config, loaded.base_dir, shared))
    servers_mod = importlib.import_module("fakes.servers")
    servers = servers_mod.start_servers(loaded.config, world, place=True)
    try:
        urls = servers_mod.device_urls(servers)
        _log.info("simulators listening", **urls)
        return servers, with_device_urls(loaded, urls)
    except BaseException:
        servers_mod.stop_servers(servers)
        raise


def with_device_urls(loaded: LoadedConfig, urls: dict[str, str]) -> LoadedConfig:
    """``loaded`` with some ``devices`` URLs replaced (same schemes: the driver options stay valid)."""
    if not urls:
        return loaded
    config = loaded.config
    devices = config.devices.model_copy(update=urls)
    raw = {**loaded.raw, "devices": {**loaded.raw.get("devices", {}), **urls}}
    return LoadedConfig(config.model_copy(update={"devices": devices}), loaded.path, raw)


def stop_servers(servers: list[Any]) -> None:
    if servers:
        importlib.import_module("fakes.servers").stop_servers(servers)


def is_simulated(loaded: LoadedConfig) -> bool:
    """Whether any device is simulated: only then does ``sim.time_scale`` apply."""
    c = loaded.config
    return bool(c.sim.servers) or any(str(url).startswith("fake://") for url in c.devices.model_dump().values())


def run_job(cell: SimCell, captures: list[str] | None = None, name: str = "sim job", timeout: float = 600.0,
            on_progress=None, plan: str | None = None) -> State:
    """Reset, load, start, approve when asked; return the final state. ``plan``: a plan.json to
    execute instead of scanning."""
    sup = cell.supervisor
    if sup.machine.state in (State.STOPPED, State.COMPLETE):
        cell.command("reset")
    if not cell.wait(lambda s: s == State.IDLE, 10.0):
        raise CellError(f"cell did not reach Idle (state {sup.machine.state.label})")
    job: dict = {"name": name, "captures": captures or []}
    if plan:
        job["plan"] = str(plan)
    cell.command("load", job=job)
    cell.command("start")
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        state = sup.machine.state
        if state in FINAL:
            return state
        if sup.job and sup.job.phase == "approval" and not sup.job.approved:
            cell.command("approve")
        if on_progress:
            on_progress(sup.progress())
        cell.wait(lambda s, s0=state: s != s0, 0.1)
    raise CellError(f"job did not finish within {timeout:g} s (state {sup.machine.state.label})")


def write_report(cell: SimCell, final: State, wall_s: float) -> Path:
    report = cell.supervisor.report()
    report.update({"final_state": final.label, "wall_seconds": round(wall_s, 3),
                   "config": str(cell.loaded.path), "scene": cell.loaded.config.sim.scene,
                   "time_scale": cell.loaded.config.sim.time_scale})
    path = cell.out_dir / "report.json"
    path.write_text(json.dumps(report, indent=2, default=str))
    return path
