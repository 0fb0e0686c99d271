"""Calibration benchmark on the simulated cell: each calibration's run time and accuracy against the
simulated truth, with the uncalibrated (nominal) figures of the same run as the baseline.

- hand-eye: 15 stations around the board, the true camera 5 mm / 2 deg off nominal, 0.5 mm depth
  noise; every calibrateHandEye method's error, and PnP without the depth refinement;
- laser: 11 crosses, the true focal length 1.2 mm long and the beam 0.5 mm off axis, turned 0.57 deg;
- standoff checks: the bent coupon bumped after the scan, every tile checked; fired as planned
  (today) against checked and corrected;
- re-registration: the part re-clamped 10 mm and 3 deg; remaining tiles against where they belong.

Cell time is estimated from the robot's path at ``limits.speed`` plus settle and capture times.

    .venv/bin/python benches/bench_calibration.py [--quick]    (--quick: 640x480 images)
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cellctl.calibration import handeye
from cellctl.calibration.board import Board
from cellctl.calibration.camera import board_poses, calibrate
from cellctl.calibration.captures import read_session
from cellctl.core import geometry
from cellctl.runtime import log
from cellctl.runtime.config import load_config

CAMERA_ERROR = "[0.003, -0.004, 0.0, 0.02, -0.025, 0.01]"
LASER_TRUTH = ["sim.truth.focal_length_error=0.0012", "sim.truth.laser_error=[0.0004, -0.0003, 0.0, 0.0, 0.0, 0.01]"]


def _err(T, truth) -> tuple[float, float]:
    dp, da = geometry.pose_distance(geometry.matrix_to_pose(np.asarray(T)), geometry.matrix_to_pose(np.asarray(truth)))
    return dp * 1000, float(np.degrees(da))


def _path_time(points, speed: float) -> float:
    p = np.asarray(points)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum() / speed)


def hand_eye(size: list[str]) -> None:
    from fakes.calibration_tool import record_camera_session, session_poses, simulated_cell

    print("== hand-eye calibration: 15 stations, true camera 5 mm / 2 deg off nominal, 0.5 mm depth noise ==")
    loaded = load_config(None, [f"sim.truth.camera_error={CAMERA_ERROR}", "sim.depth_noise=0.0005", *size])
    c = loaded.config
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        truth = record_camera_session(c, tmp, 15)
        t_render = time.perf_counter() - t0
        stations = read_session(tmp)
        board = Board.from_config(c.calibration.board)
        t0 = time.perf_counter()
        cal = calibrate(board, stations, c.calibration.camera, c.T_flange_camera)
        t_solve = time.perf_counter() - t0
        # every method on its own, and PnP alone, against the truth
        used, poses, _ = board_poses(board, stations, True, c.calibration.camera.min_corners)
        used_pnp, poses_pnp, _ = board_poses(board, stations, False, c.calibration.camera.min_corners)
    T_true = truth["T_flange_camera"]
    _, robot, camera = simulated_cell(c)
    tour = session_poses(c, robot, camera, 15)
    cell_s = _path_time([p.tool_pose[:3] for p in tour], c.limits.speed) + 15 * (c.camera.settle_time + 0.5)
    nominal = _err(c.T_flange_camera, T_true)
    got = _err(cal.T_flange_camera, T_true)
    print(f"{'':28s} {'error mm':>9s} {'error deg':>10s}")
    print(f"{'nominal (baseline)':28s} {nominal[0]:9.3f} {nominal[1]:10.4f}")
    r = handeye.solve([s.T_base_flange for s in used], [p.T_camera_board for p in poses], board)
    for name, X in r.candidates.items():
        e = _err(X, T_true)
        print(f"{name:28s} {e[0]:9.3f} {e[1]:10.4f}   board scatter {r.scores[name] * 1000:.4f} mm RMS")
    pnp = handeye.solve([s.T_base_flange for s in used_pnp], [p.T_camera_board for p in poses_pnp], board)
    e = _err(pnp.T_flange_camera, T_true)
    print(f"{'PnP only, no depth':28s} {e[0]:9.3f} {e[1]:10.4f}")
    print(f"{'kept: ' + cal.result.method + (' refined' if cal.result.refined else ''):28s} {got[0]:9.3f} {got[1]:10.4f}"
          f"   goal 0.5 mm / 0.1 deg")
    print(f"board-in-base spread: RMS {cal.result.rms * 1000:.3f} mm, worst {cal.result.worst_position * 1000:.3f} mm / "
          f"{cal.result.worst_angle:.4f} deg")
    print(f"time: render {t_render:.1f} s (simulation), detect + solve {t_solve:.2f} s; cell time ~{cell_s:.0f} s "
          f"(tour at {c.limits.speed} m/s, settle {c.camera.settle_time} s + 0.5 s capture per station)")


def laser(size: list[str]) -> None:
    from cellctl.calibration.laser import plan_marks, solve_laser
    from fakes.laser_marks_tool import record_laser_session

    print("\n== laser focus and TCP: 11 crosses, true focal length +1.2 mm, beam 0.5 mm off axis, 0.57 deg turn ==")
    c = load_config(None, [*LASER_TRUTH, *size]).config
    t0 = time.perf_counter()
    session, truth = record_laser_session(c)
    t_sim = time.perf_counter() - t0
    t0 = time.perf_counter()
    cal = solve_laser(session, c)
    t_solve = time.perf_counter() - t0
    tcp_true = np.asarray(truth["tcp_flange"])
    print(f"{'':20s} {'focal err mm':>13s} {'TCP err mm':>11s}")
    print(f"{'nominal (baseline)':20s} {abs(c.laser.focal_length - truth['focal_length']) * 1000:13.3f} "
          f"{np.linalg.norm(cal.nominal_tcp() - tcp_true) * 1000:11.3f}")
    print(f"{'calibrated':20s} {abs(cal.focal_length - truth['focal_length']) * 1000:13.3f} "
          f"{np.linalg.norm(cal.tcp() - tcp_true) * 1000:11.3f}   goal 0.3 mm / 0.5 mm")
    print(f"fit sigma {cal.focal_sigma * 1000:.3f} mm; turn {cal.turn:+.3f} deg (true {np.degrees(0.01):+.3f})")
    marks = plan_marks(session.T_base_coupon, c.laser.focal_length, c.calibration.laser)
    path = [p[:3] for p in [session.marks[0].pose, *[m.pose for m in marks]]]
    cell_s = _path_time(path, c.limits.speed) + len(marks) * (0.3 + 0.2) + 2 * (c.camera.settle_time + 0.5)
    print(f"time: simulation {t_sim:.1f} s, solve {t_solve:.2f} s; cell time ~{cell_s:.0f} s "
          "(marks at 0.3 s settle + 0.2 s firing each, two captures)")


def standoff() -> None:
    from cellctl.calibration.standoff import SensorGeometry, check_tile, expected_on_surface
    from cellctl.planning.planner import PlanParams, plan_surface
    from fakes.compose import open_fake, sim_context
    from fakes.fixture import Fixture
    from fakes.scenes import cast_rays

    print("\n== standoff checks before each tile, bent coupon bumped after the scan (DOF 4 mm, touch-up 1.5 mm) ==")
    print(f"{'bump (part frame)':30s} {'tiles':>5s} {'today out of DOF':>17s} {'refused':>8s} {'corrected':>10s} "
          f"{'worst fired mm':>15s} {'check ms':>9s}")
    for label, shift in (("none", [0, 0, 0, 0, 0, 0]), ("1 mm along the normal", [0, 0, -0.001, 0, 0, 0]),
                         ("3 mm along the normal", [0, 0, -0.003, 0, 0, 0]),
                         ("0.6 deg about an edge", [0, 0, -0.0016, 0, 0.0105, 0])):
        c = load_config(None, ["sim.time_scale=0", f"sim.truth.part_shift={shift}"]).config
        ctx = sim_context(c)
        robot = open_fake("robot", c, ctx)
        sensors = open_fake("distance_sensors", c, ctx)
        world = sensors.world
        surface = world.scene.surface_model()
        plan = plan_surface(surface, PlanParams.from_config(c))
        Fixture.of(world).faults.inject("part_shifted")
        robot.set_tool(c.T_flange_laser, 1.0)
        geom = SensorGeometry.from_config(c.distance_sensors)
        tu = c.limits.touch_up
        out = refused = fixed = 0
        worst = 0.0
        times = []
        for t in plan.tiles:
            s0 = plan.focal_length + t.focus_offset

            def defocus(pose) -> float:
                T = geometry.pose_to_matrix(pose)
                d, _ = cast_rays(world.scene, T[:3, 3], T[:3, 2][None])
                return float(d[0] - s0)

            out += abs(defocus(t.pose)) > c.laser.depth_of_field / 2
            robot.move_linear(t.pose, 0.25, 1.2)
            actual = robot.read_state().tcp_pose
            reading = sensors.read().distances
            t0 = time.perf_counter()
            T_flange = geometry.pose_to_matrix(actual) @ geometry.invert(c.T_flange_laser)
            chk = check_tile(t.id, t.pose, s0, actual, c.T_flange_laser, reading,
                             expected_on_surface(surface, geom, T_flange), geom, tu.standoff, tu.angle)
            times.append(time.perf_counter() - t0)
            if chk.ok:
                fixed += 1
                worst = max(worst, abs(defocus(chk.corrected_pose)))
            else:
                refused += 1
        print(f"{label:30s} {len(plan.tiles):5d} {out:17d} {refused:8d} {fixed:10d} {worst * 1000:15.3f} "
              f"{np.median(times) * 1000:9.2f}")


def reregistration() -> None:
    from cellctl.calibration.reregister import move_tiles, register_plan
    from cellctl.perception.pipeline import perceive
    from cellctl.planning.planner import PlanParams, plan_surface
    from fakes.compose import open_fake
    from fakes.fixture import Fixture

    print("\n== re-registration of a part re-clamped 10 mm / 3 deg (one 1024x768 view per scan) ==")
    print(f"{'scene':14s} {'baseline max mm':>16s} {'after max mm':>13s} {'mean mm':>8s} {'fitness':>8s} {'seconds':>8s}")
    reclamp = geometry.pose_to_matrix([0.007, -0.0065, 0.0025, 0.004, -0.006, np.radians(3.0)])
    for name in ("bent_coupon", "holes_panel", "saddle_panel"):
        c = load_config(None, [f"sim.scene={name}"]).config
        cam = open_fake("camera", c)

        def scan():
            caps = [cam.capture(geometry.look_at(v.eye, v.target, c.up), 5.0) for v in c.camera.views]
            return perceive(caps, c.perception)

        first = scan()
        plan = plan_surface(first.surface, PlanParams.from_config(c))
        T0 = cam.world.scene.T_base_part.copy()
        Fixture.of(cam.world).reclamp(reclamp)
        second = scan()
        T_true = cam.world.scene.T_base_part @ geometry.invert(T0)
        t0 = time.perf_counter()
        reg = register_plan(plan, second.surface)
        moved = move_tiles(plan, reg, set())
        dt = time.perf_counter() - t0
        w_old = np.array([t.waypoint for t in plan.tiles])
        belongs = geometry.transform_points(T_true, w_old)
        base = np.linalg.norm(w_old - belongs, axis=1)
        err = np.linalg.norm(np.array([t.waypoint for t in moved.tiles]) - belongs, axis=1)
        print(f"{name:14s} {base.max() * 1000:16.2f} {err.max() * 1000:13.3f} {err.mean() * 1000:8.3f} "
              f"{reg.fitness:8.3f} {dt:8.2f}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="640x480 images for the hand-eye and laser runs")
    args = ap.parse_args()
    log.configure("error", "console")
    size = ["camera.width=640", "camera.height=480"] if args.quick else []
    hand_eye(size)
    laser(size)
    standoff()
    reregistration()


if __name__ == "__main__":
    main()
