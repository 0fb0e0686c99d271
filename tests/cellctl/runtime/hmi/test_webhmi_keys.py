"""What the server adds for the web HMI (docs/hmi.md): the interlocks publication on every change,
and each tile's state in a job's journal reply."""

from cellctl.core.vocab import State
from cellctl.runtime.hmi.client import Publications
from cellctl.runtime.hmi.keys import CellKeys

K = CellKeys("sim-1")


def test_interlock_inputs_are_published_when_they_change(hmi_cell, client):
    with hmi_cell("hmi.progress_rate=20") as (cell, server, ep), client(ep) as c:
        seen = Publications()
        c.subscribe(K.interlocks, lambda m: seen("interlocks", m))
        assert c.status("sim-1")[0]["interlocks"]["door_closed"] is True  # before: read by status
        cell.world().inject("door_open")
        opened = seen.wait(lambda k, m: m["interlocks"]["door_closed"] is False, 10)
        assert opened["cell"] == "sim-1" and "laser_enable" in opened
        cell.world().devices["enclosure"].faults.clear("door_open")
        seen.wait(lambda k, m: m["interlocks"]["door_closed"] is True and m["ts"] > opened["ts"], 10)
        seen.drain()
        before = len(seen.seen)
        cell.supervisor.machine.wait_for(lambda s: False, 0.5)  # 10 ticks at 20 Hz, nothing changes
        assert len(seen.drain()) <= 1 and len(seen.seen) - before <= 1, "published on change, not on every tick"


def test_a_jobs_journal_reply_carries_every_tiles_state(hmi_cell, client):
    with hmi_cell("sim.time_scale=0") as (cell, server, ep), client(ep, timeout=10.0) as c:
        sup = cell.supervisor
        assert c.command("sim-1", "reset", operator="anna")["ok"]
        assert cell.wait(lambda s: s == State.IDLE, 5)
        job = c.command("sim-1", "load", {"job": {"name": "panel", "work_order": "WO-1"}}, "anna")["job"]
        assert c.command("sim-1", "start", operator="anna")["ok"]
        # whatever the end (a loaded machine can trip a stale reading), the reply says what the journal has
        assert cell.wait(lambda s: s in (State.COMPLETE, State.ABORTED), 100)
        reply = c.request(f"{K.journal_job(job)}?limit=1")
        rows = reply["tile_states"]
        tiles = cell.journal.tiles(job)
        assert rows == [[t.seq, t.tile_id, t.pass_, t.state, t.fired] for t in tiles] and len(rows) == len(sup.job.plan.tiles)
        assert any(r[3] == "done" for r in rows)
        assert [r[1] for r in rows] == [t.id for t in sup.job.plan.tiles], "in the plan's order"
        assert reply["job"]["spec"]["work_order"] == "WO-1"
