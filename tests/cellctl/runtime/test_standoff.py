"""The standoff check in the tile loop: a part bumped after the scan never fires out of focus;
within the touch-up limits each tile is corrected and fires, beyond them the job holds."""

from __future__ import annotations

import numpy as np

from cellctl.core import geometry
from cellctl.core.vocab import Phase, State
from fakes.scenes import cast_rays
from fakes.testing import wait_for

SENSORS = ("devices.distance_sensors='fake://'", "sim.time_scale=0.002", "plan.approval=operator")


def scanned_job_at_approval(cell):
    sup = cell.supervisor
    cell.command("reset")
    assert cell.wait(lambda s: s == State.IDLE, 10)
    cell.command("load", job={"name": "standoff"})
    cell.command("start")
    assert wait_for(lambda: sup.job.phase == Phase.APPROVAL or sup.machine.state in (State.STOPPED, State.ABORTED, State.HELD), 120)
    assert sup.job.phase == Phase.APPROVAL, sup.faults
    return sup


def focus_errors(cell, plan):
    """For every shot (one per tile, in order), how far the true (moved) part is along the beam from
    where the plan put the surface under the tile's centre (focal length + its focus offset)."""
    world, laser = cell.world(), cell.world().devices["laser"]
    scene = world.scene
    errs = []
    for shot, tile in zip(laser.shots, plan.tiles, strict=True):
        T = geometry.pose_to_matrix(shot.pose)
        d, on_part = cast_rays(scene, T[:3, 3], T[:3, 2][None, :])
        assert on_part[0]
        errs.append(float(d[0]) - (plan.focal_length + tile.focus_offset))
    return np.array(errs)


def test_a_part_shifted_3mm_after_the_scan_holds_before_any_tile_fires(sim_cell):
    with sim_cell(*SENSORS, "sim.truth.part_shift=[0, 0, -0.003, 0, 0, 0]") as cell:
        sup = scanned_job_at_approval(cell)
        cell.world().inject("part_shifted")
        cell.command("approve")
        assert cell.wait(lambda s: s == State.HELD, 30)
        laser = cell.world().devices["laser"]
        assert not laser.shots, "not one tile fired out of focus"
        assert sup.faults[-1]["cause"] == "standoff" and "touch-up" in sup.faults[-1]["detail"] or \
            "standoff" in sup.faults[-1]["detail"]
        events = [e for e in cell.journal.events(sup.job.id) if e.kind == "standoff"]
        assert events and events[-1].data["refused"] and abs(events[-1].data["standoff_error_m"] - 0.003) < 0.0005


def test_a_part_shifted_1mm_is_corrected_tile_by_tile_and_fires_in_focus(sim_cell):
    with sim_cell(*SENSORS, "sim.truth.part_shift=[0, 0, -0.001, 0, 0, 0]") as cell:
        sup = scanned_job_at_approval(cell)
        cell.world().inject("part_shifted")
        cell.command("approve")
        assert cell.wait(lambda s: s == State.COMPLETE, 120), sup.faults
        plan = sup.job.plan
        errs = focus_errors(cell, plan)
        assert len(errs) == len(plan.tiles)
        assert np.max(np.abs(errs)) < 0.0003, "every tile fired with its focal point on the moved part"
        events = [e for e in cell.journal.events(sup.job.id) if e.kind == "standoff"]
        assert len(events) == len(plan.tiles) and all(e.data["corrected"] for e in events)
