"""The plan flattened for a screen: the laser's view, in millimetres, y downward."""

import math

import pytest

from cellctl.planning.planview import plan_view


def _plan(**extra):
    # two tiles side by side along base x, beam straight down (-z): the laser looks at the part from above
    down = [math.pi, 0.0, 0.0]  # rotation of pi about x: tool z = -base z, tool x = base x
    tiles = [{"id": f"r00c0{i}", "row": 0, "col": i, "pass": 1, "size": 0.05, "waypoint": [0.05 * i, 0.0, 0.0],
              "pose": [0.05 * i, 0.0, 0.25, *down], "area": 0.0025} for i in range(2)]
    tiles.append({**tiles[0], "pass": 2})
    return {"laser": {"focal_length": 0.25, "tile_size": 0.05}, "tiles": tiles, **extra}


def test_tiles_are_squares_in_mm_in_the_lasers_view():
    v = plan_view(_plan())
    assert [t["seq"] for t in v["tiles"]] == [0, 1, 2] and v["passes"] == 2
    a, b = v["tiles"][0], v["tiles"][1]
    assert a["centre"] == pytest.approx([-25.0, 0.0]) and b["centre"] == pytest.approx([25.0, 0.0])
    xs = sorted({p[0] for p in a["poly"]})
    ys = sorted({p[1] for p in a["poly"]})
    assert xs == pytest.approx([-50.0, 0.0]) and ys == pytest.approx([-25.0, 25.0])
    lo_x, lo_y, hi_x, hi_y = v["bounds"]
    assert lo_x < -50 and hi_x > 50 and lo_y < -25 and hi_y > 25


def test_y_points_down_the_screen_for_what_is_up_on_the_part():
    plan = _plan(outline=[[[0.0, 0.1, 0.0], [0.05, 0.1, 0.0], [0.05, 0.12, 0.0]]])
    v = plan_view(plan)
    # the laser's view: right = base x; up = n x right with n toward the laser (+z): up = base y
    assert all(p[1] < -90 for p in v["outline"][0]), "base +y is up on the part, so negative on screen"


def test_keepouts_and_rejected_tiles_are_drawn_when_the_plan_has_them():
    plan = _plan(keepouts=[{"id": "fastener row", "reason": "titanium fasteners",
                            "polygon": [[0.0, -0.01, 0.0], [0.05, -0.01, 0.0], [0.05, 0.01, 0.0]]},
                           [[0.0, 0.0], [0.01, 0.0], [0.01, 0.01]],
                           {"id": "bad", "polygon": "not points"}],
                 rejected=[{"id": "r01c00", "reason": "unreachable", "waypoint": [0.0, 0.05, 0.0]}])
    v = plan_view(plan)
    assert [k["id"] for k in v["keepouts"]] == ["fastener row", "keep-out 2"]
    assert v["keepouts"][0]["reason"] == "titanium fasteners" and len(v["keepouts"][0]["poly"]) == 3
    [r] = v["rejected"]
    assert r["id"] == "r01c00" and r["at"] == pytest.approx([-25.0, -50.0])


def test_a_plan_without_tiles_gives_an_empty_view():
    v = plan_view({"tiles": []})
    assert v["tiles"] == [] and v["passes"] == 0 and len(v["bounds"]) == 4


def test_a_plan_that_numbers_its_tiles_gives_the_number_as_the_journal_seq():
    plan = _plan()
    for n, t in enumerate(plan["tiles"], start=1):
        t["number"] = n
    v = plan_view(plan)
    assert [(t["seq"], t["index"], t["number"]) for t in v["tiles"]] == [(1, 0, 1), (2, 1, 2), (3, 2, 3)]
