"""plan.png and plan_3d.png label each tile with the number the journal, status and `decide` use."""

from __future__ import annotations

import numpy as np

from cellctl.planning import picture
from cellctl.planning.picture import draw_plan, draw_plan_3d, label_point, tile_labels
from cellctl.planning.plan import Tile
from fakes.plans import grid_plan


def drawn_texts(monkeypatch, fn, *args) -> list[tuple[str, int]]:
    texts: list[tuple[str, int]] = []
    real = picture._text

    def spy(draw, xy, text, size, *a, **k):
        texts.append((text, size))
        return real(draw, xy, text, size, *a, **k)

    monkeypatch.setattr(picture, "_text", spy)
    fn(*args)
    return texts


def test_every_pass_is_numbered_as_the_journal_numbers_it(tmp_path, monkeypatch):
    plan = grid_plan(2, 3, passes=2)
    labels = tile_labels(plan)
    assert labels["r000c000"] == "1/7" and labels["r001c000"] == "6/12"  # serpentine: row 1 runs back
    drawn = [t for t, _ in drawn_texts(monkeypatch, draw_plan, plan, tmp_path / "plan.png")]
    assert sorted(labels.values()) == sorted(t for t in drawn if t in labels.values())
    drawn_3d = [t for t, _ in drawn_texts(monkeypatch, draw_plan_3d, plan, tmp_path / "plan_3d.png")]
    assert sorted(labels.values()) == sorted(t for t in drawn_3d if t in labels.values())
    assert (tmp_path / "plan.png").read_bytes()[:4] == b"\x89PNG"


def test_labels_on_split_tiles_stay_readable(tmp_path, monkeypatch):
    plan = grid_plan(2, 2, tile_size=0.0125, overlap=0.0)  # as small as a tile split twice
    sizes = [s for t, s in drawn_texts(monkeypatch, draw_plan, plan, tmp_path / "p.png") if t in tile_labels(plan).values()]
    assert sizes and min(sizes) >= picture.MIN_LABEL_PX


def test_a_label_sits_on_the_part_not_on_a_hole():
    # a tile whose part is an L: the centre (0, 0) is outside what it ablates
    h = 0.025
    clip = ((-h, -h), (h, -h), (h, -0.005), (-0.005, -0.005), (-0.005, h), (-h, h))
    t = Tile(id="r00c00", row=0, col=0, pass_=1, size=2 * h, waypoint=(0, 0, 0), normal=(0, 0, 1),
             pose=(0, 0, 0.25, 0, np.pi, 0), clip=clip)
    from shapely.geometry import Point, Polygon

    x, y = label_point(t)
    assert Polygon(clip).contains(Point(x, y).buffer(0.004)), (x, y)
