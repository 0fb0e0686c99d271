"""`cellctl` command line: sim | plan | run | ctl | status | config | journal | fake."""

from __future__ import annotations

import argparse
import json
import sys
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


def cmd_fake(args: argparse.Namespace) -> int:
    from fakes.servers import run_standalone

    return run_standalone(args.name, args.args)


def build_parser() -> argparse.ArgumentParser:
    from fakes.servers import SIM_SERVERS

    parser = argparse.ArgumentParser(prog="cellctl", description=__doc__)
    parser.add_argument("--log-level", choices=["debug", "info", "warning", "error"], default=None)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("config", help="validate and print a cell config")
    csub = p.add_subparsers(dest="config_command", required=True)
    pc = csub.add_parser("check", help="validate FILE and print the resolved config")
    pc.add_argument("file", type=Path)
    pc.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    pc.add_argument("--json", action="store_true", help="print the resolved config as JSON")
    pc.set_defaults(handler=cmd_config_check)

    p = sub.add_parser("fake", help="run a protocol simulator standalone (for an HMI or a Modbus tool)")
    p.add_argument("name", choices=sorted(SIM_SERVERS))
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
