"""`cellctl` command line: sim | plan | rework | run | ctl | status | hmi | report | config | journal | calibrate | fake."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from datetime import UTC
from pathlib import Path

from cellctl.core.errors import CellError
from cellctl.tools.client import add_client_args as _add_client_args
from cellctl.tools.client import client as _client
from cellctl.tools.client import login_name as _login_name
from cellctl.tools.client import pick_cell as _pick_cell

Handler = Callable[[argparse.Namespace], int]


def _add_config_args(p: argparse.ArgumentParser, default_sim: bool = True) -> None:
    p.add_argument("--config", "-c", type=Path, default=None,
                   help="cell config TOML" + (" (default: the simulated cell, config/sim.toml)" if default_sim else ""))
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config key, e.g. --set laser.tile_size=0.04 (repeatable)")


def cmd_config_check(args: argparse.Namespace) -> int:
    from cellctl.runtime.config import load_config

    loaded = load_config(args.file, args.overrides)
    if not args.no_files:
        _check_named_files(loaded)
    resolved = loaded.config.model_dump(mode="json")
    if args.json:
        print(json.dumps(resolved, indent=2))
    else:
        print(f"# {loaded.path}: OK")
        _print_toml(resolved)
    return 0


def _check_named_files(loaded) -> None:
    """Every file the config names must be there (the daemon would stop on it at start): all the
    missing ones in one error, a line each."""
    named = loaded.named_files()
    zenoh_file = next((p for key, p, _ in named if key == "hmi.zenoh_config"), None)
    if zenoh_file is not None and zenoh_file.is_file():
        from cellctl.runtime.hmi.zconfig import files_named

        named += files_named(zenoh_file)
    missing = [f"{key}: {what} {path} does not exist" for key, path, what in named if not path.exists()]
    if missing:
        raise CellError(f"{loaded.path}: " + "; ".join(missing) + " (--no-files checks the config alone)")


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
    from cellctl.runtime.config import load_config

    return load_config(args.config, args.overrides)


def _here(path: str | Path | None) -> str | None:
    """A path typed on the command line, as the user meant it: relative to the working directory
    (the daemon and the config resolve relative paths against the config's folder)."""
    return None if path is None else str(Path(path).expanduser().resolve())


def _checked_plan(path: str, loaded):
    """A plan file given on the command line, with every check that needs no robot (the daemon asks
    the robot about each pose before any tile fires)."""
    from cellctl.planning.checks import check_plan_for
    from cellctl.planning.plan import load_plan

    plan = load_plan(_here(path))
    check_plan_for(plan, loaded.config, source=_here(path))
    return plan


def cmd_sim(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
    from rich.table import Table

    from cellctl.core.vocab import State
    from cellctl.runtime import log
    from cellctl.sim.cell import SimCell, run_job, write_report

    if args.faults:
        return _sim_faults(args)
    loaded = _load(args)  # a bad config stops here, before anything is written
    if args.plan:
        _checked_plan(args.plan, loaded)  # and a bad plan file, on the console
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log.configure(args.log_level or "warning", loaded.config.log.format, file=out / "cellctl.log")
    console = Console(stderr=False)
    t0 = time.perf_counter()
    started = time.time() - 1.0  # file times have coarse resolution on some filesystems
    with SimCell(loaded, out, Path(args.journal) if args.journal else None) as cell:
        cell.supervisor.planner.start()  # warm while the cell resets and scans, as the daemon does
        from cellctl.runtime.quality.write import record_software

        record_software(cell.journal, loaded)  # the job's record names what ran it
        if cell.parts.servers:
            from fakes.servers import device_urls

            console.print("simulators: " + ", ".join(f"{k} {v}" for k, v in device_urls(cell.parts.servers).items()))
        with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total} tiles"),
                      TimeRemainingColumn(), console=console, transient=False) as bar:
            task = bar.add_task("scanning", total=None)

            def show(p: dict) -> None:
                bar.update(task, description=f"{p.get('phase', '')} ({p.get('state', '')})",
                           completed=p.get("tile", 0), total=p.get("tiles") or None)

            final = run_job(cell, [_here(c) for c in args.capture], args.name, args.timeout, show,
                            plan=_here(args.plan))
            show(cell.supervisor.progress())
        report_path = write_report(cell, final, time.perf_counter() - t0)
        report = json.loads(report_path.read_text())
        refused = cell.supervisor.job.rejected if cell.supervisor.job else None
        if report.get("job"):
            from cellctl.runtime.quality.write import write_record

            write_record(cell.journal, report["job"], out, out / "plan.png")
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
    for key, label, unit, factor in (("coverage", "coverage", "%", 100), ("off_part_fraction", "ablated off part", "%", 100),
                                     ("worst_focus_error_m", "worst focus error", "mm", 1000)):
        if isinstance(m.get(key), (int, float)):  # a plan file made elsewhere may carry fewer figures
            table.add_row(label, f"{m[key] * factor:.2f} {unit}")
    table.add_row("faults", str(len(report.get("faults", []))))
    console.print(table)
    _list_written(console, out, started)
    if refused:
        print(f"cellctl: error: plan refused: {refused}", file=sys.stderr)
        return 2
    return 0 if final == State.COMPLETE else 1


WRITTEN = {
    "plan.json": "the plan the cell executed",
    "plan.png": "the tiles over the part, numbered as the journal numbers them",
    "plan_3d.png": "operation points and beam axes",
    "plan.script": "the plan as URScript",
    "report.json": "the job's report",
    "cellctl.log": "the log, JSON lines",
    "journal.sqlite": "the job journal (cellctl journal show --out DIR)",
}


def _list_written(console, out: Path, since: float) -> None:
    """Every file this run wrote in ``out``, so nothing it leaves behind goes unmentioned."""
    for path in sorted(out.iterdir()):
        if path.is_file() and path.stat().st_mtime >= since and not path.name.endswith(("-wal", "-shm")):
            what = WRITTEN.get(path.name)
            console.print(f"wrote {path}" + (f"  ({what})" if what else ""), soft_wrap=True, highlight=False)


def _sim_faults(args: argparse.Namespace) -> int:
    """`cellctl sim --faults FILE`: the job with a fault schedule, the daemon in a child process."""
    from rich.console import Console
    from rich.table import Table

    from cellctl.runtime import log
    from cellctl.runtime.config import load_config
    from cellctl.sim.faults import FaultRun, load_schedule

    schedule = load_schedule(_here(args.faults))
    overrides = [*args.overrides, *schedule.run.set]
    loaded = load_config(args.config, overrides)
    if args.capture:
        raise CellError("--faults runs scan with the simulated camera or a --plan file; --capture is not supported")
    if args.plan:
        plan = _checked_plan(args.plan, loaded)
        schedule.check_tiles(len(plan.tiles), _here(args.faults))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log.configure(args.log_level or "warning", loaded.config.log.format, file=out / "cellctl.log")
    console = Console()
    say = console.print if args.verbose else None
    run = FaultRun(loaded, overrides, schedule, out, journal_path=Path(args.journal) if args.journal else None,
                   plan=_here(args.plan), name=args.name, say=say)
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

    from cellctl.perception.sources import load_captures
    from cellctl.planning.from_captures import plan_captures
    from cellctl.planning.keepout import load_keepouts
    from cellctl.planning.outputs import write_plan_files
    from cellctl.runtime import log

    loaded = _load(args)
    log.configure(args.log_level or "warning", loaded.config.log.format)
    zones = load_keepouts(args.keepout) if args.keepout else ()
    captures = load_captures(args.capture)
    prompts = [args.prompt] * len(captures) if args.prompt else [loaded.config.camera.prompt] * len(captures)
    done = plan_captures(captures, loaded.config, prompts, zones, str(args.keepout or "keepouts"))
    plan, result = done.plan, done.perception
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


def _journal_path(args: argparse.Namespace) -> Path:
    """The journal a user means: ``--journal FILE``; else ``--out DIR``'s (where `cellctl sim` wrote
    it); else, for the simulated cell's default config, ``out/`` if `cellctl sim` left one there;
    else the one the config names."""
    if args.journal:
        return Path(args.journal).expanduser().resolve()
    if args.out:
        return Path(args.out).expanduser().resolve() / "journal.sqlite"
    if args.config is None and Path("out/journal.sqlite").is_file():
        return Path("out/journal.sqlite").resolve()
    return _load(args).journal_path()


def cmd_journal_show(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from cellctl.runtime.journal import Journal

    path = _journal_path(args)
    if not path.exists():
        raise CellError(f"{path}: no journal here (see --journal FILE, --out DIR)")
    journal = Journal(path)
    try:
        console = Console()
        if args.job is None:
            table = Table(title=f"jobs in {path}", title_justify="left")
            table.add_column("job", no_wrap=True)  # whole: it is what `journal show JOB` and `resume` take
            for col in ("name", "status", "created (UTC)", "tiles"):
                table.add_column(col, overflow="fold")
            for j in journal.jobs(limit=args.limit):
                counts = journal.tile_counts(j.id)
                table.add_row(j.id, j.name, j.status, _ts(j.created), ", ".join(f"{k} {v}" for k, v in counts.items()))
            console.print(table)
            return 0
        if args.job == "last":
            jobs = journal.jobs(limit=1)
            if not jobs:
                raise CellError(f"{path}: the journal holds no job")
            job = jobs[0]
        else:
            job = journal.job(args.job)
        counts = journal.tile_counts(job.id)
        console.print(f"[bold]job {job.id}[/] {job.name!r} on cell {job.cell_id}: {job.status}; tiles "
                      + ", ".join(f"{k} {v}" for k, v in counts.items()), soft_wrap=True)
        table = Table()
        table.add_column("time (UTC)", no_wrap=True)
        table.add_column("kind", no_wrap=True)
        table.add_column("what", overflow="fold")
        for ev in journal.events(job.id):
            table.add_row(_ts(ev.ts), ev.kind, ev.message)
        console.print(table)
        doubt = [t for t in journal.tiles(job.id) if t.state == "in_doubt"]
        for t in doubt:
            console.print(f"[yellow]tile #{t.seq} ({t.tile_id}, pass {t.pass_}) is in doubt (fired {t.fired}x): "
                          f"decide with `cellctl ctl decide tile={t.seq} decision=refire|skip`", soft_wrap=True)
        return 0
    finally:
        journal.close()


def _ts(t: float) -> str:
    from datetime import datetime

    return datetime.fromtimestamp(t, UTC).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]


def cmd_run(args: argparse.Namespace) -> int:
    from cellctl.runtime import log
    from cellctl.runtime.daemon import Daemon
    from cellctl.sim.parts import parts_for

    loaded = _load(args)
    log.configure(args.log_level or loaded.config.log.level, loaded.config.log.format)
    return Daemon(loaded, parts=parts_for(loaded)).run()


def _command_args(command: str, pairs: list[str], body: str | None) -> dict:
    """KEY=VALUE pairs (values in TOML, dotted keys nest) or one JSON object, as the command's arguments."""
    from cellctl.runtime.config import apply_overrides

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
                from cellctl.runtime.hmi.client import RUN_HINT

                raise CellError(f"no reply from {'cell ' + args.cell if args.cell else 'any cell'} at {client.where} "
                                f"within {args.timeout:g} s: {RUN_HINT}")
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
    p.add_argument("--keepout", type=Path, default=None, metavar="FILE",
                   help="keep-out zones the beam must never enter: a JSON list of {\"capture\": N, \"pixels\": [[u, v], ...]} "
                        "or {\"frame\": \"base\", \"points\": [[x, y, z], ...]} (docs/planning.md)")
    p.set_defaults(handler=cmd_plan)

    p = sub.add_parser("journal", help="read the job journal")
    jsub = p.add_subparsers(dest="journal_command", required=True)
    pj = jsub.add_parser("show", help="list jobs, or print one job's history")
    pj.add_argument("job", nargs="?", default=None, metavar="JOB", help="a job id, or 'last'")
    _add_config_args(pj)
    pj.add_argument("--journal", default=None, help="journal file (default: --out's, else out/ for the "
                                                    "simulated cell, else the config's journal.path)")
    pj.add_argument("--out", "-o", default=None, metavar="DIR", help="the journal `cellctl sim --out DIR` wrote")
    pj.add_argument("--limit", type=int, default=30)
    pj.set_defaults(handler=cmd_journal_show)
    from cellctl.runtime.quality import cli as quality_cli

    quality_cli.register_journal(jsub)
    quality_cli.register(sub)

    p = sub.add_parser("config", help="validate and print a cell config")
    csub = p.add_subparsers(dest="config_command", required=True)
    pc = csub.add_parser("check", help="validate FILE and print the resolved config")
    pc.add_argument("file", type=Path)
    pc.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    pc.add_argument("--json", action="store_true", help="print the resolved config as JSON")
    pc.add_argument("--no-files", action="store_true",
                    help="do not check that the files and devices it names exist (a config for another machine)")
    pc.set_defaults(handler=cmd_config_check)

    p = sub.add_parser("run", help="the cell daemon: supervisor, Zenoh HMI, systemd notify (Type=notify)")
    _add_config_args(p)
    p.set_defaults(handler=cmd_run)

    from cellctl.runtime.hmi.keys import COMMANDS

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

    from cellctl.tools import calibrate as calibration_cli

    calibration_cli.register(sub)

    from cellctl.webhmi import cli as webhmi_cli

    webhmi_cli.register(sub)

    from cellctl.tools import rework as rework_cli

    rework_cli.register(sub)  # cellctl rework (docs/inspection.md)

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
