"""The quality record: built from a real job's journal, and from hand-made rows for the fields a
later cellctl writes (recipe ids, read-backs, standoff, inspections per pass)."""

from __future__ import annotations

import json

from cellctl.cli import main
from cellctl.runtime.journal import Journal
from cellctl.runtime.quality.html import render_html
from cellctl.runtime.quality.record import JournalRows, build_record
from cellctl.runtime.quality.write import journal_rows, record_software


def test_the_record_of_a_real_job(job_journal):
    path, job = job_journal
    j = Journal(path)
    try:
        rows = journal_rows(j, job)
        record = build_record(rows)
        plan = j.job(job).plan
        head = j.chain_head()
    finally:
        j.close()
    assert record["job"]["work_order"] == "WO-4711" and record["job"]["part_serial"] == "SN-0042"
    assert record["job"]["notes"] == "left door, primer only" and record["job"]["status"] == "complete"
    assert record["cell"]["id"] == "sim-1" and record["operators"] == ["anna", "bo"]
    assert [(c["operator"], c["command"], c["ok"]) for c in record["commands"]] == [
        ("anna", "load", True), ("anna", "start", True), ("bo", "approve", True)]
    n = len(plan["tiles"])
    assert len(record["tiles"]) == n and record["totals"]["tile_states"] == {"done": n}
    for t, p in zip(record["tiles"], plan["tiles"]):
        assert t["id"] == p["id"] and t["area_m2"] == p["area"]
        assert t["done_at"] >= t["firing_at"][0] and t["laser_on_s"] >= 0
    tot = record["totals"]
    assert abs(tot["laser_on_s"] - sum(t["laser_on_s"] for t in record["tiles"])) < 1e-6
    assert abs(tot["area_treated_m2"] - plan["metrics"]["ablated_area_m2"]) < 1e-5
    # neighbouring tiles overlap: what is stripped is near the part's area, less than what was treated
    part = plan["metrics"]["part_area_m2"]
    assert tot["area_stripped_m2"] < tot["area_treated_m2"] and abs(tot["area_stripped_m2"] - part) < 0.15 * part
    assert record["plan"]["sha256"] and record["plan"]["tiles"] == n
    assert list(record)[-1] == "chain", "the record ends with the chain's head"
    assert (record["chain"]["head_entry"], record["chain"]["head_hash"]) == head


def test_software_and_config_in_effect_are_named(journal_copy, sim_config_path):
    from cellctl.runtime.config import load_config

    path, job = journal_copy
    j = Journal(path)
    try:
        loaded = load_config(sim_config_path, ["laser.power=0.7"])
        record_software(j, loaded)  # after the job: not in effect for it
        record = build_record(journal_rows(j, job))
        assert record["software"] == [], "the fixture's job ran with no software entry before it"
        j.event(job, "note", "a later note in the job")  # the entry above is now inside the job's span
        record = build_record(journal_rows(j, job))
    finally:
        j.close()
    [sw] = record["software"]
    assert sw["version"] and len(sw["config_hash"]) == 64 and len(sw["source_sha256"]) == 64


def _rows(**over):
    plan = {"laser": {"focal_length": 0.25, "tile_size": 0.05}, "tiles": [
        {"id": f"t{i}", "pass": p, "pose": [0.1 * i, 0, 0.5, 3.14159, 0, 0], "waypoint": [0.1 * i, 0, 0.25],
         "area": 0.0025, "size": 0.05} for p in (1, 2) for i in range(2)]}
    tiles = [{"seq": s, "tile_id": f"t{s % 2}", "pass": 1 + s // 2, "state": st, "fired": 1, "updated": 0}
             for s, st in enumerate(["done", "done", "done", "skipped"])]

    def ev(i, ts, kind, data, msg=""):
        return {"id": i, "ts": ts, "kind": kind, "message": msg or kind, "data": json.dumps(data), "hash": f"h{i}"}

    events = [
        ev(1, 10.0, "job", {"status": "running"}),
        ev(2, 10.5, "recipe", {"layer": 1, "recipe": "topcoat-80W", "recipe_id": "R-17"}),
        ev(3, 11.0, "tile", {"seq": 0, "state": "firing", "recipe_id": "R-17"}),
        ev(4, 13.0, "tile", {"seq": 0, "state": "done", "standoff_m": 0.2503, "readback": {"power_w": 79.6}}),
        ev(5, 14.0, "tile", {"seq": 1, "state": "firing"}),
        ev(5.5, 13.9, "standoff", {"tile": 1, "error_m": -0.0004, "tilt_deg": 0.8, "corrected": False}),
        ev(6, 14.5, "fault", {"cause": "door_closed", "detail": "door opened", "reaction": "hold",
                              "state_before": "Execute", "state_after": "Holding", "tile": 1}),
        ev(7, 14.6, "tile", {"seq": 1, "state": "in_doubt"}),
        ev(8, 20.0, "command", {"operator": "anna", "command": "decide", "args": {"tile": 1, "decision": "refire"},
                                "ok": True, "message": "tile #1 will be fired again"}),
        ev(9, 20.1, "tile", {"seq": 1, "state": "planned"}),
        ev(10, 21.0, "tile", {"seq": 1, "state": "firing"}),
        ev(11, 23.0, "tile", {"seq": 1, "state": "done"}),
        ev(12, 24.0, "inspection", {"pass": 1, "remaining_paint": 0.12, "rework": ["t1"]}),
        ev(13, 25.0, "tile", {"seq": 2, "state": "firing"}),
        ev(14, 26.0, "tile", {"seq": 2, "state": "done"}),
        ev(15, 27.0, "command", {"operator": "bo", "command": "decide", "args": {"tile": 3, "decision": "skip"},
                                 "ok": True, "message": "tile #3 will be skipped"}),
        ev(16, 30.0, "job", {"status": "complete"}),
    ]
    job = {"id": "J1", "cell_id": "cell-a", "name": "flap", "created": 9.0, "updated": 30.0, "status": "complete",
           "spec": {"name": "flap", "work_order": "WO-1", "part_serial": "SN-<b>"}, "plan": plan}
    base = dict(job=job, tiles=tiles, events=events, software=[{"id": 0, "ts": 1.0, "data": json.dumps(
        {"version": "9.9", "config_hash": "c" * 64, "calibration_id": "CAL-2026-07"})}], chain_head=(99, "f" * 64))
    base.update(over)
    return JournalRows(**base)


def test_fields_a_later_cellctl_writes_appear_where_they_belong():
    r = build_record(_rows())
    t0, t1, t2, t3 = r["tiles"]
    assert t0["recipe_id"] == "R-17" and t0["standoff_m"] == 0.2503 and t0["readback"] == {"power_w": 79.6}
    assert t0["laser_on_s"] == 2.0 and t0["firing_at"] == [11.0] and t0["done_at"] == 13.0
    assert t1["laser_on_s"] == 2.0 and t1["interrupted_s"] == 0.6 and len(t1["firing_at"]) == 2
    assert t1["standoff"] == {"error_m": -0.0004, "tilt_deg": 0.8, "corrected": False}
    assert t1["measurements"][0]["kind"] == "standoff"
    assert [f["cause"] for f in t1["faults"]] == ["door_closed"] and t1["faults"][0]["reaction"] == "hold"
    assert t1["decisions"] == [{"ts": 20.0, "operator": "anna", "tile": 1, "decision": "refire"}]
    assert t3["state"] == "skipped" and t3["decisions"][0]["decision"] == "skip"
    assert r["recipes"] == [{"ts": 10.5, "layer": 1, "recipe": "topcoat-80W", "recipe_id": "R-17"}]
    p1, p2 = r["passes"]
    assert p1["remaining_paint"] == 0.12 and p1["rework"] == ["t1"] and p1["done"] == 2
    assert p2["done"] == 1 and p2["skipped"] == 1
    tot = r["totals"]
    assert tot["laser_on_s"] == 5.0 and tot["job_s"] == 20.0
    # t0 done in both passes: stripped; t1's second pass skipped: not stripped
    assert tot["area_stripped_m2"] == 0.0025 and tot["laser_s_per_m2"] == 2000.0
    assert r["software"][0]["calibration_id"] == "CAL-2026-07" and r["calibration_ids"] == ["CAL-2026-07"]
    assert r["chain"] == {"job_last_entry": 16, "job_last_hash": "h16", "head_entry": 99, "head_hash": "f" * 64}
    assert r["operators"] == ["anna", "bo"]


def test_the_html_report_is_printable_and_escapes_what_the_operator_typed():
    rows = _rows()
    html = render_html(build_record(rows), rows.job["plan"])
    assert html.startswith("<!doctype html>") and "<script" not in html
    assert "SN-&lt;b&gt;" in html and "WO-1" in html and "@media print" in html
    assert html.count("<svg") == 2, "one plan drawing per pass"
    assert "door_closed -&gt; hold" in html and "anna: refire" in html and "f" * 64 in html


def test_cellctl_report_last_writes_json_and_html(journal_copy, tmp_path, capsys):
    path, job = journal_copy
    out = tmp_path / "records"
    assert main(["report", "last", "--journal", str(path), "--out", str(out)]) == 0
    record = json.loads((out / f"{job}.record.json").read_text())
    assert record["job"]["id"] == job
    assert "SN-0042" in (out / f"{job}.record.html").read_text()
    assert main(["report", "J-nope", "--journal", str(path), "--out", str(out)]) == 2
    assert "no job 'J-nope'" in capsys.readouterr().err


def test_measurements_journaled_with_a_tile_reach_its_record(tmp_path):
    j = Journal(tmp_path / "j.sqlite")
    try:
        job = j.create_job("cell-a", "flap", {"name": "flap", "part_serial": "SN-7"})
        j.store_plan(job, {"tiles": []}, [("r00c00", 1)])
        j.set_status(job, "running")
        j.tile(job, 1, "firing", data={"recipe_id": "R-17"})
        j.tile(job, 1, "done", data={"standoff_m": 0.2498, "readback": {"pulse_energy_mj": 1.02}})
        j.set_status(job, "complete")
        record = build_record(journal_rows(j, job))
    finally:
        j.close()
    [t] = record["tiles"]
    assert (t["recipe_id"], t["standoff_m"], t["readback"]) == ("R-17", 0.2498, {"pulse_energy_mj": 1.02})
    assert [m["state"] for m in t["measurements"]] == ["firing", "done"]
    assert record["job"]["part_serial"] == "SN-7" and record["job"]["status"] == "complete"
