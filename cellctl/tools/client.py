"""What every command-line client of a cell shares: the Zenoh connection arguments, the session, the
operator's name and the choice of cell."""

from __future__ import annotations

import argparse
import getpass
import os
from pathlib import Path

from cellctl.core.errors import CellError


def add_client_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cell", default=os.environ.get("CELLCTL_CELL"),
                   help="cell id (default: $CELLCTL_CELL, else the one cell on the network)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint of a cell or router (default tcp/127.0.0.1:7447; repeatable)")
    p.add_argument("--zenoh-config", type=Path, default=os.environ.get("CELLCTL_ZENOH_CONFIG") or None,
                   help="Zenoh JSON5 file with this client's credentials and TLS (default: $CELLCTL_ZENOH_CONFIG)")
    p.add_argument("--mode", choices=["client", "peer"], default=None, help="Zenoh mode (default: client)")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for a reply (default 5)")
    p.add_argument("--connect-timeout", type=float, default=1.0,
                   help="seconds to reach the cell's endpoint before giving up (default 1)")


def client(args: argparse.Namespace):
    from cellctl.runtime.hmi.client import HmiClient

    return HmiClient.connect(args.connect or None, mode=args.mode, zenoh_config=args.zenoh_config, timeout=args.timeout,
                             connect_timeout=args.connect_timeout, cell=args.cell)


def login_name() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "cellctl"


def pick_cell(client, wanted: str | None) -> str:
    if wanted:
        return wanted
    cells = client.cells()
    if len(cells) == 1:
        return cells[0]
    if not cells:
        from cellctl.runtime.hmi.client import RUN_HINT

        raise CellError(f"no cell is alive on the network at {client.where}: {RUN_HINT} (or pick one with --cell)")
    raise CellError(f"{len(cells)} cells on this network ({', '.join(cells)}): pick one with --cell")
