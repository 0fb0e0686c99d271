"""From captures to a checked plan: plausibility, perception, keep-out zones, planning. The one
sequence `cellctl plan` and the daemon's planner worker both run."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from cellctl.planning import keepout, plausibility
from cellctl.planning.plan import Plan


@dataclass(frozen=True, eq=False)
class Planned:
    plan: Plan | None  # None: further views are wanted first (``proposals``)
    perception: Any  # cellctl.perception.pipeline.Perception
    zones: tuple[keepout.SurfaceZone, ...]
    proposals: tuple = ()  # cellctl.perception.views.ViewProposal: what the captures did not see well
    seen: Any = None  # cellctl.perception.views.SeenReport, where the views were judged


def plan_captures(captures: Sequence, config, prompts: Sequence | None = None,
                  keepouts: Sequence[keepout.KeepOut] | Any = (), keepout_source: str = "keepouts",
                  views: str = "off") -> Planned:
    """``keepouts``: parsed zones, or their JSON form (a job's ``keepouts``). Raises PlanError or
    CaptureError with one line naming the capture, the zone or the key. ``views``: "off" (plan
    from what there is), "propose" (a part not seen well enough gets no plan but the camera views
    that would see it, when there are any), "final" (no more views will come: a part not seen well
    enough is refused, naming the area missing)."""
    from cellctl.perception.pipeline import check_fit, perceive
    from cellctl.planning.measured import with_measured_figures
    from cellctl.planning.planner import PlanParams, plan_surface

    zones = (tuple(keepouts) if all(isinstance(z, keepout.KeepOut) for z in keepouts or ())
             else keepout.parse_keepouts(keepouts, keepout_source))
    plausibility.check_captures(captures, config.camera, config.limits)
    keepout.check_captures(zones, captures, keepout_source)
    result = perceive(captures, config.perception, prompts)
    check_fit(result.surface, config.perception)
    seen = [v.capture for v in result.views]  # after registration
    plausibility.check_part(result.surface, seen, config.camera)
    report = None
    if views != "off":
        from cellctl.perception.views import ViewParams, plan_views

        vplan = plan_views(result.surface, seen, ViewParams.from_config(config), final=views == "final")
        report = vplan.report
        if vplan.proposals:
            return Planned(None, result, (), vplan.proposals, report)
    on_surface = keepout.cast_zones(zones, result.surface, seen, config.plan.keepout_margin, source=keepout_source)
    plan = plan_surface(result.surface, PlanParams.from_config(config), keepouts=on_surface)
    plausibility.check_plan(plan, config.limits, config.plan.max_view_angle, seen)
    plan = with_measured_figures(plan, result.measured)  # the plan's figures against the data too (#18.4)
    return Planned(plan, result, on_surface, (), report)
