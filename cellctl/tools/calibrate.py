"""`cellctl calibrate camera | laser | poses | marks`: solve a recorded calibration session offline and
write the calibration file the config points to; list a run's poses and marks for approval
(docs/calibration.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def _config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", "-c", type=Path, default=None, help="cell config TOML (default: the simulated cell)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config key (repeatable)")


def _out_dir(loaded, out: str | None) -> Path:
    return Path(out) if out else loaded.base_dir / loaded.config.calibration.out_dir


def cmd_camera(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from cellctl.calibration import store
    from cellctl.calibration.board import Board
    from cellctl.calibration.camera import calibrate
    from cellctl.calibration.captures import read_session
    from cellctl.runtime.config import load_config

    loaded = load_config(args.config, args.overrides)
    config = loaded.config
    stations = read_session(args.source)
    cal = calibrate(Board.from_config(config.calibration.board), stations, config.calibration.camera,
                    config.T_flange_camera)
    path = store.write(_out_dir(loaded, args.out), "camera", cal.body(), cell=config.cell.id)
    console = Console()
    r = cal.result
    table = Table(title=f"hand-eye from {len(r.residuals)} of {len(stations)} captures: {r.method}"
                        + (" refined" if r.refined else ""), title_justify="left")
    for col in ("station", "board offset", "board turn", "corner RMS"):
        table.add_column(col, justify="right" if col != "station" else "left")
    for p in r.residuals:
        table.add_row(p.station, f"{p.position * 1000:.3f} mm", f"{p.angle:.4f} deg", f"{p.corners_rms * 1000:.3f} mm")
    console.print(table)
    for s in cal.stations:
        if not s.used:
            console.print(f"[yellow]left out {s.name}: {s.why}")
    console.print("methods (RMS corner residual): "
                  + ", ".join(f"{k} {v * 1000:.4f} mm" for k, v in sorted(r.scores.items(), key=lambda kv: kv[1])))
    change = cal.change()
    if change:
        console.print(f"T_flange_camera moves {change[0] * 1000:.2f} mm / {change[1]:.3f} deg from the config's")
    console.print(f"wrote {path} (id {store.read(path)['id']}); point frames.calibration at it to use it")
    return 0


def cmd_laser(args: argparse.Namespace) -> int:
    from rich.console import Console

    from cellctl.calibration import store
    from cellctl.calibration.laser import read_laser_session, solve_laser
    from cellctl.runtime.config import load_config

    loaded = load_config(args.config, args.overrides)
    config = loaded.config
    session = read_laser_session(args.source)
    cal = solve_laser(session, config)
    path = store.write(_out_dir(loaded, args.out), "laser", cal.body(), cell=config.cell.id)
    console = Console()
    for line in cal.summary():
        console.print(line)
    console.print(f"wrote {path} (id {store.read(path)['id']}); point frames.calibration at it to use it")
    return 0


def _intrinsics(config, capture: Path | None):
    from cellctl.core.types import CameraIntrinsics

    if capture is not None:
        from drivers.capture_folder import intrinsics_from, read_json_object

        data = read_json_object(capture / "camera.json", "camera intrinsics")
        return intrinsics_from(data, str(capture / "camera.json"))[0]
    w, h = config.camera.width, config.camera.height
    fx = (w / 2) / float(np.tan(np.radians(70.0) / 2))  # a 70 degree lens until a capture says otherwise
    return CameraIntrinsics(w, h, fx, fx, (w - 1) / 2, (h - 1) / 2)


def cmd_poses(args: argparse.Namespace) -> int:
    from cellctl.calibration.board import Board
    from cellctl.calibration.poses import generate
    from cellctl.core.errors import CellError
    from cellctl.runtime.config import load_config

    config = load_config(args.config, args.overrides).config
    cal = config.calibration
    if cal.board.pose is None:
        raise CellError("calibration.board.pose: where the board stands is needed to plan the poses around it")
    lim = config.limits
    poses = generate(Board.from_config(cal.board), np.asarray(cal.board.pose), _intrinsics(config, args.capture),
                     config.T_flange_camera, config.T_flange_laser, lambda pose: None, count=args.count or cal.camera.poses,
                     distance=tuple(cal.camera.distance), cone=cal.camera.cone, roll=cal.camera.roll,
                     workspace=(lim.workspace_min, lim.workspace_max))
    print(f"{len(poses)} calibration poses around the board (laser tool poses; the robot checks its reach when the run starts):")
    for p in poses:
        print(p.describe())
    return 0


def cmd_marks(args: argparse.Namespace) -> int:
    import json

    from cellctl.calibration.laser import sequence
    from cellctl.runtime.config import load_config

    config = load_config(args.config, args.overrides).config
    seq = sequence(config)
    if args.json:
        print(json.dumps(seq, indent=1))
        return 0
    print(f"capture the blank coupon from tool pose {[round(x, 4) for x in seq['capture_pose']]}, measure its face;")
    print(f"then fire {len(seq['marks'])} crosses at {config.calibration.laser.power:g} power (poses below are for the "
          "coupon as configured; the run plans them on the measured face):")
    for m in seq["marks"]:
        print(f"  #{m['index']:2d} standoff {m['standoff'] * 1000:8.3f} mm  pose {[round(x, 4) for x in m['pose']]}")
    print("then capture again from the same pose and solve (cellctl calibrate laser --from the recorded session)")
    return 0


def cmd_on_cell(args: argparse.Namespace) -> int:
    """`cellctl calibrate camera|laser` without --from: run the calibration on a running cell, under
    its supervision (the cell lists the poses or marks; they run once approved here or on the HMI)."""
    import json
    import time

    from cellctl.core.errors import CellError
    from cellctl.tools.client import client as _client
    from cellctl.tools.client import pick_cell as _pick_cell

    kind = f"calibrate_{args.calibrate_command}"
    with _client(args) as client:
        cell = _pick_cell(client, args.cell)

        def status() -> dict:
            replies = client.status(cell)
            if not replies:
                raise CellError(f"cell {cell}: no status reply (is `cellctl run` running?)")
            return replies[0]

        def command(name: str, **body) -> dict:
            reply = client.command(cell, name, body, args.operator)
            if not reply.get("ok"):
                raise CellError(f"{name}: {reply.get('error')}")
            return reply

        if status()["state"] in ("Stopped", "Complete"):
            command("reset")
        deadline = time.monotonic() + 30
        while status()["state"] != "Idle":
            if time.monotonic() > deadline:
                raise CellError(f"cell {cell} did not reach Idle (state {status()['state']})")
            time.sleep(0.2)
        job = command("load", job={"name": f"{args.calibrate_command} calibration", "kind": kind})["job"]
        command("start")
        print(f"job {job}: {kind} on cell {cell}, planning the run ...")
        deadline = time.monotonic() + args.wait
        while True:
            st = status()
            phase = st["progress"].get("phase")
            if phase == "approval":
                break
            if st["state"] in ("Stopped", "Aborted", "Held") or time.monotonic() > deadline:
                raise CellError(f"the run did not reach approval: state {st['state']}, phase {phase}"
                                + (f": {st.get('rejected')}" if st.get("rejected") else ""))
            time.sleep(0.3)
        run = st.get("run") or {}
        for line in run.get("poses", []) or [f"{run.get('marks', '?')} marks (plan.png on the cell)"]:
            print(line)
        if not args.yes:
            answer = input("approve this run? [y/N] ").strip().lower()
            if answer not in ("y", "yes"):
                command("reject", reason="not approved at the command line")
                print("rejected")
                return 1
        command("approve")
        while True:
            st = status()
            if st["state"] in ("Complete", "Stopped", "Aborted", "Held"):
                break
            time.sleep(0.5)
        if st["state"] != "Complete" or not st.get("result"):
            raise CellError(f"the run ended {st['state']}" + (f": {st.get('rejected')}" if st.get("rejected") else "")
                            + (f"; last fault: {st.get('last_fault')}" if st.get("last_fault") else ""))
        print(json.dumps(st["result"], indent=2))
        print("point frames.calibration at the file to use it")
    return 0


def _on_cell_args(p: argparse.ArgumentParser) -> None:
    from cellctl.tools.client import add_client_args as _add_client_args
    from cellctl.tools.client import login_name as _login_name

    _add_client_args(p)
    p.add_argument("--operator", default=_login_name(), help="operator name the cell's journal records")
    p.add_argument("--yes", action="store_true", help="approve the listed run without asking")
    p.add_argument("--wait", type=float, default=300.0, help="seconds to wait for the run's plan")


def _camera_or_cell(args: argparse.Namespace) -> int:
    return cmd_camera(args) if args.source else cmd_on_cell(args)


def _laser_or_cell(args: argparse.Namespace) -> int:
    return cmd_laser(args) if args.source else cmd_on_cell(args)


def register(subparsers) -> None:
    p = subparsers.add_parser("calibrate", help="solve a recorded camera or laser calibration session")
    sub = p.add_subparsers(dest="calibrate_command", required=True)
    pc = sub.add_parser("camera", help="hand-eye: T_flange_camera from a folder of ChArUco board captures",
                        description="Each subfolder of --from is a capture folder (color.png, depth.png, camera.json) "
                                    "whose camera.json carries the robot's T_base_flange instead of T_base_camera.")
    _config_args(pc)
    pc.add_argument("--from", dest="source", default=None, type=Path,
                    help="folder of calibration capture folders to solve offline (without it: run on the cell)")
    pc.add_argument("--out", default=None, help="where to write camera-calibration.json (default: calibration.out_dir)")
    _on_cell_args(pc)
    pc.set_defaults(handler=_camera_or_cell)
    pl = sub.add_parser("laser", help="focal length and T_flange_laser from a recorded mark session",
                        description="--from holds before/ and after/ capture folders of the coupon and marks.json "
                                    "(the fired marks), as the laser calibration run records them.")
    _config_args(pl)
    pl.add_argument("--from", dest="source", default=None, type=Path,
                    help="the recorded laser calibration session to solve offline (without it: run on the cell)")
    pl.add_argument("--out", default=None, help="where to write laser-calibration.json (default: calibration.out_dir)")
    _on_cell_args(pl)
    pl.set_defaults(handler=_laser_or_cell)
    pp = sub.add_parser("poses", help="list the hand-eye calibration poses for approval")
    _config_args(pp)
    pp.add_argument("--count", type=int, default=None, help="how many (default: calibration.camera.poses)")
    pp.add_argument("--capture", type=Path, default=None, help="a capture folder whose camera.json gives the intrinsics")
    pp.set_defaults(handler=cmd_poses)
    pm = sub.add_parser("marks", help="list the laser calibration run: capture pose, marks, power")
    _config_args(pm)
    pm.add_argument("--json", action="store_true", help="the run as JSON")
    pm.set_defaults(handler=cmd_marks)
