"""`cellctl fake capture`: write synthetic captures of a scene for `cellctl plan` and for tests,
as capture folders, or as RealSense recordings when OUT ends in .db3 (or .bag where the
installed pyrealsense2 can write it), each recording with its NAME.pose.json sidecar.

On a scene with a paint stack (layered_panel), ``--fire PLAN.json[@RECIPE]`` rasters a plan's tiles
on the simulated paint first (repeatable, in order; the recipe from the config, by default the
first layer's of the stack), so the capture is the after-pass scan `cellctl rework` inspects, and
``--truth`` writes what paint is really left (truth.json)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cellctl.core.errors import CellError
from drivers.capture_folder import write_capture
from fakes.scenes import SCENES, make_scene, scene_capture


def write_scene_captures(scene: str, out: Path, views: int = 1, width: int = 1024, height: int = 768,
                         noise: float = 0.0005, seed: int = 0, coating=None) -> list[Path]:
    written = []
    for k in range(views):
        cap = scene_capture(scene, width=width, height=height, view=k, views=views, depth_noise=noise, seed=seed + k,
                            coating=coating)
        if out.suffix.lower() in (".db3", ".bag"):
            from fakes.recording import write_recording

            dest = out if views == 1 else out.with_name(f"{out.stem}_view{k}{out.suffix}")
            written.append(write_recording([cap], dest))
        else:
            written.append(write_capture(cap, out if views == 1 else out / f"view_{k}"))
    return written


def _fired_coating(scene_name: str, fires: list[str], config):
    """The scene's paint after the given plans were rastered on it, in order."""
    from cellctl.planning.plan import load_plan
    from fakes.coating import CoatingState, Variation, fire_plan

    scene = make_scene(scene_name)
    if scene.coating is None:
        raise CellError(f"--fire: scene {scene_name} carries no paint stack (try layered_panel)")
    coating = CoatingState(scene, scene.coating, Variation.from_config(config.sim))
    stack = config.process.stack or next(iter(config.stacks), None)
    default = config.stacks[stack].layers[0].recipe if stack else None
    for item in fires:
        path, _, name = item.rpartition("@")
        if not path or name not in config.recipes:
            path, name = item, default
        if name is None:
            raise CellError("--fire: no recipe given (PLAN@RECIPE) and no stack in the config to take one from")
        recipe = config.recipes[name].laser_recipe(name)
        fire_plan(coating, load_plan(path), recipe, config.laser_limits.nominal_power)
    return coating


def _truth(coating) -> dict:
    top = coating.top_layer()
    area = coating.part_area()
    names = [layer.name for layer in coating.spec.layers] + [coating.spec.substrate]
    return {"part_area_m2": round(area, 8), "rastered_m2": round(coating.rastered_m2, 8),
            "bare_rastered_m2": round(coating.bare_rastered_m2, 8),
            "top_layer_m2": {n: round(coating.area_where(top == k), 8) for k, n in enumerate(names)}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cellctl fake capture", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default="bent_coupon", choices=sorted(SCENES))
    p.add_argument("--out", required=True, type=Path, help="a folder, or NAME.db3 for a RealSense recording")
    p.add_argument("--views", type=int, default=1)
    p.add_argument("--width", type=int, default=1024)
    p.add_argument("--height", type=int, default=768)
    p.add_argument("--noise", type=float, default=0.0005, help="depth noise, metres")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fire", action="append", default=[], metavar="PLAN[@RECIPE]",
                   help="raster this plan's tiles on the scene's paint first (repeatable, in order)")
    p.add_argument("--truth", action="store_true", help="also write OUT's truth.json: the paint really left")
    p.add_argument("--config", "-c", type=Path, default=None, help="cell config with the recipes (default: the simulated cell)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set sim.coating.patches=8")
    args = p.parse_args(argv)
    coating = None
    if args.fire or args.truth:
        from cellctl.runtime.config import load_config

        config = load_config(args.config, args.overrides).config
        if args.fire:
            coating = _fired_coating(args.scene, args.fire, config)
        else:
            from fakes.coating import CoatingState, Variation

            scene = make_scene(args.scene)
            if scene.coating is None:
                raise CellError(f"--truth: scene {args.scene} carries no paint stack")
            coating = CoatingState(scene, scene.coating, Variation.from_config(config.sim))
    written = write_scene_captures(args.scene, args.out, args.views, args.width, args.height, args.noise, args.seed,
                                   coating=coating)
    for path in written:
        print(f"wrote {path}")
    if args.truth and coating is not None:
        dest = (args.out.parent if args.out.suffix else args.out) / "truth.json"
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_text(json.dumps(_truth(coating), indent=1))
        print(f"wrote {dest}")
    return 0
