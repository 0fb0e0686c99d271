"""A simulated cell with its HMI on a free loopback port, and clients of it, all in this process
(the daemon tests in tests/cellctl/test_daemon.py run the real thing as a subprocess)."""

from __future__ import annotations

import contextlib

import pytest

from cellctl.runtime.hmi.client import HmiClient
from cellctl.runtime.hmi.server import HmiServer


@pytest.fixture
def hmi_cell(sim_cell, free_port):
    """Factory: ``with hmi_cell(*overrides) as (cell, server, endpoint)``."""

    @contextlib.contextmanager
    def make(*overrides: str):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        with sim_cell(f"hmi.listen=['{endpoint}']", *overrides) as cell:
            server = HmiServer.from_config(cell.supervisor, cell.loaded)
            server.start()
            try:
                yield cell, server, endpoint
            finally:
                server.close()

    return make


@pytest.fixture
def client():
    """Factory: ``with client(endpoint) as c`` gives an HmiClient connected to one endpoint."""

    def make(endpoint: str, **kw) -> HmiClient:
        return HmiClient.connect([endpoint], timeout=kw.pop("timeout", 3.0), **kw)

    return make


# --- a locked-down cell: TLS with a throwaway plant CA, passwords, the example's access control ----------
import json
import shutil
import subprocess
from pathlib import Path

EXAMPLE = Path(__file__).resolve().parents[4] / "config" / "zenoh-cell.example.json5"
PRINCIPALS = ("cell", "hmi-1", "hmi-2", "monitor-1", "scada", "bay3-cell2")
PASSWORDS = {name: f"{name}-secret" for name in PRINCIPALS if name != "cell"}


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


@pytest.fixture(scope="session")
def pki(tmp_path_factory):
    """A plant CA (EC P-256, made here and thrown away) with a certificate for the cell and each
    principal, and a rogue CA's certificate."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    d = tmp_path_factory.mktemp("pki")
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    for ca in ("plant-ca", "rogue-ca"):
        _openssl("req", "-x509", *ec, "-keyout", f"{ca}.key", "-out", f"{ca}.pem", "-days", "2", "-subj", f"/CN={ca}",
                 cwd=d)
    (d / "san.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    for name, ca in [(p, "plant-ca") for p in PRINCIPALS] + [("rogue", "rogue-ca")]:
        _openssl("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}", cwd=d)
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
                 "-out", f"{name}.pem", "-days", "2", "-extfile", "san.ext", cwd=d)
    return d


@pytest.fixture
def locked_zenoh_file(tmp_path, pki, free_port):
    """``make(acl=None) -> (path, endpoint)``: config/zenoh-cell.example.json5 as shipped, with its
    /etc/cellctl files made here and its listen endpoint on a free loopback port."""

    def make(acl: dict | None = None) -> tuple[Path, str]:
        etc = tmp_path / "etc"
        (etc / "tls").mkdir(parents=True, exist_ok=True)
        for f in ("plant-ca.pem", "cell.key", "cell.pem"):
            shutil.copy(pki / f, etc / "tls" / f)
        (etc / "zenoh-users.txt").write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
        endpoint = f"tls/127.0.0.1:{free_port()}"
        text = EXAMPLE.read_text().replace("/etc/cellctl", str(etc)).replace("tls/192.0.2.10:7447", endpoint)
        path = tmp_path / "zenoh.json5"
        path.write_text(text)
        if acl is not None:
            import zenoh

            conf = zenoh.Config.from_file(str(path))
            conf.insert_json5("access_control", json.dumps(acl))
            path.write_text(json.dumps({k: json.loads(conf.get_json(k)) for k in ("mode", "listen", "scouting",
                                                                                   "transport", "access_control")}))
        return path, endpoint

    return make


@pytest.fixture
def principal(pki):
    """``principal(name, endpoint, mode="client", password=None, ca="plant-ca", cert=None) -> zenoh.Config``:
    a session config that logs in as ``name`` over TLS with its own certificate."""
    from cellctl.runtime.hmi.zconfig import client_config

    def make(name: str, endpoint: str, mode: str = "client", password: str | None = None, ca: str = "plant-ca",
             cert: str | None = None, timeout: float = 2.0):
        conf = client_config([endpoint], mode=mode, timeout=timeout)
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": name, "password": password or PASSWORDS.get(name, "x")}))
        tls = {"root_ca_certificate": str(pki / "plant-ca.pem"), "verify_name_on_connect": True, "enable_mtls": True}
        if cert != "":
            key = cert or name
            tls.update(connect_private_key=str(pki / f"{key}.key"), connect_certificate=str(pki / f"{key}.pem"))
        if ca != "plant-ca":
            tls["root_ca_certificate"] = str(pki / f"{ca}.pem")
        conf.insert_json5("transport/link/tls", json.dumps(tls))
        if mode == "peer":
            conf.insert_json5("listen/endpoints", "[]")
        return conf

    return make
