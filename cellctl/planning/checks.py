"""Checks a plan file must pass before any of its tiles fires: the same a fresh plan gets.

A plan.json made yesterday, on another cell or by hand has been through no planner here: its laser
parameters must be this cell's, every operation point inside the workspace and within the robot's
reach. Each refusal is one line naming the tile (by the number plan.png shows) and the reason.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from cellctl.core.errors import PlanError
from cellctl.planning.plan import Plan

ReachCheck = Callable[[Sequence[float]], "str | None"]

FOCAL_TOLERANCE = 1e-4  # metres: a plan for another focal length puts every tile out of focus


def check_plan(plan: Plan, *, focal_length: float, depth_of_field: float, max_tile: float,
               workspace_min: Sequence[float], workspace_max: Sequence[float], reach: ReachCheck | None = None,
               source: str = "plan") -> None:
    """Raise PlanError on the first thing that makes ``plan`` unsafe or wrong on this cell."""
    if not plan.tiles:
        raise PlanError(f"{source}: the plan has no tiles")
    if abs(plan.focal_length - focal_length) > FOCAL_TOLERANCE:
        raise PlanError(f"{source}: planned for a focal length of {plan.focal_length * 1000:.2f} mm, this cell's "
                        f"laser.focal_length is {focal_length * 1000:.2f} mm")
    if plan.depth_of_field > depth_of_field + 1e-9:
        raise PlanError(f"{source}: planned for a depth of field of {plan.depth_of_field * 1000:.2f} mm, more than "
                        f"this cell's laser.depth_of_field {depth_of_field * 1000:.2f} mm")
    lo, hi = np.asarray(workspace_min, dtype=float), np.asarray(workspace_max, dtype=float)
    for number, t in plan.numbered():
        where = f"{source}: tile #{number} ({t.id}, pass {t.pass_})"
        if t.size > max_tile + 1e-9:
            raise PlanError(f"{where}: {t.size * 1000:.1f} mm square, larger than the scan head's field "
                            f"{max_tile * 1000:.1f} mm")
        p = np.asarray(t.pose[:3])
        if np.any(p < lo) or np.any(p > hi):
            raise PlanError(f"{where}: operation point {np.round(p, 3).tolist()} is outside the workspace box "
                            "(limits.workspace_min/max)")
    if reach is not None:
        asked: set[tuple[float, ...]] = set()
        for number, t in plan.numbered():
            if tuple(t.pose) in asked:
                continue  # the same pose in a later pass: asked once
            asked.add(tuple(t.pose))
            why = reach(t.pose)
            if why:
                raise PlanError(f"{source}: tile #{number} ({t.id}, pass {t.pass_}): unreachable: {why}")


def check_plan_for(plan: Plan, config, reach: ReachCheck | None = None, source: str = "plan") -> None:
    """``check_plan`` against a cell config's laser and limits."""
    laser, limits = config.laser, config.limits
    check_plan(plan, focal_length=laser.focal_length, depth_of_field=laser.depth_of_field,
               max_tile=getattr(laser, "max_field", None) or laser.tile_size,
               workspace_min=limits.workspace_min, workspace_max=limits.workspace_max, reach=reach, source=source)
