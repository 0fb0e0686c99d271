"""`cellctl rework`: inspect after-pass captures of a part against the plan that was fired, and
plan the rework, offline, so an engineer can try the inspection on recorded scans.

    cellctl rework --plan PLAN.json [--before CAPTURE] --capture AFTER [--capture ...] --out DIR

writes DIR/residue.png (residue over the part, with the rework tiles), DIR/residue.json (areas per
layer, the references used, timings) and, when a rework pass is due, the rework plan: DIR/plan.json
(schema cellctl.plan/1, "kind": "rework", "follows": the plan it follows) with plan.png,
plan_3d.png and plan.script. It prints the residue area.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

from cellctl.core.errors import CellError


def register(sub) -> None:
    p = sub.add_parser("rework", help="inspect after-pass captures against a plan and plan the rework (offline)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", "-c", type=Path, default=None, help="cell config TOML (default: the simulated cell)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config key, e.g. --set inspect.margin=0.003 (repeatable)")
    p.add_argument("--plan", required=True, type=Path, help="the plan.json that was fired (a plan or a rework plan)")
    p.add_argument("--capture", action="append", required=True,
                   help="after-pass capture folder or recording, from the first scan's views (repeatable)")
    p.add_argument("--before", action="append", default=[],
                   help="the part's first scan (same views): references and shading learnt from it (repeatable)")
    p.add_argument("--out", "-o", required=True, type=Path, help="folder for residue.png, residue.json, plan.json")
    p.add_argument("--stack", default=None, help="coating stack (default: the plan's, else process.stack)")
    p.add_argument("--layer", default=None, help="the layer the fired plan was stripping (default: the plan's, else the top one)")
    p.add_argument("--pass", dest="pass_", type=int, default=None,
                   help="which pass over that layer the captures follow (default: the plan's, 1 for a first plan)")
    p.set_defaults(handler=cmd_rework)


def _pick_stack(config, plan, wanted: str | None) -> str:
    name = wanted or plan.meta.get("stack") or config.process.stack
    if name is None and len(config.stacks) == 1:
        name = next(iter(config.stacks))
    if name is None:
        known = ", ".join(sorted(config.stacks)) or "none in the config"
        raise CellError(f"which coating stack? give --stack or set process.stack (stacks: {known})")
    if name not in config.stacks:
        raise CellError(f"--stack: no stack named {name!r}; known: {', '.join(sorted(config.stacks)) or 'none'}")
    return name


def cmd_rework(args: argparse.Namespace) -> int:
    from rich.console import Console

    from cellctl.inspection.classify import InspectParams, References
    from cellctl.inspection.picture import draw_residue
    from cellctl.inspection.rework import inspect_pass, max_clip_vertices, part_domain, plan_digest
    from cellctl.perception.pipeline import perceive
    from cellctl.perception.sources import load_captures
    from cellctl.planning.outputs import write_plan_files
    from cellctl.planning.plan import load_plan
    from cellctl.planning.planner import PlanParams
    from cellctl.runtime import log
    from cellctl.runtime.config import load_config

    loaded = load_config(args.config, args.overrides)
    config = loaded.config
    log.configure(args.log_level or "warning", config.log.format)
    fired = load_plan(args.plan)
    stack = _pick_stack(config, fired, args.stack)
    refs = References.from_stack(config, stack)
    layer_name = args.layer or fired.meta.get("layer") or refs.names[0]
    try:
        layer = refs.index(layer_name)
    except ValueError as exc:
        raise CellError(f"--layer: {exc}") from None
    pass_ = args.pass_ if args.pass_ is not None else int(fired.meta.get("pass", 1)) if fired.kind == "rework" else 1
    if pass_ < 0:
        raise CellError(f"--pass: must be 0 or more, got {pass_}")
    t0 = time.perf_counter()
    captures = load_captures(args.capture)
    before = load_captures(args.before) if args.before else []
    t1 = time.perf_counter()
    surface = perceive(captures, config.perception).surface
    domain = part_domain(fired, surface)
    t2 = time.perf_counter()
    recipe = config.stacks[stack].layers[layer].recipe
    follows = {"plan": str(args.plan.resolve()), "sha256": plan_digest(fired), "kind": fired.kind,
               "layer": layer_name, "pass": pass_}
    ip, pp = InspectParams.from_config(config), PlanParams.from_config(config)
    result = inspect_pass(surface, captures, refs, layer, ip, pp, pass_=pass_, follows=follows, before=before,
                          domain=domain, recipe=recipe, max_vertices=max_clip_vertices(config))
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    plan = result.plan
    if plan is not None:
        plan = replace(plan, meta={**plan.meta, "stack": stack})
    files = [draw_residue(result.residue, out / "residue.png", plan, fired)]
    summary = {"stack": stack, **result.summary(), "follows": follows,
               "timing_s": {"load": round(t1 - t0, 3), "surface": round(t2 - t1, 3), **result.timings}}
    (out / "residue.json").write_text(json.dumps(summary, indent=1))
    files.append(out / "residue.json")
    stale = out / "plan.json"
    if plan is not None:
        files += list(write_plan_files(plan, out, config, title=f"Rework: {layer_name}, pass {pass_ + 1}").values())
    elif stale.exists():
        stale.unlink()  # an earlier run's rework plan must not be taken for this one's
    console = Console()
    s = result.residue.summary()
    console.print(f"residue area {s['residue_area_m2'] * 1e4:.2f} cm2 ({s['residue_fraction'] * 100:.2f} % of "
                  f"{s['part_area_m2'] * 1e4:.1f} cm2) of {layer_name} or above, in {s['residue_regions']} region(s), "
                  f"after pass {pass_}")
    if plan is not None:
        console.print(f"rework pass {pass_ + 1}: {len(plan.tiles)} tiles, "
                      f"{plan.metrics.get('ablated_area_m2', 0) * 1e4:.2f} cm2 rastered over a region of "
                      f"{s['rework_area_m2'] * 1e4:.2f} cm2 (residue + {ip.margin * 1000:g} mm margin)")
    elif s["residue_area_m2"] > 0:
        console.print(f"[yellow]no rework: pass {pass_} was the last of inspect.max_rework_passes = "
                      f"{ip.max_rework_passes}; the residue is reported in residue.png and residue.json")
    else:
        console.print(f"[green]nothing left of {layer_name}")
    console.print(f"inspection {result.timings['total']:.2f} s (observe {result.timings['observe']:.2f}, classify "
                  f"{result.timings['classify']:.2f}, plan {result.timings['plan']:.2f}); surface model {t2 - t1:.2f} s")
    for f in files:
        console.print(f"wrote {f}")
    return 0
