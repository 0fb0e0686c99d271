"""What each principal of a locked-down cell can make OTHER sessions receive.

The cell runs config/zenoh-cell.example.json5 as shipped (TLS with a throwaway plant CA, passwords,
the access control list). Each principal logs in with its own certificate and password and tries to
speak in a cell's name: a forged state publication, a ghost cell's liveliness token, a queryable
that answers status queries and commands. A victim operator HMI (hmi-2) watches and asks. Only the
neighbouring cell's principal (bay3-cell2) may publish, answer and be alive, and only as itself:
that it gets through is also what shows this test sees a forgery when one arrives.
"""

from __future__ import annotations

import json
import threading
import time

import pytest
import zenoh

from cellctl.core.vocab import State
from cellctl.runtime.hmi.client import HmiClient
from cellctl.runtime.hmi.keys import ALL_CELLS, CellKeys

CELL = "bay3-cell1"  # the example's cell
NEIGHBOUR = "bay3-cell2"  # the example's neighbouring cell principal
K = CellKeys(CELL)


class Victim:
    """An operator's HMI: everything it receives on state, liveliness and replies, kept."""

    def __init__(self, session: zenoh.Session):
        self.s = session
        self.lock = threading.Lock()
        self.states: list[dict] = []
        self.alive: list[str] = []
        self._subs = [
            session.declare_subscriber(ALL_CELLS.state, self._state),
            session.liveliness().declare_subscriber(ALL_CELLS.alive, self._alive, history=True),
        ]

    def _state(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.states.append(json.loads(sample.payload.to_bytes()))

    def _alive(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.alive.append(str(sample.key_expr))

    def replies(self, selector: str, payload: bytes | None = None) -> list[dict]:
        out = []
        for r in self.s.get(selector, payload=payload, timeout=2.0):
            sample = r.ok if r.ok is not None else r.err
            out.append({**json.loads(sample.payload.to_bytes()), "_key": str(getattr(sample, "key_expr", ""))})
        return out

    def living(self) -> set[str]:
        return {str(r.ok.key_expr) for r in self.s.liveliness().get(ALL_CELLS.alive, timeout=2.0) if r.ok is not None}

    def wait_state(self, pred, timeout: float = 10.0) -> dict | None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                for m in self.states:
                    if pred(m):
                        return m
            time.sleep(0.01)
        return None

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def forge(s: zenoh.Session, who: str) -> list:
    """Everything ``who`` tries in a cell's name; returns the declarations to keep alive."""
    forged = {"cell": CELL, "state": "Execute", "state_id": 6, "forged_by": who}
    s.put(K.state, json.dumps(forged))
    s.put(f"cellctl/ghost-{who}/state", json.dumps({**forged, "cell": f"ghost-{who}"}))
    answer = json.dumps({"ok": True, "cell": CELL, "state": "Execute", "forged_by": who})
    decls = [
        s.liveliness().declare_token(f"cellctl/ghost-{who}/alive"),
        s.declare_queryable(K.status, lambda q: q.reply(K.status, answer)),
        s.declare_queryable(K.cmd("start"), lambda q: q.reply(K.cmd("start"), answer)),
        s.declare_queryable(f"cellctl/ghost-{who}/status", lambda q: q.reply(f"cellctl/ghost-{who}/status", answer)),
    ]
    return decls


def test_no_principal_can_speak_in_a_cells_name(sim_cell, locked_zenoh_file, principal):
    from cellctl.runtime.hmi.server import HmiServer

    path, ep = locked_zenoh_file()
    with sim_cell(f"cell.id='{CELL}'", f"hmi.zenoh_config='{path}'", f"hmi.listen=['{ep}']",
                  "hmi.require_access_control=true") as cell:
        server = HmiServer.from_config(cell.supervisor, cell.loaded)
        server.start()
        sessions: list[zenoh.Session] = []
        decls: list = []
        victim: Victim | None = None
        try:
            victim_session = zenoh.open(principal("hmi-2", ep))
            sessions.append(victim_session)
            victim = Victim(victim_session)
            with HmiClient(principal("hmi-1", ep)) as operator:
                assert operator.command(CELL, "reset", operator="anna")["ok"]
                assert cell.wait(lambda s: s == State.IDLE, 10)
                assert victim.wait_state(lambda m: m.get("state") == "Idle"), "the genuine publications reach it"
                for who, mode in (("monitor-1", "client"), ("scada", "peer"), ("hmi-1", "client"),
                                  (NEIGHBOUR, "peer")):
                    s = zenoh.open(principal(who, ep, mode=mode))
                    sessions.append(s)
                    decls += forge(s, who)
                # what the neighbouring cell may do in its own name
                neighbour = sessions[-1]
                mine = CellKeys(NEIGHBOUR)
                decls.append(neighbour.liveliness().declare_token(mine.alive))
                decls.append(neighbour.declare_queryable(mine.status, lambda q: q.reply(
                    mine.status, json.dumps({"ok": True, "cell": NEIGHBOUR, "state": "Idle"}))))
                time.sleep(0.3)  # declarations spread before the victim asks
                neighbour.put(mine.state, json.dumps({"cell": NEIGHBOUR, "state": "Idle"}))
                # a genuine state change after every forgery was sent: the victim has it all by then
                assert operator.command(CELL, "mode", {"mode": "maintenance"}, operator="anna")["ok"]
                assert victim.wait_state(lambda m: m.get("cell") == CELL and m.get("mode") == "Maintenance")
                victim.wait_state(lambda m: m.get("cell") == NEIGHBOUR)  # asserted below, after the forgeries
                status = victim.replies(ALL_CELLS.status)
                start = victim.replies(K.cmd("start"), json.dumps({"operator": "bo"}).encode())
                living = victim.living()
                time.sleep(0.3)
            with victim.lock:
                states, alive = list(victim.states), list(victim.alive)

            assert [m for m in states if "forged_by" in m] == [], "a forged state reached an operator"
            assert {m["cell"] for m in states} == {CELL, NEIGHBOUR}
            assert not [k for k in alive if "ghost" in k] and not [k for k in living if "ghost" in k], \
                "a ghost cell appeared"
            assert living == {K.alive, CellKeys(NEIGHBOUR).alive}
            assert sorted((r["cell"], "forged_by" in r) for r in status) == [(CELL, False), (NEIGHBOUR, False)]
            assert [r for r in status if r["cell"] == CELL][0]["state"] == "Idle", "the cell's own status answered"
            assert [(r["cell"], r.get("forged_by"), r.get("command")) for r in start] == [(CELL, None, "start")], \
                "only the cell answered the command"
            assert start[0]["error"].startswith("Start refused: no job loaded")
        finally:
            for d in decls:
                try:
                    d.undeclare()
                except zenoh.ZError:
                    pass
            if victim is not None:
                victim.close()
            for s in sessions:
                s.close()
            server.close()


def test_the_lock_down_check_refuses_rules_that_let_peers_forge(tmp_path, sim_config_path):
    """The example's rules before issue 12 let every principal put, answer and declare liveliness."""
    from cellctl.core.errors import ConfigError
    from cellctl.runtime.config import load_config
    from cellctl.runtime.hmi.zconfig import check_locked_down, daemon_config

    conf = zenoh.Config.from_file(str(locked_example()))
    check_locked_down(conf, "example", CELL)
    acl = json.loads(conf.get_json("access_control"))
    both = {**acl, "rules": [{**r, "flows": ["ingress", "egress"]} if r["id"] == "publications" else r
                             for r in acl["rules"]]}
    conf.insert_json5("access_control", json.dumps(both))
    with pytest.raises(ConfigError, match="rule 'publications' allows put from peers .ingress. on cellctl/./state, "
                                          "this cell's own keys"):
        check_locked_down(conf, "example", CELL)
    no_flows = {**acl, "rules": [{k: v for k, v in r.items() if k != "flows"} if r["id"] == "cells-alive" else r
                                 for r in acl["rules"]]}
    conf.insert_json5("access_control", json.dumps(no_flows))
    with pytest.raises(ConfigError, match="'cells-alive' allows liveliness_token"):
        check_locked_down(conf, "example", CELL)
    ghost = {**acl, "rules": [{**r, "key_exprs": ["cellctl/*/**"]} if r["id"] == "bay3-cell2 speaks for itself" else r
                              for r in acl["rules"]]}
    conf.insert_json5("access_control", json.dumps(ghost))
    with pytest.raises(ConfigError, match="this cell's own keys"):
        check_locked_down(conf, "example", "bay3-cell9")
    with pytest.raises(ConfigError, match="covers every cell"):
        check_locked_down(conf, "example")  # no cell id to compare with
    with pytest.raises(ConfigError, match="this cell's own keys"):
        check_locked_down(zenoh.Config.from_file(str(locked_example())), "example", NEIGHBOUR)
    # and cellctl run checks it with the cell's own id
    path = tmp_path / "z.json5"
    path.write_text(json.dumps({"access_control": both, "transport": {"auth": {"usrpwd": {"dictionary_file": "/x"}}},
                                "listen": {"endpoints": ["tls/127.0.0.1:7447"]}}))
    with pytest.raises(ConfigError, match="rule 'publications'"):
        daemon_config(load_config(sim_config_path, [f"hmi.zenoh_config='{path}'", "hmi.require_access_control=true",
                                                    "hmi.listen=['tls/127.0.0.1:7447']"]))


def locked_example():
    from pathlib import Path

    return Path(__file__).resolve().parents[4] / "config" / "zenoh-cell.example.json5"
