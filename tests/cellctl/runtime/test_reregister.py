"""A part re-clamped in the middle of a job: rescanned, registered to the job's plan, the tiles not
yet done moved with it; done tiles stay done, and every remaining tile lands where it belongs."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.core import geometry
from cellctl.core.vocab import Phase, Refusal, State
from fakes.fixture import Fixture
from fakes.testing import wait_for


@pytest.mark.timeout(600)
def test_a_reclamped_part_is_found_and_the_remaining_tiles_follow_it(sim_cell):
    # 640x480: at 320x240 the outline is too coarse for the registration's 0.8 mm gate (refused by name)
    with sim_cell("camera.width=640", "camera.height=480", "sim.time_scale=0.005", "plan.approval=operator") as cell:
        sup, world = cell.supervisor, cell.world()
        cell.command("reset")
        assert cell.wait(lambda s: s == State.IDLE, 10)
        cell.command("load", job={"name": "reclamp"})
        cell.command("start")
        assert wait_for(lambda: sup.job.phase == Phase.APPROVAL, 120)
        plan0 = sup.job.plan
        cell.command("approve")
        assert wait_for(lambda: sup.progress()["tile"] >= 4, 60)
        cell.command("hold")
        assert cell.wait(lambda s: s == State.HELD, 10)
        done_before = sum(1 for t in cell.journal.tiles(sup.job.id) if t.state == "done")
        # overnight: the part off the fixture and clamped again, 10 mm and 3 degrees from where it was
        T_part_moved = geometry.pose_to_matrix([0.006, -0.008, 0.0, 0.0, 0.0, np.radians(3.0)])
        T_base_part = world.scene.T_base_part
        Fixture.of(world).reclamp(T_part_moved)
        motion = T_base_part @ T_part_moved @ geometry.invert(T_base_part)
        assert sup.run_command("reregister", {}, operator="ola")["ok"]
        shots_before = len(world.devices["laser"].shots)
        cell.command("unhold")
        assert cell.wait(lambda s: s == State.COMPLETE, 180), (sup.faults, sup.job.phase)
        assert cell.journal.tile_counts(sup.job.id) == {"done": len(plan0.tiles)}
        shots = world.devices["laser"].shots[shots_before:]
        remaining = [t for t in plan0.tiles][done_before:]
        assert len(shots) == len(remaining)
        errors = []
        for shot, tile in zip(shots, remaining, strict=True):
            want = motion @ geometry.pose_to_matrix(tile.pose)
            errors.append(np.linalg.norm(np.asarray(shot.pose[:3]) - want[:3, 3]))
        assert max(errors) < 0.0005, max(errors)
        plan_events = [e for e in cell.journal.events(sup.job.id) if e.kind == "plan" and "re-registered" in e.message]
        assert plan_events and abs(plan_events[0].data["reregistration"]["turned_deg"] - 3.0) < 0.2


def test_reregister_needs_a_job_with_a_plan(sim_cell):
    with sim_cell() as cell:
        reply = cell.supervisor.run_command("reregister", {})
        assert not reply["ok"] and reply["code"] in (Refusal.NO_JOB, Refusal.STATE)
