"""`cellctl` command line: sim | plan | run | ctl | status | config | journal | fake."""

from __future__ import annotations

import argparse
import getpass
import json
import os
import sys
import time
from pathlib import Path
from typing import Callable

from drivers.base import CellError

Handler = Callable[[argparse.Namespace], int]


def _add_config_args(p: argparse.ArgumentParser, default_sim: bool = True) -> None:
    p.add_argument("--config", "-c", type=Path, default=None,
                   help="cell config TOML" + (" (default: the simulated cell, config/sim.toml)" if default_sim else ""))
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config key, e.g. --set laser.tile_size=0.04 (repeatable)")


def cmd_config_check(args: argparse.Namespace) -> int:
    from cellctl.config import load_config

    loaded = load_config(args.file, args.overrides)
    resolved = loaded.config.model_dump(mode="json")
    if args.json:
        print(json.dumps(resolved, indent=2))
    else:
        print(f"# {loaded.path}: OK")
        _print_toml(resolved)
    return 0


def _print_toml(data: dict, prefix: str = "") -> None:
    scalars = {k: v for k, v in data.items() if not isinstance(v, dict)}
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    if prefix and scalars:
        print(f"\n[{prefix}]")
    for k, v in scalars.items():
        print(f"# {k} is unset" if v is None else f"{k} = {json.dumps(v)}")
    for k, v in tables.items():
        _print_toml(v, f"{prefix}.{k}" if prefix else k)


def _load(args: argparse.Namespace):
    from cellctl.config import load_config

    return load_config(args.config, args.overrides)


def cmd_sim(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
    from rich.table import Table

    from cellctl import log
    from cellctl.machine import State
    from cellctl.sim import SimCell, run_job, write_report

    if args.faults:
        return _sim_faults(args)
    loaded = _load(args)  # a bad config stops here, before anything is written
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log.configure(args.log_level or "warning", loaded.config.log.format, file=out / "cellctl.log")
    console = Console(stderr=False)
    t0 = time.perf_counter()
    with SimCell(loaded, out, Path(args.journal) if args.journal else None) as cell:
        with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total} tiles"),
                      TimeRemainingColumn(), console=console, transient=False) as bar:
            task = bar.add_task("scanning", total=None)

            def show(p: dict) -> None:
                bar.update(task, description=f"{p.get('phase', '')} ({p.get('state', '')})",
                           completed=p.get("tile", 0), total=p.get("tiles") or None)

            final = run_job(cell, args.capture, args.name, args.timeout, show, plan=args.plan)
            show(cell.supervisor.progress())
        report_path = write_report(cell, final, time.perf_counter() - t0)
        report = json.loads(report_path.read_text())
    table = Table(title=f"cellctl sim: job {report.get('job')} {final.label}")
    table.add_column("item")
    table.add_column("value", justify="right")
    tiles = report.get("tiles", {})
    table.add_row("tiles planned", str(report.get("tiles_planned", 0)))
    for k in ("done", "skipped", "in_doubt", "planned"):
        if tiles.get(k):
            table.add_row(f"tiles {'not yet run' if k == 'planned' else k.replace('_', ' ')}", str(tiles[k]))
    for phase, sec in report.get("phase_seconds", {}).items():
        table.add_row(f"time {phase}", f"{sec:.2f} s")
    m = report.get("plan_metrics") or {}
    if m:
        table.add_row("coverage", f"{m['coverage'] * 100:.2f} %")
        table.add_row("ablated off part", f"{m['off_part_fraction'] * 100:.2f} %")
        table.add_row("worst focus error", f"{m['worst_focus_error_m'] * 1000:.2f} mm")
    table.add_row("faults", str(len(report.get("faults", []))))
    console.print(table)
    for name in ("plan.json", "plan.png", "report.json"):
        console.print(f"wrote {out / name}" if (out / name).exists() else f"[red]missing {out / name}")
    return 0 if final == State.COMPLETE else 1


def _sim_faults(args: argparse.Namespace) -> int:
    """`cellctl sim --faults FILE`: the job with a fault schedule, the daemon in a child process."""
    from rich.console import Console
    from rich.table import Table

    from cellctl import log
    from cellctl.config import load_config
    from cellctl.faults import FaultRun, load_schedule

    schedule = load_schedule(args.faults)
    overrides = [*args.overrides, *schedule.run.set]
    loaded = load_config(args.config, overrides)
    if args.capture:
        raise CellError("--faults runs scan with the simulated camera or a --plan file; --capture is not supported")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log.configure(args.log_level or "warning", loaded.config.log.format, file=out / "cellctl.log")
    console = Console()
    say = console.print if args.verbose else None
    run = FaultRun(loaded, overrides, schedule, out, journal_path=Path(args.journal) if args.journal else None,
                   plan=str(Path(args.plan).resolve()) if args.plan else None, name=args.name, say=say)
    result = run.run()
    report = dict(result.get("job") or {})
    report.update({"final_state": result["final_state"], "wall_seconds": result["wall_seconds"],
                   "config": str(loaded.path), "scene": loaded.config.sim.scene,
                   "time_scale": loaded.config.sim.time_scale, "fault_run": result})
    (out / "report.json").write_text(json.dumps(report, indent=2, default=str))
    wide = Console(width=max(console.width, 132))
    table = Table(title=f"cellctl sim --faults {args.faults}: job {report.get('job')} {result['final_state']}",
                  box=None, title_justify="left")
    for col in ("#", "fault", "trigger", "tripped", "emission off", "robot stop", "state", "ok"):
        table.add_column(col, justify="right" if col in ("#", "emission off", "robot stop") else "left", no_wrap=True)
    table.add_column("recovery", overflow="fold")
    for f in result["faults"]:
        def ms(key: str) -> str:
            v = f.get(key)
            return "-" if v is None else f"{v:.1f} ms"
        tripped = f"{f['cause']} -> {f.get('reaction')}" if f.get("cause") else (
            "killed" if f["kind"] == "daemon_kill" else "no trip")
        table.add_row(str(f["fault"]), f["kind"], f["trigger"], tripped, ms("to_emission_off_ms"),
                      ms("to_robot_stop_ms"), str(f.get("state_reached", "-")),
                      "[green]yes" if f.get("ok") else "[red]NO", ", ".join(f.get("recovery", [])))
    wide.print(table)
    console.print("emission off / robot stop: from the fault's start to cellctl's command (daemon_kill: to the "
                  "beam really off and the watchdog stop, with no cellctl)")
    for c in result["checks"]:
        mark = "[green]ok  " if c["ok"] else "[red]FAIL"
        console.print(f"{mark}[/] {c['check']}" + (f": {c['detail']}" if c["detail"] and not c["ok"] else ""))
    console.print(f"{'[green]passed' if result['passed'] else '[red]FAILED'}[/]: job ended {result['final_state']} "
                  f"(expected {result['expected_final_state']}), {result['emissions']} emissions, "
                  f"{result['daemon_starts']} daemon start(s), {result['wall_seconds']:.1f} s")
    console.print(f"wrote {out / 'report.json'}")
    return 0 if result["passed"] else 1


def cmd_plan(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from cellctl import log
    from cellctl.perception.pipeline import check_fit, perceive
    from cellctl.perception.sources import load_captures
    from cellctl.planning.measured import with_measured_figures
    from cellctl.planning.outputs import write_plan_files
    from cellctl.planning.planner import PlanParams, plan_surface

    loaded = _load(args)
    log.configure(args.log_level or "warning", loaded.config.log.format)
    captures = load_captures(args.capture)
    prompts = [args.prompt] * len(captures) if args.prompt else [loaded.config.camera.prompt] * len(captures)
    result = perceive(captures, loaded.config.perception, prompts)
    check_fit(result.surface, loaded.config.perception)
    plan = plan_surface(result.surface, PlanParams.from_config(loaded.config))
    plan = with_measured_figures(plan, result.measured)  # the plan's figures against the data too (#18.4)
    files = write_plan_files(plan, args.out, loaded.config, result.cloud, f"Plan from {len(captures)} capture(s)")
    console = Console()
    table = Table(title=f"plan: {len(plan.tiles)} tiles, {len(plan.rejected)} rejected")
    table.add_column("metric")
    table.add_column("value", justify="right")
    fit = result.surface.fit
    table.add_row("surface model", f"{result.surface.model} (RMS {fit.rms * 1000:.3f} mm, max {fit.max * 1000:.2f} mm)")
    for k, v in plan.metrics.items():
        if isinstance(v, dict):
            v = ", ".join(f"{name} {x:g}" for name, x in v.items())
        table.add_row(k, str(v))
    console.print(table)
    for r in plan.rejected[:20]:
        console.print(f"[red]rejected {r.id}: {r.reason}")
    for path in files.values():
        console.print(f"wrote {path}")
    return 0


def cmd_journal_show(args: argparse.Namespace) -> int:

    from rich.console import Console
    from rich.table import Table

    from cellctl.journal import Journal

    path = Path(args.journal) if args.journal else _load(args).journal_path()
    if not path.exists():
        raise CellError(f"{path}: no journal here")
    journal = Journal(path)
    try:
        console = Console()
        if args.job is None:
            table = Table(title=f"jobs in {path}")
            for col in ("job", "name", "status", "created", "tiles"):
                table.add_column(col)
            for j in journal.jobs(limit=args.limit):
                counts = journal.tile_counts(j.id)
                table.add_row(j.id, j.name, j.status, _ts(j.created), ", ".join(f"{k} {v}" for k, v in counts.items()))
            console.print(table)
            return 0
        job = journal.job(args.job)
        counts = journal.tile_counts(job.id)
        console.print(f"[bold]job {job.id}[/] {job.name!r} on cell {job.cell_id}: {job.status}; tiles "
                      + ", ".join(f"{k} {v}" for k, v in counts.items()))
        table = Table()
        for col in ("time (UTC)", "kind", "what"):
            table.add_column(col)
        for ev in journal.events(job.id):
            table.add_row(_ts(ev.ts), ev.kind, ev.message)
        console.print(table)
        doubt = [t for t in journal.tiles(job.id) if t.state == "in_doubt"]
        for t in doubt:
            console.print(f"[yellow]tile #{t.seq} {t.tile_id} pass {t.pass_} is in doubt (fired {t.fired}x): decide refire or skip")
        return 0
    finally:
        journal.close()


def _ts(t: float) -> str:
    from datetime import datetime, timezone

    return datetime.fromtimestamp(t, timezone.utc).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]


def cmd_run(args: argparse.Namespace) -> int:
    from cellctl import log
    from cellctl.daemon import Daemon

    loaded = _load(args)
    log.configure(args.log_level or loaded.config.log.level, loaded.config.log.format)
    return Daemon(loaded).run()


def _add_client_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cell", default=os.environ.get("CELLCTL_CELL"),
                   help="cell id (default: $CELLCTL_CELL, else the one cell on the network)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint of a cell or router (default tcp/127.0.0.1:7447; repeatable)")
    p.add_argument("--zenoh-config", type=Path, default=os.environ.get("CELLCTL_ZENOH_CONFIG") or None,
                   help="Zenoh JSON5 file with this client's credentials and TLS (default: $CELLCTL_ZENOH_CONFIG)")
    p.add_argument("--mode", choices=["client", "peer"], default=None, help="Zenoh mode (default: client)")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for a reply (default 5)")


def _client(args: argparse.Namespace):
    from cellctl.hmi.client import HmiClient

    return HmiClient.connect(args.connect or None, mode=args.mode, zenoh_config=args.zenoh_config, timeout=args.timeout)


def _login_name() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "cellctl"


def _pick_cell(client, wanted: str | None) -> str:
    if wanted:
        return wanted
    cells = client.cells()
    if len(cells) == 1:
        return cells[0]
    if not cells:
        raise CellError("no cell is alive on this network (see --connect, --zenoh-config)")
    raise CellError(f"{len(cells)} cells on this network ({', '.join(cells)}): pick one with --cell")


def _command_args(command: str, pairs: list[str], body: str | None) -> dict:
    """KEY=VALUE pairs (values in TOML, dotted keys nest) or one JSON object, as the command's arguments."""
    from cellctl.config import apply_overrides

    if body is not None:
        try:
            args = json.loads(body)
        except json.JSONDecodeError as exc:
            raise CellError(f"--json: not JSON: {exc.msg} at column {exc.colno}") from None
        if not isinstance(args, dict):
            raise CellError("--json: must be a JSON object")
    else:
        args = {}
    args = apply_overrides(args, pairs, what="argument", example="tile=12 decision=skip")
    if command == "load" and "job" not in args:  # shorthand: cellctl ctl load name=panel
        args = {"job": args}
    return args


def cmd_ctl(args: argparse.Namespace) -> int:
    body = _command_args(args.name, args.args, args.json)
    with _client(args) as client:
        cell = _pick_cell(client, args.cell)
        reply = client.command(cell, args.name, body, args.operator)
    print(json.dumps(reply, indent=2, default=str))
    return 0 if reply.get("ok") else 1


def cmd_status(args: argparse.Namespace) -> int:
    import queue

    with _client(args) as client:
        replies = client.status(args.cell)
        if not args.watch:
            if not replies:
                raise CellError(f"no reply from {'cell ' + args.cell if args.cell else 'any cell'} within {args.timeout:g} s")
            print(json.dumps(replies[0] if args.cell else replies, indent=2, default=str))
            return 0
        inbox: queue.Queue = queue.Queue()
        client.watch(lambda kind, msg: inbox.put({"kind": kind, **msg}), args.cell)
        for r in replies:
            print(json.dumps({"kind": "status", **r}, default=str), flush=True)
        seen = 0
        try:
            while args.count is None or seen < args.count:
                print(json.dumps(inbox.get(), default=str), flush=True)
                seen += 1
        except KeyboardInterrupt:
            pass
    return 0


def cmd_fake(args: argparse.Namespace) -> int:
    from fakes.servers import run_standalone

    return run_standalone(args.name, args.args)


def _pixel(text: str) -> tuple[int, int]:
    try:
        u, v = (int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected U,V pixel coordinates, got {text!r}") from None
    return u, v


def build_parser() -> argparse.ArgumentParser:
    from fakes.servers import FAKE_TOOLS, SIM_SERVERS

    parser = argparse.ArgumentParser(prog="cellctl", description=__doc__)
    parser.add_argument("--log-level", choices=["debug", "info", "warning", "error"], default=None)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("sim", help="run one whole job on the simulated cell")
    _add_config_args(p)
    p.add_argument("--out", "-o", default="out", help="folder for plan.json, plan.png, report.json, the log (default: out)")
    p.add_argument("--capture", action="append", default=[], help="use this capture folder or recording instead of scanning")
    p.add_argument("--name", default="sim job", help="job name")
    p.add_argument("--journal", default=None, help="journal file (default: OUT/journal.sqlite)")
    p.add_argument("--timeout", type=float, default=900.0, help="give up after this many seconds")
    p.add_argument("--plan", default=None, help="execute this plan.json instead of scanning and planning")
    p.add_argument("--faults", default=None, metavar="FILE",
                   help="a fault schedule (TOML, see config/faults/): run the job with it, the daemon in a child "
                        "process, and report per fault (see docs/safety.md)")
    p.add_argument("--verbose", "-v", action="store_true", help="with --faults: narrate the run")
    p.set_defaults(handler=cmd_sim)

    p = sub.add_parser("plan", help="plan offline from capture folders or RealSense recordings")
    _add_config_args(p)
    p.add_argument("--capture", action="append", required=True, help="capture folder or .bag/.db3 recording (repeatable)")
    p.add_argument("--prompt", type=_pixel, default=None, metavar="U,V", help="prompt pixel (default: image centre)")
    p.add_argument("--out", "-o", required=True, help="folder for plan.json, plan.png, plan_3d.png, plan.script")
    p.set_defaults(handler=cmd_plan)

    p = sub.add_parser("journal", help="read the job journal")
    jsub = p.add_subparsers(dest="journal_command", required=True)
    pj = jsub.add_parser("show", help="list jobs, or print one job's history")
    pj.add_argument("job", nargs="?", default=None)
    _add_config_args(pj)
    pj.add_argument("--journal", default=None, help="journal file (default: the config's journal.path)")
    pj.add_argument("--limit", type=int, default=30)
    pj.set_defaults(handler=cmd_journal_show)

    p = sub.add_parser("config", help="validate and print a cell config")
    csub = p.add_subparsers(dest="config_command", required=True)
    pc = csub.add_parser("check", help="validate FILE and print the resolved config")
    pc.add_argument("file", type=Path)
    pc.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    pc.add_argument("--json", action="store_true", help="print the resolved config as JSON")
    pc.set_defaults(handler=cmd_config_check)

    p = sub.add_parser("run", help="the cell daemon: supervisor, Zenoh HMI, systemd notify (Type=notify)")
    _add_config_args(p)
    p.set_defaults(handler=cmd_run)

    from cellctl.hmi.keys import COMMANDS

    p = sub.add_parser("ctl", help="send one operator command to a running cell over Zenoh",
                       description="Send one command; prints the reply, exits 1 when the cell refuses it.",
                       epilog="examples: cellctl ctl reset; cellctl ctl load name=panel; "
                              "cellctl ctl decide tile=12 decision=skip; cellctl ctl mode mode=maintenance")
    _add_client_args(p)
    p.add_argument("--operator", default=os.environ.get("CELLCTL_OPERATOR") or _login_name(),
                   help="operator name the journal records (default: $CELLCTL_OPERATOR, else the login name)")
    p.add_argument("--json", default=None, metavar="OBJECT", help="the command's arguments as one JSON object")
    p.add_argument("name", metavar="COMMAND", choices=COMMANDS, help=", ".join(COMMANDS))
    p.add_argument("args", nargs="*", metavar="KEY=VALUE", help="the command's arguments (values in TOML)")
    p.set_defaults(handler=cmd_ctl)

    p = sub.add_parser("status", help="print a running cell's status, or watch its publications")
    _add_client_args(p)
    p.add_argument("--watch", action="store_true", help="then print state, progress, events, plans as JSON lines")
    p.add_argument("--count", type=int, default=None, help="with --watch: stop after this many messages")
    p.set_defaults(handler=cmd_status)

    p = sub.add_parser("fake", help="run a protocol simulator standalone, or write synthetic captures")
    p.add_argument("name", choices=sorted({*SIM_SERVERS, *FAKE_TOOLS}))
    p.add_argument("args", nargs=argparse.REMAINDER, help="the simulator's own options (see --help)")
    p.set_defaults(handler=cmd_fake)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.handler(args)
    except CellError as exc:
        print(f"cellctl: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
