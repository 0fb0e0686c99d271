"""A real job's journal, made once per session by running one job on the simulated cell, for the
tests that read or tamper with a copy of it (the chain, the quality record)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def job_journal(tmp_path_factory) -> tuple[Path, str]:
    """(journal path, job id) of one whole job run with an operator hold, a work order and a part
    serial; copy the file before changing it."""
    from cellctl.core.vocab import State
    from cellctl.runtime.config import load_config
    from cellctl.sim.cell import SimCell
    from fakes.testing import wait_for

    sim_config_path = Path(__file__).resolve().parents[2] / "config" / "sim.toml"
    out = tmp_path_factory.mktemp("job")
    # as fast as it goes, with a staleness a machine shared with other work does not trip on
    fast = ["camera.width=320", "camera.height=240", "sim.time_scale=0", "interlocks.rate=50",
            "interlocks.stale_after=0.5"]
    loaded = load_config(sim_config_path, [*fast, "plan.approval='operator'"])
    with SimCell(loaded, out) as cell:
        sup = cell.supervisor
        sup.run_command("reset", {}, "anna")
        assert cell.wait(lambda s: s == State.IDLE, 10)
        reply = sup.run_command("load", {"job": {"name": "door panel", "work_order": "WO-4711",
                                                  "part_serial": "SN-0042", "notes": "left door, primer only"}}, "anna")
        assert reply["ok"], reply
        job = reply["job"]
        assert sup.run_command("start", {}, "anna")["ok"]
        assert wait_for(lambda: sup.job is not None and sup.job.phase == "approval", 120)
        assert sup.run_command("approve", {}, "bo")["ok"]
        assert cell.wait(lambda s: s in (State.COMPLETE, State.ABORTED, State.STOPPED), 120)
        assert sup.machine.state == State.COMPLETE
    return out / "journal.sqlite", job


@pytest.fixture
def journal_copy(job_journal, tmp_path) -> tuple[Path, str]:
    path, job = job_journal
    copy = tmp_path / "journal.sqlite"
    shutil.copy(path, copy)
    return copy, job
