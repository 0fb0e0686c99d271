"""`cellctl fake laser-marks`: run the laser focus and TCP calibration on the simulated cell, as the
supervised run would: capture the blank coupon, measure its face, fire every planned cross with the
fake laser (marks recorded from the TRUE laser frame and focal length, ``sim.truth``), capture the
coupon again, and write the session ``cellctl calibrate laser --from`` solves.

``--out DIR`` gets ``before/``, ``after/``, ``marks.json`` and ``truth.json`` (the true focal
length and laser frame, for checking; cellctl never reads it).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from cellctl.calibration.laser import LaserSession, coupon_half_size, coupon_view, measure_coupon, plan_marks, write_laser_session
from cellctl.core import geometry
from cellctl.core.errors import CellError
from fakes.world import SimClock, SimWorld


def _with(config, **truth):
    sim = config.sim.model_copy(update={"truth": config.sim.truth.model_copy(update=truth), "time_scale": 0.0,
                                        "scene": "flat_coupon"})
    return config.model_copy(update={"sim": sim})


def record_laser_session(config, out: str | Path | None = None) -> tuple[LaserSession, dict]:
    """The whole run on a flat coupon at ``calibration.laser.coupon``; returns (session, truth)."""
    from fakes.compose import open_fake, sim_context
    from fakes.marks import true_frames
    from fakes.scenes import make_scene

    params = config.calibration.laser
    if params.coupon is None:
        raise CellError("calibration.laser.coupon: where the test coupon lies is needed for the marks")
    coupon = np.asarray(params.coupon, dtype=float)
    config = _with(config, record_marks=True, board=False)
    world = SimWorld.build(config.sim, SimClock(0.0))
    world._scene = make_scene("flat_coupon").with_pose(coupon)
    ctx = sim_context(config, world=world)
    robot = open_fake("robot", config, ctx)
    laser = open_fake("laser", config, ctx)
    camera = open_fake("camera", config, ctx)
    T_fl, T_fc = config.T_flange_laser, config.T_flange_camera
    robot.set_tool(T_fl, config.limits.payload)

    def settle(pose) -> tuple[float, ...]:
        robot.move_linear(pose, config.limits.speed, config.limits.acceleration)
        return robot.read_state().tcp_pose

    def capture():
        actual = settle(view_pose)
        return camera.capture(geometry.pose_to_matrix(actual) @ geometry.invert(T_fl) @ T_fc, 5.0)

    view_pose, _ = coupon_view(coupon, params.view_distance, T_fc, T_fl)
    before = capture()
    T_face = measure_coupon(before, coupon, coupon_half_size(params))
    marks = plan_marks(T_face, config.laser.focal_length, params)
    fired = {}
    for m in marks:
        fired[m.index] = settle(m.pose)
        laser.load_pattern(m.pattern)
        laser.arm()
        laser.fire()
        while laser.read_state().busy:
            pass
        laser.emission_off()
    after = capture()
    session = LaserSession(before, after, tuple(marks), T_face, config.laser.focal_length, T_fl, fired)
    T_true, f_true = true_frames(config.sim.truth, config.T_flange_laser, config.laser.focal_length)
    truth = {"focal_length": f_true, "T_flange_laser": T_true.tolist(),
             "tcp_flange": (T_true @ np.r_[0.0, 0.0, f_true, 1.0])[:3].tolist(),
             "marks": [{"index": i, "defocus": a.defocus, "spot": a.spot}
                       for i, a in enumerate(camera.marks.ablations)]}
    if out is not None:
        out = Path(out)
        write_laser_session(session, out)
        (out / "truth.json").write_text(json.dumps(truth, indent=2))
    return session, truth


def main(argv: list[str] | None = None) -> int:
    from cellctl.runtime.config import load_config

    p = argparse.ArgumentParser(prog="cellctl fake laser-marks", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", "-c", default=None, help="cell config TOML (default: the simulated cell)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config key, e.g. --set sim.truth.focal_length_error=0.0008")
    p.add_argument("--out", required=True, type=Path, help="folder for the session")
    args = p.parse_args(argv)
    config = load_config(args.config, args.overrides).config
    session, truth = record_laser_session(config, args.out)
    print(f"fired {len(session.marks)} marks; wrote {args.out} (true focal length {truth['focal_length'] * 1000:.3f} mm "
          f"in {args.out / 'truth.json'})")
    return 0
