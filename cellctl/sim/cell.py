"""`cellctl sim`: one whole job on the simulated cell, with a progress bar, a summary and files.

The simulated devices are reached through their driver URLs like any other; protocol simulators
the config lists under ``sim.servers`` are started here first, so the real drivers talk to them.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from cellctl.core.errors import CellError
from cellctl.core.vocab import Phase, State
from cellctl.runtime import log
from cellctl.runtime.config import LoadedConfig
from cellctl.runtime.journal import Journal
from cellctl.runtime.supervisor import Supervisor
from cellctl.sim.parts import SimulatedParts

_log = log.get(__name__)

FINAL = (State.COMPLETE, State.STOPPED, State.ABORTED)


class SimCell:
    """The simulated cell around one supervisor: its world and clock, protocol servers, journal."""

    def __init__(self, loaded: LoadedConfig, out_dir: Path, journal_path: Path | None = None):
        """Starts the protocol simulators the config lists (each where it is free) and points the
        drivers at them: ``self.loaded`` is the config as run, with those device URLs."""
        self.out_dir = out_dir
        out_dir.mkdir(parents=True, exist_ok=True)
        self.parts = SimulatedParts(loaded)
        self.loaded = self.parts.start(loaded)  # the simulators first, each where it is free
        try:
            self.journal = Journal(journal_path or out_dir / "journal.sqlite")
            try:
                self.supervisor = Supervisor(self.loaded, self.journal, out_dir=out_dir, flat_out=True,
                                             clock=self.parts.clock, shared=self.parts.shared)
            except BaseException:
                self.journal.close()
                raise
        except BaseException:
            self.parts.stop()
            raise

    def world(self):
        return self.parts.world

    def __enter__(self) -> SimCell:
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
            self.parts.stop()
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
        if sup.job and sup.job.phase == Phase.APPROVAL and not sup.job.approved:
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
