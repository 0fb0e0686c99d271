"""`cellctl fake calibration-captures`: record a hand-eye calibration session on the simulated cell,
as ``cellctl calibrate camera`` on a real cell would: the poses the calibration generates around the
board, a frame at each from the camera's TRUE pose (``sim.truth.camera_error`` off the nominal), and
a capture folder per station whose camera.json carries the robot's ``T_base_flange``.

``--out DIR`` gets ``station_00`` ... and ``truth.json`` (the true ``T_flange_camera``, for checking a
solve; cellctl never reads it).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from cellctl.calibration.board import Board
from cellctl.calibration.captures import write_station
from cellctl.calibration.poses import CalibrationPose, generate
from cellctl.core import geometry
from cellctl.core.errors import CellError


def _with_truth(config, **truth):
    sim = config.sim.model_copy(update={"truth": config.sim.truth.model_copy(update=truth)})
    return config.model_copy(update={"sim": sim})


def simulated_cell(config):
    """(robot, camera) fakes of one simulated world, with the board standing in the cell."""
    from fakes.compose import open_fake, sim_context

    config = _with_truth(config, board=True)
    ctx = sim_context(config)
    robot = open_fake("robot", config, ctx)
    camera = open_fake("camera", config, ctx)
    return config, robot, camera


def session_poses(config, robot, camera, count: int | None = None) -> list[CalibrationPose]:
    cal = config.calibration
    if cal.board.pose is None:
        raise CellError("calibration.board.pose: where the board stands is needed to plan the poses around it")
    lim = config.limits
    return generate(Board.from_config(cal.board), np.asarray(cal.board.pose), camera.intrinsics, config.T_flange_camera,
                    config.T_flange_laser, robot.check_reachable, count=count or cal.camera.poses,
                    distance=tuple(cal.camera.distance), cone=cal.camera.cone, roll=cal.camera.roll,
                    workspace=(lim.workspace_min, lim.workspace_max))


def record_camera_session(config, out: str | Path, count: int | None = None, with_part: bool = False) -> dict:
    """Write one station folder per generated pose under ``out``; returns the truth. The board is
    rendered on its own plate unless ``with_part`` (the whole cell: several times slower)."""
    from fakes.board import render_board
    from fakes.scenes import L515_DEPTH_SCALE

    out = Path(out)
    config, robot, camera = simulated_cell(config)
    poses = session_poses(config, robot, camera, count)
    robot.set_tool(config.T_flange_laser, config.limits.payload)
    for p in poses:
        # the robot goes where the nominal frames say; the camera is wherever it truly is
        T_base_flange = geometry.pose_to_matrix(p.tool_pose) @ geometry.invert(config.T_flange_laser)
        T_believed = T_base_flange @ config.T_flange_camera
        if with_part:
            cap = camera.capture(T_believed, 5.0)
        else:
            cap = render_board(camera.board, camera.T_base_board, camera.true_pose(T_believed), camera.intrinsics,
                               L515_DEPTH_SCALE, config.sim.depth_noise, seed=config.sim.seed + p.index)
            cap = replace(cap, T_base_camera=T_believed)
        write_station(cap, T_base_flange, out / f"station_{p.index:02d}")
    truth = {"T_flange_camera": (config.T_flange_camera @ camera.error).tolist(),
             "nominal_T_flange_camera": config.T_flange_camera.tolist(),
             "stations": len(poses), "depth_noise": config.sim.depth_noise}
    (out / "truth.json").write_text(json.dumps(truth, indent=2))
    return truth


def main(argv: list[str] | None = None) -> int:
    from cellctl.runtime.config import load_config

    p = argparse.ArgumentParser(prog="cellctl fake calibration-captures", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", "-c", default=None, help="cell config TOML (default: the simulated cell)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config key, e.g. --set sim.truth.camera_error=[0.003,0,0,0,0.02,0]")
    p.add_argument("--out", required=True, type=Path, help="folder for the station folders")
    p.add_argument("--poses", type=int, default=None, help="stations (default: calibration.camera.poses)")
    p.add_argument("--with-part", action="store_true", help="render the part and fixture behind the board too (slower)")
    args = p.parse_args(argv)
    config = load_config(args.config, args.overrides).config
    truth = record_camera_session(config, args.out, args.poses, args.with_part)
    print(f"wrote {truth['stations']} calibration captures to {args.out} (true T_flange_camera in {args.out / 'truth.json'})")
    return 0
