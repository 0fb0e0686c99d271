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
from cellctl.core.errors import CellError
from cellctl.journal import Journal
from cellctl.machine import State
from cellctl.supervisor import Supervisor

_log = log.get(__name__)

FINAL = (State.COMPLETE, State.STOPPED, State.ABORTED)


class SimCell:
    """The simulated cell around one supervisor: protocol servers, devices, journal."""

    def __init__(self, loaded: LoadedConfig, out_dir: Path, journal_path: Path | None = None):
        self.loaded = loaded
        self.out_dir = out_dir
        out_dir.mkdir(parents=True, exist_ok=True)
        self.journal = Journal(journal_path or out_dir / "journal.sqlite")
        self.shared: dict[str, Any] = {}
        self.supervisor = Supervisor(loaded, self.journal, out_dir=out_dir, flat_out=True,
                                     time_scale=loaded.config.sim.time_scale, shared=self.shared)
        self.servers: list[Any] = []

    def world(self):
        return importlib.import_module("fakes.world").SimWorld.of(self.supervisor.ctx)

    def __enter__(self) -> "SimCell":
        try:
            self.servers = start_servers(self.supervisor)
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


def start_servers(supervisor: Supervisor) -> list[Any]:
    """Start the protocol simulators the config lists under ``sim.servers``, in the supervisor's
    simulated world, so its real drivers talk to them (`cellctl sim` and `cellctl run`)."""
    if not supervisor.config.sim.servers:
        return []
    world = importlib.import_module("fakes.world").SimWorld.of(supervisor.ctx, supervisor.config.sim)
    return importlib.import_module("fakes.servers").start_servers(supervisor.config, world)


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
