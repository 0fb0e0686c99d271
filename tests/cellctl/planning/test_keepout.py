"""Keep-out zones: parsed with errors naming the zone and field, cast onto the surface model from
a capture's pixels or the base frame, and never rastered (scored ray by ray on the true part)."""

import json
from dataclasses import replace

import numpy as np
import pytest
import shapely
from shapely.geometry import Point, box

from cellctl.core import geometry
from cellctl.core.errors import PlanError
from cellctl.planning.from_captures import plan_captures
from cellctl.planning.keepout import KeepOut, cast_zones, parse_keepouts
from cellctl.planning.plan import load_plan, plan_from_json
from cellctl.planning.planner import PlanParams, plan_surface
from cellctl.runtime.config import load_config
from fakes.plan_score import score
from fakes.scenes import make_scene, scene_capture


@pytest.mark.parametrize("data, message", [
    ({"capture": 0}, r"keepouts: must be a list"),
    ([{"capture": 0}], r"keepouts\[0\]\.pixels: required key is missing"),
    ([{"capture": -1, "pixels": [[0, 0], [1, 0], [1, 1]]}], r"keepouts\[0\]\.capture: must be a capture index"),
    ([{"capture": 0, "pixels": [[0, 0], [1, 0]]}], r"keepouts\[0\]\.pixels: a zone needs at least 3 points"),
    ([{"capture": 0, "pixels": [[0, 0], [1, "a"], [1, 1]]}], r"keepouts\[0\]\.pixels\[1\]: must be a list of 2 finite"),
    ([{"capture": 0, "pixels": [[0, 0], [10, 10], [10, 0], [0, 10]]}], r"keepouts\[0\]\.pixels: the polygon crosses itself"),
    ([{"frame": "base", "points": [[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0]]},
      {"frame": "tool", "points": [[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0]]}], r"keepouts\[1\]\.frame: must be \"base\""),
    ([{"frame": "base", "points": [[0, 0, 0], [100, 0, 0], [100, 100, 0]]}], r"keepouts\[0\]\.points: coordinates are metres"),
    ([{"frame": "base", "points": [[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]]}], r"keepouts\[0\]\.points: the points lie on a line"),
    ([{"capture": 0, "pixels": [[0, 0], [1, 0], [1, 1]], "colour": "red"}], r"keepouts\[0\]\.colour: unknown key"),
    ([{"name": "x"}], r"keepouts\[0\]: give capture and pixels, or frame and points"),
])
def test_bad_zones_are_refused_naming_the_zone_and_field(data, message):
    with pytest.raises(PlanError, match=message):
        parse_keepouts(data)


def test_zones_parse_and_round_trip():
    data = [{"capture": 1, "pixels": [[10, 10], [60, 10], [60, 40]], "name": "data plate"},
            {"frame": "base", "points": [[0.7, 0.0, 0.3], [0.72, 0.0, 0.3], [0.72, 0.02, 0.31]]}]
    zones = parse_keepouts(data)
    assert [z.index for z in zones] == [0, 1] and zones[0].capture == 1 and zones[0].name == "data plate"
    assert [z.to_json() for z in zones] == data


@pytest.fixture(scope="module")
def holes():
    cfg = load_config().config
    scene = make_scene("holes_panel")
    cap = scene_capture(scene, width=640, height=480)
    return cfg, scene, cap


def _pixels(scene, cap, zone):
    ring = np.asarray(zone.exterior.coords)[:-1]
    p = geometry.transform_points(scene.T_base_part, np.stack([ring[:, 0], ring[:, 1],
                                                               scene.surface.height(ring[:, 0], ring[:, 1])], 1))
    q = geometry.transform_points(geometry.invert(cap.T_base_camera), p)
    i = cap.intrinsics
    return [[float(i.fx * x / z + i.ppx), float(i.fy * y / z + i.ppy)] for x, y, z in q]


def _base_points(scene, zone):
    ring = np.asarray(zone.exterior.coords)[:-1]
    p = geometry.transform_points(scene.T_base_part, np.stack([ring[:, 0], ring[:, 1],
                                                               scene.surface.height(ring[:, 0], ring[:, 1])], 1))
    return p.tolist()


def test_no_tile_rasters_inside_a_zone(holes):
    cfg, scene, cap = holes
    rivet = Point(0.02, 0.06).buffer(0.01, quad_segs=12)  # on the part frame, true geometry
    plate = box(-0.14, -0.11, -0.08, -0.07)  # across the part's edge region
    spec = [{"capture": 0, "pixels": _pixels(scene, cap, rivet), "name": "rivet"},
            {"frame": "base", "points": _base_points(scene, plate), "name": "plate"}]
    done = plan_captures([cap], cfg, keepouts=spec)
    s = score(done.plan, scene, keepouts=[rivet, plate], keepout_margin=cfg.plan.keepout_margin)
    assert s.keepout_violation_area == 0.0, s
    assert s.coverage_outside_keepouts >= 0.995, s
    # today's planner knows no zones: it rasters right over them
    blind = plan_surface(done.perception.surface, PlanParams.from_config(cfg))
    assert score(blind, scene, keepouts=[rivet, plate]).keepout_violation_area > 1e-4
    # recorded in the plan, in the base frame, and loaded back
    assert [k.name for k in done.plan.keepouts] == ["rivet", "plate"]
    zone_base = np.asarray(done.plan.keepouts[0].ring)
    local = scene.to_part(zone_base)
    assert shapely.Polygon(local[:, :2]).symmetric_difference(rivet).area < 0.15 * rivet.area
    grown = shapely.Polygon(scene.to_part(np.asarray(done.plan.keepouts[0].grown[0]))[:, :2])
    assert grown.contains(rivet) and grown.area > rivet.area
    back = plan_from_json(json.loads(json.dumps(done.plan.to_json())))
    assert back.keepouts == done.plan.keepouts


def test_a_tile_wholly_inside_a_zone_is_dropped(holes):
    cfg, scene, cap = holes
    params = replace(PlanParams.from_config(cfg), overlap=0.003)
    surf = scene.surface_model()
    free = plan_surface(surf, params)
    # a zone over the middle of one tile's cell and well beyond it
    t = next(t for t in free.tiles if t.clip is None)
    centre = scene.to_part(np.array([t.waypoint]))[0]
    zone = box(centre[0] - 0.04, centre[1] - 0.04, centre[0] + 0.04, centre[1] + 0.04)
    given = (KeepOut(0, points=tuple(map(tuple, _base_points(scene, zone)))),)
    kept = plan_surface(surf, params, keepouts=cast_zones(given, surf, [], 0.002))
    assert len(kept.tiles) < len(free.tiles)
    inner = zone.buffer(-0.01)
    local = scene.to_part(np.array([k.waypoint for k in kept.tiles]))
    assert not shapely.contains_xy(inner, local[:, 0], local[:, 1]).any(), "a tile is left inside the zone"
    s = score(kept, scene, keepouts=[zone], keepout_margin=0.002)
    assert s.keepout_violation_area == 0.0 and s.coverage_outside_keepouts >= 0.995, s


def test_fixed_pattern_heads_drop_every_tile_over_a_zone(holes):
    cfg, scene, cap = holes
    surf = scene.surface_model()
    zone = Point(0.0, 0.0).buffer(0.01)
    given = (KeepOut(0, points=tuple(map(tuple, _base_points(scene, zone)))),)
    plan = plan_surface(surf, replace(PlanParams.from_config(cfg), clip=False), keepouts=cast_zones(given, surf, [], 0.002))
    assert any(r.reason.startswith("keep-out") for r in plan.rejected)
    assert score(plan, scene, keepouts=[zone]).keepout_violation_area == 0.0


def test_pixel_zone_off_the_image_or_capture_is_refused(holes):
    cfg, scene, cap = holes
    with pytest.raises(PlanError, match=r"keepouts\[0\]\.capture: capture 2 does not exist"):
        plan_captures([cap], cfg, keepouts=[{"capture": 2, "pixels": [[1, 1], [5, 1], [5, 5]]}])
    with pytest.raises(PlanError, match=r"keepouts\[0\]\.pixels\[1\]: \[900, 1\] is outside capture 0's 640x480 image"):
        plan_captures([cap], cfg, keepouts=[{"capture": 0, "pixels": [[1, 1], [900, 1], [5, 5]]}])


def test_schema_1_plan_files_still_load(tmp_path):
    plan = plan_surface(make_scene("bent_coupon").surface_model(), PlanParams.from_config(load_config().config))
    data = plan.to_json()
    data["schema"] = "cellctl.plan/1"
    del data["keepouts"]
    for t in data["tiles"]:
        t.pop("raster_area", None)
    (tmp_path / "old.json").write_text(json.dumps(data))
    old = load_plan(tmp_path / "old.json")
    assert len(old.tiles) == len(plan.tiles) and old.keepouts == () and old.tiles[0].raster_area == 0.0


def test_reach_rejections_keep_the_zones_out_of_the_metrics(holes):
    from cellctl.planning.planner import apply_reach

    cfg, scene, cap = holes
    surf = scene.surface_model()
    zone = Point(0.0, 0.0).buffer(0.02)
    given = (KeepOut(0, points=tuple(map(tuple, _base_points(scene, zone)))),)
    params = PlanParams.from_config(cfg)
    plan = plan_surface(surf, params, keepouts=cast_zones(given, surf, [], 0.002))
    cut = apply_reach(plan, surf, params, lambda pose: "beyond the reach" if pose[1] > 0.1 else None)
    assert cut.rejected and cut.keepouts == plan.keepouts
    m = cut.metrics
    assert m["part_area_m2"] == pytest.approx(plan.metrics["part_area_m2"], rel=0.01)  # still less the zone
    assert m["coverage"] < plan.metrics["coverage"]
    assert m["double_exposed_excess_m2"] <= plan.metrics["double_exposed_excess_m2"] + 1e-9


def test_cli_refuses_a_bad_keepout_file_in_one_line(tmp_path, capsys):
    from cellctl.cli import main

    (tmp_path / "zones.json").write_text(json.dumps([{"capture": 0, "pixels": [[1, 1], [2, 2]]}]))
    assert main(["plan", "--capture", str(tmp_path / "none"), "--keepout", str(tmp_path / "zones.json"),
                 "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"cellctl: error: {tmp_path / 'zones.json'}[0].pixels: a zone needs at least 3 points, got 2"
