"""A locked-down cell: who may connect, who may command, who may only read. The rules under test are
the ones config/zenoh-cell.example.json5 ships, read through Zenoh itself."""

import json
import time
from pathlib import Path

import pytest
import zenoh

from cellctl.core.errors import ConfigError
from cellctl.core.vocab import State
from cellctl.runtime.config import load_config
from cellctl.runtime.hmi.client import HmiClient, NoReply
from cellctl.runtime.hmi.keys import CellKeys
from cellctl.runtime.hmi.zconfig import daemon_config

K = CellKeys("sim-1")
CONFIG = Path(__file__).resolve().parents[4] / "config"
EXAMPLE = CONFIG / "zenoh-cell.example.json5"
USERS = {"hmi-1": "hmi-secret", "monitor-1": "monitor-secret"}


def example_acl() -> dict:
    return json.loads(zenoh.Config.from_file(str(EXAMPLE)).get_json("access_control"))


@pytest.fixture
def users(tmp_path) -> Path:
    path = tmp_path / "zenoh-users.txt"
    path.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    return path


def client_conf(endpoint, user=None, password=None, mode="client", tls: dict | None = None, timeout=2.0) -> zenoh.Config:
    from cellctl.runtime.hmi.zconfig import client_config

    conf = client_config([endpoint], mode=mode, timeout=timeout)
    if user:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    if tls:
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    return conf


def test_password_and_acl(hmi_cell, tmp_path, users, free_port):
    """Without TLS (tcp), the example's access control and a password dictionary (a locked-down cell,
    hmi.require_access_control, refuses plain tcp: see below)."""
    zconf = tmp_path / "zenoh.json5"
    zconf.write_text(json.dumps({
        "mode": "peer", "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(users)}}},
        "access_control": example_acl(),
    }))
    with hmi_cell(f"hmi.zenoh_config='{zconf}'") as (cell, server, ep):
        for user, password in (("hmi-1", "wrong"), ("nobody", "x"), (None, None)):
            with pytest.raises(Exception, match="cannot reach the cell network|Unable to connect"):
                HmiClient(client_conf(ep, user, password, timeout=0.5))
        with HmiClient(client_conf(ep, "monitor-1", USERS["monitor-1"]), timeout=1.0) as monitor, \
                HmiClient(client_conf(ep, "hmi-1", USERS["hmi-1"])) as hmi:
            assert monitor.cells() == ["sim-1"]
            assert monitor.status("sim-1")[0]["state"] == "Stopped"
            with pytest.raises(NoReply, match="access control"):
                monitor.command("sim-1", "reset", operator="mallory")
            assert monitor.replies("cellctl/**", b'{"operator": "mallory"}') == [], "wildcards are denied too"
            states = []
            monitor.watch(lambda kind, msg: states.append(msg.get("state")) if kind == "state" else None, "sim-1")
            assert hmi.command("sim-1", "reset", operator="anna")["ok"]
            assert cell.wait(lambda s: s == State.IDLE, 5)
            deadline = time.monotonic() + 5
            while "Idle" not in states and time.monotonic() < deadline:
                time.sleep(0.01)
            assert "Idle" in states, "monitors see the state publications"
            assert hmi.request(K.journal)["ok"]
            assert monitor.request(K.journal)["ok"], "monitors read the journal"
        # an HMI in peer mode routes its queries by the queryables the cell declares to it
        with HmiClient(client_conf(ep, "hmi-1", USERS["hmi-1"], mode="peer")) as peer_hmi:
            assert peer_hmi.command("sim-1", "hold", operator="anna")["error"] == "Hold refused: state is Idle"
        operators = [e.data["operator"] for e in cell.journal.events(None) if e.kind == "command"]
        assert operators == ["anna", "anna"], "mallory's command never reached the supervisor"


def test_the_example_config_locks_the_cell_down_with_tls_and_passwords(sim_cell, locked_zenoh_file, principal):
    from cellctl.runtime.hmi.server import HmiServer

    zconf, ep = locked_zenoh_file()
    with sim_cell(f"hmi.zenoh_config='{zconf}'", f"hmi.listen=['{ep}']", "hmi.require_access_control=true") as cell:
        server = HmiServer.from_config(cell.supervisor, cell.loaded)
        server.start()
        try:
            with HmiClient(principal("hmi-1", ep)) as hmi, HmiClient(principal("monitor-1", ep), timeout=1.0) as monitor:
                assert hmi.command("sim-1", "reset", operator="anna")["ok"]
                assert monitor.status("sim-1")[0]["cell"] == "sim-1"
                with pytest.raises(NoReply):
                    monitor.command("sim-1", "abort", operator="mallory")
            refused = {
                "right password, no client certificate": principal("hmi-1", ep, cert="", timeout=0.5),
                "certificate of another CA": principal("hmi-1", ep, cert="rogue", timeout=0.5),
                "certificate, wrong password": principal("hmi-1", ep, password="guess", timeout=0.5),
                "plain tcp": client_conf(ep.replace("tls/", "tcp/"), "hmi-1", "hmi-1-secret", timeout=0.5),
            }
            for why, conf in refused.items():
                with pytest.raises(Exception, match="cannot reach the cell network|Unable to connect"):
                    HmiClient(conf)
                    pytest.fail(f"connected with {why}")
            assert cell.supervisor.machine.state == State.IDLE
            assert [e.data["operator"] for e in cell.journal.events(None) if e.kind == "command"] == ["anna"]
        finally:
            server.close()


def test_a_locked_down_cell_refuses_a_plain_tcp_listener(sim_config_path, locked_zenoh_file):
    """An explicit [hmi] listen overrides the Zenoh file's endpoints: on a locked-down cell a plain
    tcp one is refused, naming the key that set it (issue 12, item 19)."""
    zconf, ep = locked_zenoh_file()
    base = [f"hmi.zenoh_config='{zconf}'", "hmi.require_access_control=true"]
    with pytest.raises(ConfigError, match=r"^\[hmi\] listen in .*sim.toml: hmi.require_access_control is set but the "
                                          r"cell would listen on tcp \(tcp/127.0.0.1:7447\)"):
        daemon_config(load_config(sim_config_path, base))  # sim.toml's listen = ["tcp/127.0.0.1:7447"]
    conf, _ = daemon_config(load_config(sim_config_path, [*base, f"hmi.listen=['{ep}']"]))
    assert json.loads(conf.get_json("listen/endpoints")) == [ep]
    with pytest.raises(ConfigError, match="would connect on tcp"):
        daemon_config(load_config(sim_config_path, [*base, f"hmi.listen=['{ep}']", "hmi.connect=['tcp/10.0.0.9:7447']"]))
    # the file's own endpoints are checked too, and so is Zenoh's default (tcp on every interface)
    text = zconf.read_text()
    zconf.write_text(text.replace(f'"{ep}"', '"tcp/127.0.0.1:7447"'))
    with pytest.raises(ConfigError, match=f"{zconf} listen/endpoints: .* would listen on tcp"):
        daemon_config(load_config(CONFIG / "cell.example.toml", [f"hmi.zenoh_config='{zconf}'"]))
    zconf.write_text(text.replace(f'listen: {{ endpoints: ["{ep}"] }},', ""))
    with pytest.raises(ConfigError, match=r"listen/endpoints \(Zenoh's default\): .* tcp \(tcp/\[::\]:0\)"):
        daemon_config(load_config(CONFIG / "cell.example.toml", [f"hmi.zenoh_config='{zconf}'"]))


LOCKED = {"access_control": example_acl(), "transport": {"auth": {"usrpwd": {"dictionary_file": "/x"}}}}
TLS_LISTEN = "hmi.listen=['tls/127.0.0.1:7447']"


@pytest.mark.parametrize("doc,overrides,expected", [
    ({}, [], "access_control.enabled is not true"),
    ({**LOCKED, "access_control": {**example_acl(), "default_permission": "allow"}}, [], 'default_permission must be "deny"'),
    ({"access_control": example_acl()}, [], "peers are not authenticated"),
    (LOCKED, ["hmi.multicast_scouting=true"], "scouting/multicast/enabled must be false"),
    (LOCKED, [], None),
])
def test_require_access_control_refuses_an_open_config(tmp_path, sim_config_path, doc, overrides, expected):
    path = tmp_path / "z.json5"
    path.write_text(json.dumps(doc))
    loaded = load_config(sim_config_path, [f"hmi.zenoh_config='{path}'", "hmi.require_access_control=true", TLS_LISTEN,
                                           *overrides])
    if expected is None:
        daemon_config(loaded)
        return
    with pytest.raises(ConfigError, match=expected):
        daemon_config(loaded)


def test_zenoh_config_errors_name_the_file(tmp_path, sim_config_path):
    with pytest.raises(ConfigError, match="no such Zenoh config file"):
        daemon_config(load_config(sim_config_path, [f"hmi.zenoh_config='{tmp_path / 'none.json5'}'"]))
    bad = tmp_path / "bad.json5"
    bad.write_text('{ transport: { auth: { usrpwd: { usr: "x" } } } }')
    with pytest.raises(ConfigError, match="bad.json5: not a valid Zenoh config"):
        daemon_config(load_config(sim_config_path, [f"hmi.zenoh_config='{bad}'"]))
    with pytest.raises(ConfigError, match="require_access_control needs zenoh_config"):
        load_config(sim_config_path, ["hmi.require_access_control=true"])
    with pytest.raises(ConfigError, match="hmi.listen: must be Zenoh endpoints"):
        load_config(sim_config_path, ["hmi.listen=['127.0.0.1:7447']"])


def test_sim_config_is_open_on_loopback_only(sim_config_path):
    conf, _ = daemon_config(load_config(sim_config_path))
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("mode")) == "peer"


def test_example_cell_locks_the_hmi_down():
    from cellctl.runtime.config import load_config

    config = load_config(CONFIG / "cell.example.toml").config
    assert config.hmi.require_access_control and config.hmi.zenoh_config == "/etc/cellctl/zenoh.json5"
    zenoh.Config.from_file(str(CONFIG / "zenoh-client.example.json5"))  # the client example parses too
    conf = zenoh.Config.from_file(str(EXAMPLE))
    from cellctl.runtime.hmi.zconfig import check_locked_down

    check_locked_down(conf, str(EXAMPLE))
