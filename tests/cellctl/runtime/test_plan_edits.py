"""Operator edits of a plan waiting for approval: tiles left out, keep-out zones added (the job
plans again), revisions that keep an operator from approving a plan they did not see."""

from __future__ import annotations

import numpy as np

from cellctl.core.vocab import Phase, Refusal, State
from fakes.testing import wait_for


def at_approval(cell, **job):
    sup = cell.supervisor
    cell.command("reset")
    assert cell.wait(lambda s: s == State.IDLE, 10)
    cell.command("load", job={"name": "edits", **job})
    cell.command("start")
    assert wait_for(lambda: sup.job.phase == Phase.APPROVAL and not sup.job.replan
                    or sup.machine.state in (State.STOPPED, State.ABORTED), 120)
    assert sup.job.phase == Phase.APPROVAL, sup.faults
    return sup


def test_excluded_tiles_never_fire_and_a_stale_approval_is_refused(sim_cell):
    with sim_cell("plan.approval=operator") as cell:
        sup = at_approval(cell)
        before = sup.job.plan
        left_out = before.tiles[1]
        refused = sup.run_command("exclude", {"tiles": [2], "revision": 5}, operator="anna")
        assert not refused["ok"] and refused["code"] == Refusal.STATE and "revision" in refused["error"]
        reply = sup.run_command("exclude", {"tiles": [2], "revision": 0}, operator="anna")
        assert reply["ok"], reply
        assert sup.status()["plan_revision"] == 1
        plan = sup.job.plan
        assert len(plan.tiles) == len(before.tiles) - 1 and left_out.id not in {t.id for t in plan.tiles}
        assert any(r.id == left_out.id and "excluded by anna" in r.reason for r in plan.rejected)
        stale = sup.run_command("approve", {"revision": 0}, operator="anna")
        assert not stale["ok"] and "changed since revision 0" in stale["error"]
        assert sup.run_command("approve", {"revision": 1}, operator="anna")["ok"]
        assert cell.wait(lambda s: s == State.COMPLETE, 120)
        shots = cell.world().devices["laser"].shots
        assert len(shots) == len(plan.tiles)
        assert all(np.linalg.norm(np.subtract(s.pose[:3], left_out.pose[:3])) > 0.002 for s in shots)
        edits = [e for e in cell.journal.events(sup.job.id) if e.kind == "plan_edit"]
        assert edits and edits[0].data["operator"] == "anna" and edits[0].data["excluded"] == [left_out.id]


def test_a_keepout_added_at_approval_is_planned_around(sim_cell):
    with sim_cell("plan.approval=operator") as cell:
        sup = at_approval(cell)
        n0 = len(sup.job.plan.tiles)
        centre = np.mean([t.waypoint for t in sup.job.plan.tiles], axis=0)
        square = [list(centre + d) for d in ([-0.02, -0.02, 0], [0.02, -0.02, 0], [0.02, 0.02, 0], [-0.02, 0.02, 0])]
        reply = sup.run_command("keepout", {"add": [{"frame": "base", "points": square}]}, operator="bo")
        assert reply["ok"], reply
        assert wait_for(lambda: sup.job.revision == 1 and sup.job.phase == Phase.APPROVAL, 120)
        plan = sup.job.plan
        assert len(plan.keepouts) == 1 and sup.status()["keepouts"] == [{"frame": "base", "points": square}]
        assert len(plan.tiles) != n0 or any(t.clip for t in plan.tiles), "the zone changed the tiles"
        assert sup.run_command("approve", {"revision": 1})["ok"]
        assert cell.wait(lambda s: s == State.COMPLETE, 120)


def test_edits_are_refused_outside_approval(sim_cell):
    with sim_cell() as cell:
        sup = cell.supervisor
        for name, args in (("exclude", {"tiles": [1]}), ("keepout", {"add": []}), ("replan", {})):
            reply = sup.run_command(name, args)
            assert not reply["ok"] and reply["code"] == Refusal.STATE and "no plan is waiting" in reply["error"]
