from dataclasses import replace

import numpy as np
import pytest

from cellctl.core.errors import CaptureError
from cellctl.perception.segment import SegmentParams, segment

from .conftest import truth_mask


@pytest.mark.parametrize("scene_name", ["bent_coupon", "holes_panel", "steep_bend", "plate_on_table", "l_panel"])
def test_depth_growth_keeps_the_part_and_drops_the_table(capture_of, scene_name):
    scene, cap = capture_of(scene_name)
    seg = segment(cap)
    truth = truth_mask(scene, cap)
    wrong = (seg.mask & ~truth).sum() + (~seg.mask & truth).sum()
    assert wrong < 0.01 * truth.sum(), f"{wrong} wrong pixels of {truth.sum()}"
    border = np.concatenate([seg.mask[0], seg.mask[-1], seg.mask[:, 0], seg.mask[:, -1]])
    assert not border.any(), "the table around the part must not be in the mask"


def test_holes_stay_out_of_the_mask(capture_of):
    scene, cap = capture_of("holes_panel")
    seg = segment(cap)
    truth = truth_mask(scene, cap)
    # pixels that see the plate through a hole: inside the part's bounding box, not on the part
    u0, v0, u1, v1 = seg.bbox
    inside_box = np.zeros_like(truth)
    inside_box[v0 + 3:v1 - 3, u0 + 3:u1 - 3] = True
    through_holes = inside_box & ~truth & (cap.depth > 0)
    assert through_holes.sum() > 500
    assert (seg.mask & through_holes).sum() < 0.02 * through_holes.sum()


def test_prompt_in_a_hole_finds_the_part(capture_of):
    scene, cap = capture_of("holes_panel")
    full = segment(cap)
    truth = truth_mask(scene, cap)
    hole_pixels = np.argwhere((cap.depth > 0) & ~truth & full.mask.cumsum(1).astype(bool) & (
        np.fliplr(np.fliplr(full.mask).cumsum(1)).astype(bool)))
    v, u = hole_pixels[len(hole_pixels) // 2]
    seg = segment(cap, (int(u), int(v)))
    assert (seg.mask == full.mask).mean() > 0.999


def test_kdtree_method_is_selectable(capture_of):
    scene, cap = capture_of("bent_coupon", 320, 240)
    seg = segment(cap, params=SegmentParams(method="kdtree", kdtree_radius=0.006))
    truth = truth_mask(scene, cap)
    assert seg.method == "kdtree"
    assert (seg.mask & truth).sum() > 0.97 * truth.sum()


def test_no_depth_under_the_prompt_is_a_one_line_error(capture_of):
    _, cap = capture_of("bent_coupon", 320, 240)
    depth = cap.depth.copy()
    depth[80:160, 100:220] = 0
    bad = replace(cap, depth=depth, source="captures/view_0")
    with pytest.raises(CaptureError) as err:
        segment(bad)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("captures/view_0: no valid depth under the prompt pixel (160, 120)")


def test_prompt_outside_the_image(capture_of):
    _, cap = capture_of("bent_coupon", 320, 240)
    with pytest.raises(CaptureError, match=r"prompt pixel \(400, 10\) is outside the 320x240 image"):
        segment(cap, (400, 10))


def test_empty_depth(capture_of):
    _, cap = capture_of("bent_coupon", 320, 240)
    with pytest.raises(CaptureError, match="holds no valid depth at all"):
        segment(replace(cap, depth=np.zeros_like(cap.depth)))


class FakeSam:
    """Segment Anything's predictor interface: paints the part's bounding box, holes included."""

    def __init__(self, box_mask):
        self.box_mask = box_mask
        self.image = None

    def set_image(self, image):
        self.image = image

    def predict(self, point_coords, point_labels, multimask_output):
        masks = np.stack([self.box_mask, np.zeros_like(self.box_mask), self.box_mask])
        logits = np.where(masks, 5.0, -5.0)
        return masks, np.array([0.95, 0.1, 0.9]), logits


def test_sam_backend_keeps_holes_out(capture_of, monkeypatch):
    from cellctl.perception import segment as seg_mod

    scene, cap = capture_of("holes_panel")
    truth = truth_mask(scene, cap)
    vv, uu = np.nonzero(truth)
    box = np.zeros_like(truth)
    box[vv.min():vv.max() + 1, uu.min():uu.max() + 1] = True
    params = SegmentParams(method="sam", sam_checkpoint="/nonexistent/sam.pth")
    seg = seg_mod.segment_sam(cap, None, params, predictor_factory=lambda p: FakeSam(box))
    assert seg.method == "sam" and seg.predicted_iou == pytest.approx(0.95) and seg.stability_score == 1.0
    assert ((seg.mask != truth).sum()) < 0.01 * truth.sum()


def test_sam_without_checkpoint_says_so(capture_of):
    _, cap = capture_of("bent_coupon", 320, 240)
    with pytest.raises(CaptureError, match="sam_checkpoint"):
        segment(cap, params=SegmentParams(method="sam"))
