"""A plan file gets every check a fresh plan gets, before any tile fires; the numbers plan.png
draws are the numbers `decide` takes; Start says why it has no job."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from cellctl.cli import main
from cellctl.core.vocab import State
from cellctl.planning.picture import tile_labels
from fakes.plans import grid_plan
from fakes.testing import wait_for

SLOW = "sim.time_scale=0.01"


def load(cell, plan_path, name="plan file"):
    if cell.supervisor.machine.state != State.IDLE:
        cell.command("reset")
    assert cell.wait(lambda s: s == State.IDLE, 5)
    return cell.supervisor.run_command("load", {"job": {"name": name, "plan": str(plan_path)}})


def test_the_number_on_the_picture_is_the_tile_decide_takes(sim_cell, tmp_path):
    plan = grid_plan(2, 3, passes=2)
    path = plan.save(tmp_path / "plan.json")
    labels = tile_labels(plan)
    picked = "r001c001"  # a tile in the second row, drawn "5/11"
    first, second = (int(n) for n in labels[picked].split("/"))
    with sim_cell(SLOW) as cell:
        sup = cell.supervisor
        assert load(cell, path)["ok"]
        cell.command("start")
        assert wait_for(lambda: sup.progress().get("tile", 0) >= 1, 10)
        cell.command("hold")
        assert cell.wait(lambda s: s == State.HELD, 5)
        cell.journal.tile(sup.job.id, second, "firing")  # as if the outcome of its second pass was lost
        cell.command("unhold")
        assert wait_for(lambda: sup.job.phase == "decisions", 5)
        rows = {t.seq: t for t in cell.journal.tiles(sup.job.id)}
        assert (rows[first].tile_id, rows[first].pass_) == (picked, 1)
        assert (rows[second].tile_id, rows[second].pass_, rows[second].state) == (picked, 2, "in_doubt")
        assert sup.status()["progress"]["in_doubt"] == 1
        reply = sup.run_command("decide", {"tile": second, "decision": "skip"})
        assert reply["ok"], reply
        assert cell.wait(lambda s: s == State.COMPLETE, 20)
        assert cell.journal.tile_state(sup.job.id, second) == "skipped"
        assert json.loads(path.read_text())["tiles"][second - 1]["number"] == second


def test_a_plan_for_another_cell_is_refused_at_load_naming_the_tile(sim_cell, tmp_path):
    plan = grid_plan(1, 3)
    far = replace(plan.tiles[1], pose=(5.0, 0.0, 0.3, 0.0, 3.14159, 0.0))
    bad = replace(plan, tiles=(plan.tiles[0], far, plan.tiles[2])).save(tmp_path / "far.json")
    other_focus = replace(plan, focal_length=0.3).save(tmp_path / "focus.json")
    with sim_cell() as cell:
        reply = load(cell, bad)
        assert not reply["ok"] and "tile #2 (r000c001, pass 1)" in reply["error"] and "workspace" in reply["error"]
        reply = load(cell, other_focus)
        assert not reply["ok"] and "focal length of 300.00 mm" in reply["error"]
        assert cell.supervisor.job is None, "nothing was loaded"


def test_an_unreachable_pose_is_refused_before_any_tile_fires(sim_cell, tmp_path):
    path = grid_plan(1, 4).save(tmp_path / "plan.json")
    with sim_cell() as cell:
        sup, world = cell.supervisor, cell.world()
        robot = world.devices["robot"]
        unreachable = grid_plan(1, 4).tiles[2].pose
        real = robot.check_reachable

        def reach(pose):
            if max(abs(a - b) for a, b in zip(pose, unreachable)) < 1e-6:
                return "beyond the arm's reach"
            return real(pose)

        robot.check_reachable = reach
        assert load(cell, path)["ok"], "the driver's reach check runs when the job starts, with the robot"
        cell.command("start")
        assert cell.wait(lambda s: s == State.STOPPED, 10)
        assert not world.devices["laser"].shots, "not one tile fired"
        assert "tile #3 (r000c002, pass 1): unreachable: beyond the arm's reach" in sup.job.rejected
        reply = sup.run_command("start")
        assert not reply["ok"] and f"job {sup.job.id}" in reply["error"] and "rejected" in reply["error"] \
            and "load a job again" in reply["error"]


@pytest.mark.parametrize("text, error", [
    ("{not json", "not valid JSON"),
    (json.dumps({"schema": "cellctl.plan/9", "units": "m", "frame": "base"}), "this cellctl reads 'cellctl.plan/1' and 'cellctl.plan/2'"),
])
def test_sim_refuses_a_broken_plan_file_on_the_console(tmp_path, capsys, text, error):
    path = tmp_path / "plan.json"
    path.write_text(text)
    assert main(["sim", "--plan", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0] and error in err[0]
    assert not (tmp_path / "out").exists(), "refused before anything ran"


def test_a_fault_on_a_tile_the_plan_lacks_is_refused_before_the_job(tmp_path, capsys):
    plan = grid_plan(2, 3).save(tmp_path / "plan.json")
    faults = tmp_path / "faults.toml"
    faults.write_text('[[fault]]\nkind = "door_open"\nat_tile = 500\nduration = 1.0\n')
    assert main(["sim", "--faults", str(faults), "--plan", str(plan), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "fault.0.at_tile: tile #500, but the plan has 6 tiles (#1..#6)" in err


def test_paths_on_the_command_line_are_the_working_directory_s(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    grid_plan(1, 2).save(tmp_path / "mine.json")
    (tmp_path / "sub").mkdir()
    assert main(["sim", "--plan", "mine.json", "--out", "sub/out", "--set", "sim.time_scale=0",
                 "--set", "camera.width=320", "--set", "camera.height=240",
                 "--set", "devices.distance_sensors='none://'"]) == 0  # a synthetic plan, off the simulated part
    out = capsys.readouterr().out
    for name in ("plan.json", "plan.png", "plan_3d.png", "plan.script", "report.json", "cellctl.log", "journal.sqlite"):
        assert f"wrote sub/out/{name}" in out
    assert main(["journal", "show", "last", "--out", "sub/out"]) == 0
    shown = capsys.readouterr().out
    job = json.loads((tmp_path / "sub" / "out" / "report.json").read_text())["job"]
    assert job in shown.replace("\n", "")


def test_after_a_restart_an_aborted_job_waits_for_resume(sim_cell, tmp_path):
    path = grid_plan(1, 3).save(tmp_path / "plan.json")
    with sim_cell(SLOW) as cell:
        sup = cell.supervisor
        assert load(cell, path)["ok"]
        job = sup.job.id
        cell.command("start")
        assert wait_for(lambda: sup.progress().get("tile", 0) >= 1, 10)
        cell.command("abort")
        assert cell.wait(lambda s: s == State.ABORTED, 5)
    with sim_cell(SLOW) as cell:  # the same journal: cellctl restarted
        sup = cell.supervisor
        assert sup.job is None, "an aborted job is not reopened by itself"
        assert sup.machine.state == State.STOPPED
        cell.command("reset")
        assert cell.wait(lambda s: s == State.IDLE, 5)
        reply = sup.run_command("start")
        assert not reply["ok"] and f"resume job={job}" in reply["error"] and "aborted" in reply["error"]
        cell.command("resume", job=job)
        cell.command("start")
        assert cell.wait(lambda s: s == State.COMPLETE, 20)
        assert cell.journal.tile_counts(job) == {"done": 3}
