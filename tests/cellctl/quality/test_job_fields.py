"""A job's quality fields: carried by load, kept in the journal's spec, required where a shop says."""

from __future__ import annotations

import pytest

from cellctl.core.vocab import State
from cellctl.runtime.hmi.schema import PayloadError, parse_command


def test_required_fields_are_refused_at_load_naming_the_missing_one(sim_cell):
    with sim_cell("job.require=['work_order', 'part_serial']") as cell:
        sup = cell.supervisor
        sup.run_command("reset", {}, "anna")
        assert cell.wait(lambda s: s == State.IDLE, 10)
        r = sup.run_command("load", {"job": {"name": "flap", "work_order": "WO-9"}}, "anna")
        assert r == {"ok": False, "error": "Load refused: job.part_serial is required on this cell ([job] require)",
                     "code": "invalid", "state": "Idle"}
        r = sup.run_command("load", {"job": {"name": "flap", "work_order": "WO-9", "part_serial": " SN-1 ",
                                             "notes": "two\\nlines"}}, "anna")
        assert r["ok"], r
        spec = cell.journal.job(r["job"]).spec
        assert (spec["work_order"], spec["part_serial"], spec["notes"]) == ("WO-9", "SN-1", "two\\nlines")


def test_a_cell_without_requirements_loads_without_them(sim_cell):
    with sim_cell() as cell:
        cell.supervisor.run_command("reset", {}, "anna")
        assert cell.wait(lambda s: s == State.IDLE, 10)
        r = cell.supervisor.run_command("load", {"job": {"name": "flap"}}, "anna")
        assert r["ok"] and "work_order" not in cell.journal.job(r["job"]).spec
        # an HMI form's empty field is no field: blank text is taken as not given
        r = cell.supervisor.run_command("load", {"job": {"name": "flap", "part_serial": "  "}}, "anna")
        assert r["ok"] and "part_serial" not in cell.journal.job(r["job"]).spec


def test_the_zenoh_schema_takes_the_fields_and_limits_them():
    _, args = parse_command("load", b'{"operator": "a", "job": {"name": "x", "work_order": "WO-1", "notes": "n"}}')
    assert args["job"]["work_order"] == "WO-1" and args["job"]["notes"] == "n"
    with pytest.raises(PayloadError, match="load: job.part_serial: must be at most 100 characters"):
        parse_command("load", ('{"operator": "a", "job": {"part_serial": "%s"}}' % ("x" * 101)).encode())


def test_unknown_requirement_is_a_config_error(sim_config_path):
    from cellctl.core.errors import ConfigError
    from cellctl.runtime.config import load_config

    with pytest.raises(ConfigError, match="job.require.0: must be one of"):
        load_config(sim_config_path, ["job.require=['customer']"])
