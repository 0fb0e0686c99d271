"""What the scan did not see, the views that would see it, and the refusal that names it (#18.2)."""

import re

import numpy as np
import pytest
import shapely

from cellctl.core.errors import PlanError
from cellctl.perception.pipeline import perceive
from cellctl.perception.views import ViewParams, plan_views, propose_views, require_seen, seen_report
from cellctl.runtime.config import load_config
from fakes.scenes import intrinsics_for, make_scene, render, scene_capture

W, H = 640, 480


@pytest.fixture(scope="module")
def cfg():
    return load_config().config


@pytest.fixture(scope="module")
def vparams(cfg):
    return ViewParams.from_config(cfg)


def _perceive(cfg, caps):
    r = perceive(caps, cfg.perception)
    return r, [v.capture for v in r.views]


@pytest.fixture(scope="module")
def side_view(cfg):
    """The half cylinder seen from one side only: the far flank is behind the part's limb."""
    scene = make_scene("half_cylinder")
    caps = [scene_capture(scene, width=W, height=H, view=2, views=3)]
    return scene, caps, *_perceive(cfg, caps)


def _seen_share(scene, surface):
    _, p, w = scene.points_on_part(0.002)
    uvd = surface.project(p)
    inside = shapely.contains_xy(surface.domain, uvd[:, 0], uvd[:, 1]) & (np.abs(uvd[:, 2]) < 0.003)
    return float(w[inside].sum() / w.sum())


def test_a_panel_seen_head_on_needs_no_further_view(cfg, vparams):
    cap = scene_capture("bent_coupon", width=W, height=H)
    r, caps = _perceive(cfg, [cap])
    plan = plan_views(r.surface, caps, vparams)
    assert plan.proposals == ()
    assert plan.report.missing_area < 1e-4 and plan.report.open_edge_length < 0.005
    assert plan.report.seen_area == pytest.approx(plan.report.part_area, rel=0.01)


def test_a_hidden_flank_is_refused_by_name_when_no_view_can_reach_it(side_view, vparams):
    scene, _, r, caps = side_view
    assert _seen_share(scene, r.surface) < 0.8  # what one side view sees of a part wrapped 180 degrees
    with pytest.raises(PlanError) as err:
        plan_views(r.surface, caps, vparams, reach=lambda T: "beyond the arm's reach")
    msg = str(err.value)
    assert msg.startswith("the part is not seen well enough")
    assert re.search(r"the part may go on unseen past \d\.\d\d m of its outline near \(0\.\d+, -?0\.\d+, 0\.\d+\) m",
                     msg), msg
    assert "no camera view within the workspace and reach sees it" in msg
    # the edge it names is the limb: the surface there faces away from the one camera
    report = seen_report(r.surface, caps, vparams)
    edge = max((g for g in report.regions if g.kind == "open edge"), key=lambda g: g.length)
    assert edge.length > 0.25  # the limb runs the part's 0.3 m length
    assert edge.best_incidence > vparams.grazing_angle


def test_grazing_area_is_measured_and_named(side_view, vparams):
    scene, _, r, caps = side_view
    report = seen_report(r.surface, caps, vparams)
    R, L = scene.surface.radius, scene.surface.length
    # seen only past 70 degrees: the band from 70 degrees off this view to the limb at 90
    # (perspective moves the limb by a few degrees; the hole takes a little)
    band = R * np.radians(20.0) * L
    assert 0.5 * band < report.grazing_area < 1.6 * band
    with pytest.raises(PlanError, match=r"0\.0\d{3} m\^2 of 0\.0\d{3} m\^2 seen only past 70 deg incidence or not at all"):
        require_seen(report, vparams)


def test_proposals_stay_in_the_workspace_and_within_reach(side_view, vparams):
    scene, _, r, caps = side_view
    report = seen_report(r.surface, caps, vparams)
    free = ViewParams(**{**vparams.__dict__, "workspace_min": None, "workspace_max": None})
    unlimited = propose_views(r.surface, report, caps, free)
    assert unlimited
    y = [p.eye[1] for p in unlimited]
    # forbid the side the first proposal stands on: whatever is proposed stands elsewhere or nowhere
    side = np.sign(y[0])
    reach = lambda T: "that side of the cell is walled" if np.sign(T[1, 3]) == side else None
    for p in propose_views(r.surface, report, caps, free, reach=reach):
        assert np.sign(p.eye[1]) != side
    box = ViewParams(**{**vparams.__dict__, "workspace_min": (0.0, -0.3, 0.0), "workspace_max": (1.2, 0.3, 1.2)})
    for p in propose_views(r.surface, report, caps, box):
        assert np.all(p.eye >= box.workspace_min) and np.all(p.eye <= box.workspace_max)


def test_proposed_views_see_the_hidden_flank(side_view, cfg, vparams):
    """Round by round as the supervisor would: propose, capture, fuse, until the part is seen."""
    scene, caps, r, _ = side_view
    free = ViewParams(**{**vparams.__dict__, "workspace_min": None, "workspace_max": None})
    caps = list(caps)
    shares = [_seen_share(scene, r.surface)]
    for rnd in range(3):
        plan = plan_views(r.surface, [v.capture for v in r.views], free)
        if not plan.proposals:
            break
        for k, p in enumerate(plan.proposals):
            caps.append(render(scene, p.T_base_camera, intrinsics_for(W, H), seed=10 * rnd + k + 1))
        r, _ = _perceive(cfg, caps)
        shares.append(_seen_share(scene, r.surface))
    assert shares[0] < 0.8 and shares[-1] > 0.98, shares
    assert plan.proposals == (), "the part is seen well enough once the proposed views are in"
    require_seen(plan.report, free)
