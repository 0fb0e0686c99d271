"""The files a plan leaves for people and robots: plan.json, plan.png, plan_3d.png, plan.script."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cellctl.planning.picture import draw_plan, draw_plan_3d
from cellctl.planning.plan import Plan
from cellctl.planning.urscript import urscript


def write_plan_files(plan: Plan, out_dir: str | Path, config, cloud: np.ndarray | None = None,
                     title: str = "") -> dict[str, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {"plan": plan.save(out / "plan.json")}
    files["picture"] = draw_plan(plan, out / "plan.png", title)
    files["picture_3d"] = draw_plan_3d(plan, out / "plan_3d.png", cloud)
    script = urscript(plan, config.T_flange_laser, config.limits.speed, config.limits.acceleration,
                      config.export.fire_output, config.export.done_input, config.laser.tile_time)
    (out / "plan.script").write_text(script)
    files["script"] = out / "plan.script"
    return files
