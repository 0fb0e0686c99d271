"""The supervisor on the all-fake cell: whole jobs, hold/unhold, trips, refusals."""


import pytest

from cellctl.core.vocab import State
from cellctl.sim.cell import run_job
from fakes.testing import monitor_turns, wait_for


@pytest.fixture
def sim_cell(sim_cell):
    """The simulated cell with the real cell's staleness limit (0.1 s, config/cell.example.toml;
    config/sim.toml allows 0.3 s for simulators sharing the cores): these tests reason about the
    supervisor's timing on a real cell."""
    return lambda *overrides, **kw: sim_cell("interlocks.stale_after=0.1", *overrides, **kw)


def test_whole_job_on_fakes(sim_cell):
    with sim_cell() as cell:
        final = run_job(cell, timeout=120)
        assert final == State.COMPLETE
        sup = cell.supervisor
        counts = cell.journal.tile_counts(sup.job.id)
        assert counts == {"done": len(sup.job.plan.tiles)}
        laser = cell.world().devices["laser"]
        assert len(laser.fired) == len(sup.job.plan.tiles)
        assert not laser.emitting()
        assert cell.journal.job(sup.job.id).status == "complete"
        for name in ("plan.json", "plan.png", "plan_3d.png", "plan.script"):
            assert (cell.out_dir / name).stat().st_size > 0
        kinds = {e.kind for e in cell.journal.events(sup.job.id)}
        assert {"job", "phase", "plan", "tile", "state", "command"} <= kinds
        # the flat part one view sees well asks for no further view
        assert not [e for e in cell.journal.events(sup.job.id) if e.kind == "scan" and "further" in e.message]


def test_job_held_and_unheld(sim_cell):
    with sim_cell("sim.time_scale=0.002") as cell:
        sup = cell.supervisor
        cell.command("reset")
        assert cell.wait(lambda s: s == State.IDLE, 10)
        cell.command("load", job={"name": "hold test"})
        cell.command("start")
        assert wait_for(lambda: sup.progress().get("tile", 0) >= 3, 60)
        cell.command("hold")
        assert cell.wait(lambda s: s == State.HELD, 10)
        held_at = sup.progress()["tile"]
        laser = cell.world().devices["laser"]
        assert not laser.emitting()
        monitor_turns(sup.monitor, 80)
        assert sup.progress()["tile"] == held_at, "no tile may be fired while held"
        assert cell.journal.tile_counts(sup.job.id).get("in_doubt", 0) == 0, "hold finishes the tile in progress"
        reply = sup.run_command("start")
        assert not reply["ok"] and reply["error"] == "Start refused: state is Held"
        cell.command("unhold")
        assert cell.wait(lambda s: s == State.COMPLETE, 120)
        assert cell.journal.tile_counts(sup.job.id) == {"done": len(sup.job.plan.tiles)}


def test_door_opened_mid_job_suspends_then_resumes(sim_cell):
    with sim_cell("sim.time_scale=0.002") as cell:
        sup = cell.supervisor
        world = cell.world()
        cell.command("reset")
        cell.wait(lambda s: s == State.IDLE, 10)
        cell.command("load", job={"name": "door"})
        cell.command("start")
        assert wait_for(lambda: sup.progress().get("tile", 0) >= 2, 60)
        world.inject("door_open")
        assert cell.wait(lambda s: s == State.SUSPENDED, 5)
        assert not world.devices["laser"].emitting()
        assert sup.faults and sup.faults[-1]["cause"] in ("door_closed", "door_locked")
        assert sup.faults[-1]["to_emission_off_s"] < 0.05
        refused = sup.run_command("unsuspend")
        assert not refused["ok"] and "door_closed" in refused["error"]
        world.devices["enclosure"].faults.clear("door_open")
        monitor_turns(sup.monitor, 20)
        for t in cell.journal.tiles(sup.job.id):
            if t.state == "in_doubt":
                cell.command("decide", tile=t.seq, decision="skip")
        cell.command("unsuspend")
        assert cell.wait(lambda s: s == State.COMPLETE, 120)
        counts = cell.journal.tile_counts(sup.job.id)
        assert counts.get("done", 0) + counts.get("skipped", 0) == len(sup.job.plan.tiles)


def test_estop_aborts_and_needs_clear_then_reset(sim_cell):
    with sim_cell("sim.time_scale=0.002") as cell:
        sup = cell.supervisor
        world = cell.world()
        cell.command("reset")
        cell.wait(lambda s: s == State.IDLE, 10)
        cell.command("load", job={"name": "estop"})
        cell.command("start")
        assert wait_for(lambda: sup.progress().get("tile", 0) >= 1, 60)
        world.inject("estop", duration=250)  # simulated seconds: 0.5 s real at this time scale
        assert cell.wait(lambda s: s == State.ABORTED, 5)
        assert not world.devices["laser"].emitting()
        assert sup.run_command("reset")["error"] == "Reset refused: state is Aborted"
        assert wait_for(lambda: not world.devices["enclosure"].faults.active("estop"), 5)
        cell.command("clear")
        assert cell.wait(lambda s: s == State.STOPPED, 5)
        cell.command("reset")
        assert cell.wait(lambda s: s == State.IDLE, 5)
        assert cell.journal.job(sup.job.id).status == "aborted"


def test_plan_over_fit_tolerance_is_refused_and_robot_never_moves_to_a_tile(sim_cell):
    with sim_cell("perception.fit_tolerance=0.00001", "perception.surface_model='poly3'") as cell:
        final = run_job(cell, timeout=60)
        sup = cell.supervisor
        assert final == State.STOPPED
        assert sup.job.phase == "rejected"
        assert cell.journal.job(sup.job.id).status == "rejected"
        assert cell.world().devices["laser"].fired == []
        assert cell.world().devices["robot"].moves == len(sup.config.camera.views)
        messages = [e.message for e in cell.journal.events(sup.job.id)]
        assert any("fit_tolerance" in m for m in messages)


def test_start_refused_without_job_and_with_door_open(sim_cell):
    with sim_cell() as cell:
        sup = cell.supervisor
        cell.command("reset")
        cell.wait(lambda s: s == State.IDLE, 10)
        assert sup.run_command("start")["error"] == "Start refused: no job loaded (load a job first)"
        cell.command("load", job={"name": "x"})
        cell.world().inject("door_open")
        assert wait_for(lambda: "door_closed" in sup.monitor.conditions, 5), "the monitor sees the door open"
        reply = sup.run_command("start")
        assert not reply["ok"] and "door_closed" in reply["error"]
        assert sup.machine.state == State.IDLE


def test_bad_commands_get_clear_errors(sim_cell):
    with sim_cell() as cell:
        sup = cell.supervisor
        assert "unknown command 'fire'" in sup.run_command("fire")["error"]
        assert "decide refused: no job loaded" == sup.run_command("decide", {"tile": 1, "decision": "skip"})["error"]
        assert "job.name" in sup.run_command("load", {"job": {"name": ""}})["error"]
        assert "Load refused: state is" not in sup.run_command("load", {"job": {"name": "ok"}}).get("error", "")
        assert sup.run_command("decide", {"tile": "x", "decision": "skip"})["error"].startswith("decide: 'tile'")


def test_a_part_one_view_does_not_see_gets_further_views_before_its_plan(sim_cell):
    """A leading edge seen from the front: its flanks are seen only at grazing incidence, so the
    planner worker asks for the views that see them; the cell takes those it can reach, and plans
    from all of them."""
    from cellctl.core.vocab import Event

    with sim_cell('sim.scene="leading_edge"', "camera.width=640", "camera.height=480") as cell:
        final = run_job(cell, timeout=240)
        job = cell.supervisor.job
        scans = [e for e in cell.journal.events(job.id) if e.kind == Event.SCAN]
        further = [e for e in scans if e.data and "further_view" in e.data and "captured" in e.message]
        assert further, [e.message for e in scans]
        assert final == State.COMPLETE, cell.supervisor.report()
        assert len(job.captures) == 1 + len(further)

