"""Fault schedules and fault-injection runs: the daemon in a child process on the parent's fakes,
killed with SIGKILL and restarted on the same journal where the schedule says so."""

import json
from pathlib import Path

import pytest

from cellctl.cli import main
from cellctl.core.errors import ConfigError
from cellctl.runtime.config import load_config
from cellctl.sim.faults import FAULT_KINDS, FaultRun, FaultSchedule, load_schedule
from fakes.plans import write_grid_plan

FAST = ["camera.width=320", "camera.height=240", "interlocks.rate=400", "devices.distance_sensors='none://'"]


def schedule_file(tmp_path, text: str) -> Path:
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("text, message", [
    ("", "fault: required key is missing"),
    ('[[fault]]\nkind = "door_open"\n', "needs exactly one trigger of at, at_tile, phase; got none"),
    ('[[fault]]\nkind = "door_open"\nat = 1\nat_tile = 2\n', "got at, at_tile"),
    ('[[fault]]\nkind = "door_opened"\nat = 1\n', "fault.0.kind: must be one of"),
    ('[[fault]]\nkind = "estop"\nat = 1\nrecovery = "clear+restart"\n', "'restart' is not auto, none or one of"),
    ('[[fault]]\nkind = "daemon_kill"\nat_tile = 1\nduration = 2\n', "daemon_kill takes no duration"),
    ('[[fault]]\nkind = "estop"\nphase = "cleanup"\n', "fault.0.phase: must be one of"),
    ('[[fault]]\nkind = "estop"\nat = -1\n', "fault.0.at: must be >= 0"),
    ('[[fault]]\nkind = "estop"\nat = 1\ndecide = "maybe"\n', "fault.0.decide: must be one of"),
    ('[run]\nspeed = 2\n[[fault]]\nkind = "estop"\nat = 1\n', "run.speed: unknown key"),
])
def test_schedule_errors_are_one_line(tmp_path, text, message):
    with pytest.raises(ConfigError) as e:
        load_schedule(schedule_file(tmp_path, text))
    assert message in str(e.value) and "\n" not in str(e.value)
    assert str(e.value).startswith(str(tmp_path / "s.toml"))


def test_example_schedules_parse_and_one_covers_every_kind(repo_root):
    files = sorted((repo_root / "config" / "faults").glob("*.toml"))
    assert len(files) >= 3
    kinds = set()
    for f in files:
        s = load_schedule(f)
        kinds |= {x.kind for x in s.fault}
        load_config(repo_root / "config" / "sim.toml", list(s.run.set))
    every = load_schedule(repo_root / "config" / "faults" / "every-kind.toml")
    assert {x.kind for x in every.fault} == set(FAULT_KINDS)
    assert len(FAULT_KINDS) == 13


@pytest.mark.timeout(600)  # about a minute; several on a machine busy with other work
def test_every_fault_kind_in_one_scanned_job(tmp_path, repo_root):
    """The schedule over every kind, through `cellctl sim --faults` on a scanned and planned job:
    emission off in every case, no double-fired tile, the job resumed each time, and the tile that
    was firing when the daemon was killed held in doubt and skipped."""
    out = tmp_path / "out"
    args = ["sim", "--faults", str(repo_root / "config" / "faults" / "every-kind.toml"), "--out", str(out)]
    for o in FAST:
        args += ["--set", o]
    rc = main(args)
    report = json.loads((out / "report.json").read_text())
    run = report["fault_run"]
    failed = [c for c in run["checks"] if not c["ok"]]
    assert rc == 0 and run["passed"], failed
    assert run["final_state"] == "Complete" and report["state"] == "Complete"
    faults = {f["kind"]: f for f in run["faults"]}
    assert set(faults) == set(FAULT_KINDS)
    for kind, f in faults.items():
        assert f["ok"], (kind, f)
        if kind == "daemon_kill":
            continue
        assert f["state_reached"] == f["expected_state"], (kind, f)
        assert not f["emitting_after_reaction"], kind
        assert f["to_emission_off_ms"] is not None and f["to_emission_off_ms"] <= f["to_robot_stop_ms"], (kind, f)
    assert faults["door_open"]["state_reached"] == "Suspended"
    assert faults["estop"]["state_reached"] == "Aborted"
    assert faults["estop"]["recovery"][-3:] == ["clear", "reset", "start"]
    assert faults["robot_protective_stop"]["state_reached"] == "Held"
    assert faults["camera_timeout"]["state_reached"] == "Held"
    kill = faults["daemon_kill"]
    assert kill["firing_tile_in_doubt"] and kill["tile_at_trigger"] in kill["in_doubt"]
    assert run["daemon_starts"] == 2
    tiles = report["tiles"]
    assert tiles.get("done", 0) + tiles.get("skipped", 0) == report["tiles_planned"]


def run_schedule(tmp_path, text: str, rows=2, cols=3, extra=()):
    plan = write_grid_plan(tmp_path / "grid.json", rows, cols)
    schedule = FaultSchedule.model_validate(__import__("tomllib").loads(text))
    overrides = [*FAST, *extra, *schedule.run.set]
    loaded = load_config(Path(__file__).resolve().parents[3] / "config" / "sim.toml", overrides)
    return FaultRun(loaded, overrides, schedule, tmp_path / "out", plan=str(plan)).run()


def test_daemon_killed_mid_tile_and_refire_chosen(tmp_path):
    report = run_schedule(tmp_path, '''
[run]
set = ["laser.tile_time=40", "laser.fire_timeout=80"]
[[fault]]
kind = "daemon_kill"
at_tile = 1
delay = 5.0
decide = "refire"
''', rows=1, cols=3)
    assert report["passed"], [c for c in report["checks"] if not c["ok"]]
    kill = report["faults"][0]
    assert kill["tile_at_trigger"] == 1 and kill["in_doubt"] == [1] and kill["firing_tile_in_doubt"]
    # the beam went off when the PLC missed the heartbeat (0.5 s), not at the end of the tile (0.8 s)
    assert kill["emission_off_by"] == "the PLC (heartbeat lost)"
    assert 0 < kill["to_emission_off_ms"] <= 700
    assert "decide #1 refire" in kill["recovery"]
    assert report["emissions"] == 4  # three tiles, one of them twice: by the operator's choice
    assert report["final_state"] == "Complete"


def test_a_fault_left_aborted_ends_the_job_cleanly(tmp_path):
    report = run_schedule(tmp_path, '''
[[fault]]
kind = "plc_link_down"
at_tile = 1
recovery = "none"
''')
    assert report["passed"], [c for c in report["checks"] if not c["ok"]]
    assert report["final_state"] == report["expected_final_state"] == "Aborted"
    f = report["faults"][0]
    assert f["cause"] == "device_link" and f["in_doubt"] == [1]


def test_the_run_catches_a_reaction_that_is_not_what_the_schedule_expects(tmp_path):
    """door_closed configured to abort: the schedule's unsuspend cannot work, and the run says so."""
    report = run_schedule(tmp_path, '''
[[fault]]
kind = "door_open"
at_tile = 1
duration = 1.0
recovery = "unsuspend"
''', extra=["interlocks.reactions.door_closed=abort"])
    f = report["faults"][0]
    assert f["state_reached"] == "Aborted" and f["expected_state"] == "Aborted"
    assert not f["ok"] and any("refused unsuspend" in p for p in f["recovery"])
    assert not report["passed"]
