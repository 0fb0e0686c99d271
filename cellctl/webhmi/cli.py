"""`cellctl hmi`: the web HMI, a Zenoh client of the cells serving one page on loopback."""

from __future__ import annotations

import argparse
import ipaddress
import json
import os
import socket
import sys
from pathlib import Path

from cellctl.core.errors import CellError

DEFAULT_LISTEN = "127.0.0.1:8080"


def parse_listen(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not host:
        raise CellError(f"--listen {text!r}: expected HOST:PORT, e.g. {DEFAULT_LISTEN}")
    return host.strip("[]"), int(port)


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def cmd_hmi(args: argparse.Namespace) -> int:
    import uvicorn

    from cellctl.runtime import log
    from cellctl.runtime.hmi.client import HmiClient
    from cellctl.runtime.hmi.zconfig import client_config
    from cellctl.webhmi.app import Operators, create_app
    from cellctl.webhmi.hub import Hub

    log.configure(args.log_level or "warning", "console")
    host, port = parse_listen(args.listen)
    connect = args.connect or None
    login = args.login or ("zenoh" if args.zenoh_config else "name")
    where = ", ".join(connect) if connect else (str(args.zenoh_config) if args.zenoh_config else "tcp/127.0.0.1:7447")

    def open_session(user: str, password: str) -> HmiClient:
        conf = client_config(connect, mode=args.mode, zenoh_config=args.zenoh_config, timeout=min(args.timeout, 5.0))
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
        return HmiClient(conf, args.timeout, where)

    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise CellError(f"--listen {args.listen}: cannot listen there: {exc.strerror}") from None
    sock.listen(64)
    client = HmiClient.connect(connect, mode=args.mode, zenoh_config=args.zenoh_config, timeout=args.timeout)
    hub = Hub(client, args.cell or None, timeout=args.timeout)
    operators = Operators(login, client, open_session)
    try:
        hub.start()
        app = create_app(hub, operators, title=args.title, timeout=args.timeout)
        bound = sock.getsockname()
        url = f"http://{'[' + bound[0] + ']' if ':' in bound[0] else bound[0]}:{bound[1]}/"
        print(f"cellctl hmi: serving {url} for {'cells ' + ', '.join(args.cell) if args.cell else 'every cell'} "
              f"on {where}; operators log in by {'Zenoh user and password' if login == 'zenoh' else 'name'}",
              flush=True)
        if not _is_loopback(bound[0]):
            print(f"cellctl hmi: warning: {bound[0]} is not loopback and the page has no TLS; put a TLS reverse "
                  "proxy in front of it for another machine", file=sys.stderr, flush=True)
        class Server(uvicorn.Server):
            def handle_exit(self, sig, frame) -> None:
                hub.end_streams()  # the event streams end first, so the shutdown waits on nothing
                super().handle_exit(sig, frame)

        server = Server(uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off",
                                       timeout_graceful_shutdown=2))
        server.run(sockets=[sock])
    finally:
        hub.close()
        operators.close()
        client.close()
        sock.close()
    return 0


def register(sub) -> None:
    p = sub.add_parser("hmi", help="the operator's screen: a web page for one or several cells, over Zenoh",
                       description="Serve the web HMI (on loopback by default). It is a Zenoh client of the cells "
                                   "and uses only the keys of docs/hmi.md.")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint of a cell or router (default tcp/127.0.0.1:7447; repeatable)")
    p.add_argument("--cell", action="append", default=[], metavar="ID",
                   help="show only this cell (repeatable; default: every cell on the network)")
    p.add_argument("--listen", default=DEFAULT_LISTEN, metavar="HOST:PORT",
                   help=f"where the page is served (default {DEFAULT_LISTEN}; port 0 picks a free one)")
    p.add_argument("--zenoh-config", type=Path, default=os.environ.get("CELLCTL_ZENOH_CONFIG") or None,
                   help="Zenoh JSON5 file of the HMI's own (read) session: TLS, user and password "
                        "(default: $CELLCTL_ZENOH_CONFIG)")
    p.add_argument("--mode", choices=["client", "peer"], default=None, help="Zenoh mode (default: client)")
    p.add_argument("--login", choices=["zenoh", "name"], default=None,
                   help="zenoh: each operator logs in with their Zenoh user and password and commands through "
                        "a session of their own (the default with --zenoh-config); name: the name is recorded, "
                        "commands use the HMI's session (the default on an open cell)")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for a cell's reply (default 5)")
    p.add_argument("--title", default="cellctl", help="the page's title")
    p.set_defaults(handler=cmd_hmi)
