"""`cellctl fake capture`: write synthetic captures of a scene, as capture folders (and RealSense
recordings where pyrealsense2 can write them), for `cellctl plan` and for tests."""

from __future__ import annotations

import argparse
from pathlib import Path

from cellctl import geometry
from drivers.capture_folder import write_capture
from fakes.scenes import SCENES, intrinsics_for, make_scene, render


def write_scene_captures(scene_name: str, out: Path, views: int = 1, width: int = 1024, height: int = 768,
                         noise: float = 0.0005, seed: int = 0, up=(0.0, 0.0, 1.0)) -> list[Path]:
    scene = make_scene(scene_name)
    folders = []
    for k, (eye, target) in enumerate(scene.views(views)):
        T = geometry.look_at(eye, target, up)
        cap = render(scene, T, intrinsics_for(width, height), depth_noise=noise, seed=seed + k)
        folder = out if views == 1 else out / f"view_{k}"
        folders.append(write_capture(cap, folder))
    return folders


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cellctl fake capture", description=__doc__)
    p.add_argument("--scene", default="bent_coupon", choices=sorted(SCENES))
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--views", type=int, default=1)
    p.add_argument("--width", type=int, default=1024)
    p.add_argument("--height", type=int, default=768)
    p.add_argument("--noise", type=float, default=0.0005, help="depth noise, metres")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    for folder in write_scene_captures(args.scene, args.out, args.views, args.width, args.height, args.noise, args.seed):
        print(f"wrote {folder}")
    return 0
