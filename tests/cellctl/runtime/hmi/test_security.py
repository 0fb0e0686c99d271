"""A locked-down cell: who may connect, who may command, who may only read. The rules under test are
the ones config/zenoh-cell.example.json5 ships, read through Zenoh itself."""

import json
import shutil
import subprocess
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
    """Without TLS (tcp), the example's access control and a password dictionary."""
    zconf = tmp_path / "zenoh.json5"
    zconf.write_text(json.dumps({
        "mode": "peer", "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(users)}}},
        "access_control": example_acl(),
    }))
    with hmi_cell(f"hmi.zenoh_config='{zconf}'", "hmi.require_access_control=true") as (cell, server, ep):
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


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """A plant CA with certificates for the cell and two principals, and a rogue CA's certificate."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    d = tmp_path_factory.mktemp("pki")
    for ca in ("plant-ca", "rogue-ca"):
        _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{ca}.key", "-out", f"{ca}.pem",
                 "-days", "2", "-subj", f"/CN={ca}", cwd=d)
    (d / "san.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    for name, ca in (("cell", "plant-ca"), ("hmi-1", "plant-ca"), ("monitor-1", "plant-ca"), ("rogue", "rogue-ca")):
        _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr",
                 "-subj", f"/CN={name}", cwd=d)
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
                 "-out", f"{name}.pem", "-days", "2", "-extfile", "san.ext", cwd=d)
    return d


def test_the_example_config_locks_the_cell_down_with_tls_and_passwords(hmi_cell, tmp_path, users, pki, free_port):
    etc = tmp_path / "etc"
    (etc / "tls").mkdir(parents=True)
    for f in ("plant-ca.pem", "cell.key", "cell.pem"):
        shutil.copy(pki / f, etc / "tls" / f)
    shutil.copy(users, etc / "zenoh-users.txt")
    zconf = tmp_path / "zenoh.json5"
    zconf.write_text(EXAMPLE.read_text().replace("/etc/cellctl", str(etc)))
    ep = f"tls/127.0.0.1:{free_port()}"

    def tls(name, ca="plant-ca"):
        return {"root_ca_certificate": str(pki / f"{ca}.pem"), "connect_private_key": str(pki / f"{name}.key"),
                "connect_certificate": str(pki / f"{name}.pem"), "verify_name_on_connect": True,
                "enable_mtls": True}

    with hmi_cell(f"hmi.zenoh_config='{zconf}'", f"hmi.listen=['{ep}']", "hmi.require_access_control=true") as (cell, _, _):
        with HmiClient(client_conf(ep, "hmi-1", USERS["hmi-1"], tls=tls("hmi-1"))) as hmi, \
                HmiClient(client_conf(ep, "monitor-1", USERS["monitor-1"], tls=tls("monitor-1")), timeout=1.0) as monitor:
            assert hmi.command("sim-1", "reset", operator="anna")["ok"]
            assert monitor.status("sim-1")[0]["cell"] == "sim-1"
            with pytest.raises(NoReply):
                monitor.command("sim-1", "abort", operator="mallory")
        refused = {
            "right password, no client certificate": client_conf(
                ep, "hmi-1", USERS["hmi-1"], tls={"root_ca_certificate": str(pki / "plant-ca.pem"), "enable_mtls": True},
                timeout=0.5),
            "certificate of another CA": client_conf(ep, "hmi-1", USERS["hmi-1"], tls=tls("rogue", "rogue-ca"), timeout=0.5),
            "certificate, wrong password": client_conf(ep, "hmi-1", "guess", tls=tls("hmi-1"), timeout=0.5),
            "plain tcp": client_conf(ep.replace("tls/", "tcp/"), "hmi-1", USERS["hmi-1"], timeout=0.5),
        }
        for why, conf in refused.items():
            with pytest.raises(Exception, match="cannot reach the cell network|Unable to connect"):
                HmiClient(conf)
                pytest.fail(f"connected with {why}")
        assert cell.supervisor.machine.state == State.IDLE
        assert [e.data["operator"] for e in cell.journal.events(None) if e.kind == "command"] == ["anna"]


LOCKED = {"access_control": example_acl(), "transport": {"auth": {"usrpwd": {"dictionary_file": "/x"}}}}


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
    loaded = load_config(sim_config_path, [f"hmi.zenoh_config='{path}'", "hmi.require_access_control=true", *overrides])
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
