import json
from dataclasses import replace

import pytest

from cellctl.core.errors import PlanError
from cellctl.planning.plan import SCHEMA, load_plan, plan_from_json
from cellctl.planning.planner import PlanParams, plan_surface
from cellctl.planning.urscript import urscript
from cellctl.runtime.config import load_config
from fakes.scenes import make_scene


@pytest.fixture(scope="module")
def plan():
    cfg = load_config().config
    return plan_surface(make_scene("holes_panel").surface_model(), replace(PlanParams.from_config(cfg), passes=2))


def test_round_trip(tmp_path, plan):
    path = plan.save(tmp_path / "plan.json")
    data = json.loads(path.read_text())
    assert data["schema"] == SCHEMA and data["units"] == "m" and data["frame"] == "base"
    assert set(data["laser"]) == {"focal_length", "depth_of_field", "tile_size"}
    assert {"model", "rms_residual", "max_residual"} <= set(data["surface"])
    t = data["tiles"][0]
    assert {"id", "row", "col", "pass", "waypoint", "normal", "pose"} <= set(t)
    assert any("clip" in t for t in data["tiles"]) and any("clip" not in t for t in data["tiles"])
    back = load_plan(path)
    assert len(back.tiles) == len(plan.tiles) and back.tiles[5].id == plan.tiles[5].id
    assert back.tiles[5].pose == pytest.approx(plan.tiles[5].pose, abs=1e-8)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(schema="cellctl.plan/0"), "schema is 'cellctl.plan/0'"),
    (lambda d: d.pop("laser"), "missing key 'laser'"),
    (lambda d: d["laser"].update(tile_size=-1), "laser.tile_size: must be > 0"),
    (lambda d: d["tiles"][2].update(pose=[0, 0, 0]), r"tiles\[2\].pose: must be a list of 6 numbers"),
    (lambda d: d["tiles"][1].update(normal=[0, 0, 2]), r"tiles\[1\].normal: must be a unit vector"),
    (lambda d: d["tiles"][3].update(id=d["tiles"][0]["id"]), "appears twice in pass 1"),
    (lambda d: d["tiles"][0].update(clip=[[0, 0]]), "clip: must be a polygon of at least 3"),
    (lambda d: d["tiles"][0].update(waypoint=[0, "x", 0]), r"waypoint\[1\]: must be a finite number"),
])
def test_bad_plans_are_refused_naming_the_key(plan, edit, message):
    data = json.loads(json.dumps(plan.to_json()))
    edit(data)
    with pytest.raises(PlanError, match=message):
        plan_from_json(data, "plan.json")


def test_missing_or_broken_file(tmp_path):
    with pytest.raises(PlanError, match="no such plan file"):
        load_plan(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(PlanError, match="bad.json: not valid JSON"):
        load_plan(tmp_path / "bad.json")


def test_urscript_moves_and_fires_every_tile(plan):
    cfg = load_config().config
    text = urscript(plan, cfg.T_flange_laser, 0.25, 1.2, fire_output=3, done_input=2, tile_time=2.0)
    assert text.count("movel(p[") == len(plan.tiles)
    assert text.count("fire_tile(") == len(plan.tiles) + 1
    assert "set_standard_digital_out(3, True)" in text and "get_standard_digital_in(2)" in text
    assert text.rstrip().endswith("cellctl_plan()")
