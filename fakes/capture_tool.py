"""`cellctl fake capture`: write synthetic captures of a scene for `cellctl plan` and for tests,
as capture folders, or as RealSense recordings when OUT ends in .db3 (or .bag where the
installed pyrealsense2 can write it), each recording with its NAME.pose.json sidecar."""

from __future__ import annotations

import argparse
from pathlib import Path

from drivers.capture_folder import write_capture
from fakes.scenes import SCENES, scene_capture


def write_scene_captures(scene: str, out: Path, views: int = 1, width: int = 1024, height: int = 768,
                         noise: float = 0.0005, seed: int = 0) -> list[Path]:
    written = []
    for k in range(views):
        cap = scene_capture(scene, width=width, height=height, view=k, views=views, depth_noise=noise, seed=seed + k)
        if out.suffix.lower() in (".db3", ".bag"):
            from fakes.recording import write_recording

            dest = out if views == 1 else out.with_name(f"{out.stem}_view{k}{out.suffix}")
            written.append(write_recording([cap], dest))
        else:
            written.append(write_capture(cap, out if views == 1 else out / f"view_{k}"))
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cellctl fake capture", description=__doc__)
    p.add_argument("--scene", default="bent_coupon", choices=sorted(SCENES))
    p.add_argument("--out", required=True, type=Path, help="a folder, or NAME.db3 for a RealSense recording")
    p.add_argument("--views", type=int, default=1)
    p.add_argument("--width", type=int, default=1024)
    p.add_argument("--height", type=int, default=768)
    p.add_argument("--noise", type=float, default=0.0005, help="depth noise, metres")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    for path in write_scene_captures(args.scene, args.out, args.views, args.width, args.height, args.noise, args.seed):
        print(f"wrote {path}")
    return 0
