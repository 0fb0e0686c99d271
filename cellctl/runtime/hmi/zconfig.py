"""Zenoh session configs for the daemon and for clients, from [hmi] and an optional JSON5 file.

Without a file the daemon is an open peer on the endpoints in [hmi] (loopback by default), with
multicast scouting off. With ``hmi.zenoh_config`` the file carries authentication (user/password,
TLS with client certificates) and the access control list; keys the [hmi] table sets explicitly
override the file's.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import zenoh

from cellctl.core.errors import ConfigError
from cellctl.runtime.config import HmiSection, LoadedConfig

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ZENOH_DEFAULT_MAX_MESSAGE = 1 << 30


def _load_file(path: Path) -> zenoh.Config:
    if not path.is_file():
        raise ConfigError(f"{path}: no such Zenoh config file")
    try:
        return zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh.ZError: the file is not JSON5 or names an unknown key
        raise ConfigError(f"{path}: not a valid Zenoh config: {str(exc).splitlines()[0]}") from None


def _get(conf: zenoh.Config, key: str) -> Any:
    return json.loads(conf.get_json(key))


def resolve_path(loaded: LoadedConfig, path: str) -> Path:
    p = Path(os.path.expanduser(path))
    return p if p.is_absolute() else loaded.base_dir / p


ZENOH_FILE_KEYS = ("transport/link/tls/root_ca_certificate", "transport/link/tls/listen_private_key",
                   "transport/link/tls/listen_certificate", "transport/link/tls/connect_private_key",
                   "transport/link/tls/connect_certificate", "transport/auth/usrpwd/dictionary_file")


def files_named(path: Path) -> list[tuple[str, Path, str]]:
    """(key, path, what) for the certificates, keys and password dictionary a Zenoh config names."""
    conf = _load_file(path)
    out = []
    for key in ZENOH_FILE_KEYS:
        try:
            value = _get(conf, key)
        except Exception:  # a key this zenoh does not know: nothing named there
            continue
        if isinstance(value, str) and value:
            out.append((f"{path}: {key}", Path(os.path.expanduser(value)), "file"))
    return out


def daemon_config(loaded: LoadedConfig) -> tuple[zenoh.Config, str]:
    """The daemon's Zenoh config and a description of where it came from, for errors and logs."""
    hmi: HmiSection = loaded.config.hmi
    if hmi.zenoh_config:
        path = resolve_path(loaded, hmi.zenoh_config)
        conf, explicit, source = _load_file(path), hmi.model_fields_set, str(path)
    else:
        conf, explicit, source = zenoh.Config(), set(HmiSection.model_fields), f"{loaded.path} [hmi]"
    if "mode" in explicit:
        conf.insert_json5("mode", json.dumps(hmi.mode))
    if "listen" in explicit:
        conf.insert_json5("listen/endpoints", json.dumps(list(hmi.listen)))
    if "connect" in explicit:
        conf.insert_json5("connect/endpoints", json.dumps(list(hmi.connect)))
    if "multicast_scouting" in explicit:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(hmi.multicast_scouting))
    if not hmi.zenoh_config:
        # HMIs reach a cell over the network: no shared-memory pool (tens of MiB once a large
        # reply goes to a client on the same machine)
        conf.insert_json5("transport/shared_memory/enabled", "false")
    if _get(conf, "transport/link/rx/max_message_size") == ZENOH_DEFAULT_MAX_MESSAGE:
        # nothing a cell receives is large: do not let a peer make it buffer a gigabyte
        conf.insert_json5("transport/link/rx/max_message_size", str(max(1 << 20, 4 * hmi.max_payload)))
    if hmi.require_access_control:
        check_locked_down(conf, source)
    return conf, source


def check_locked_down(conf: zenoh.Config, source: str) -> None:
    """Refuse a config that would let an unauthenticated or unlisted peer command the cell."""
    acl = _get(conf, "access_control") or {}
    if not acl.get("enabled"):
        raise ConfigError(f"{source}: hmi.require_access_control is set but access_control.enabled is not true")
    if acl.get("default_permission", "deny") != "deny":
        raise ConfigError(f"{source}: access_control.default_permission must be \"deny\" (a wildcard query such as "
                          "cellctl/** matches no allow or deny rule, so only deny-by-default keeps commands closed)")
    usrpwd = _get(conf, "transport/auth/usrpwd") or {}
    tls = _get(conf, "transport/link/tls") or {}
    if not usrpwd.get("dictionary_file") and not tls.get("enable_mtls"):
        raise ConfigError(f"{source}: hmi.require_access_control is set but peers are not authenticated: set "
                          "transport/auth/usrpwd/dictionary_file or transport/link/tls/enable_mtls")
    if _get(conf, "scouting/multicast/enabled") is not False:
        raise ConfigError(f"{source}: scouting/multicast/enabled must be false on a locked-down cell")


def client_config(connect: list[str] | None = None, *, mode: str | None = None, zenoh_config: Path | None = None,
                  timeout: float = 3.0) -> zenoh.Config:
    """A config for an HMI, `cellctl ctl` or a test. Without a file: a client of the cell's endpoint
    (loopback 7447 by default), no scouting. Either way it fails at once, naming the endpoint, when
    it cannot connect, rather than wait for peers that never come."""
    conf = _load_file(zenoh_config) if zenoh_config else zenoh.Config()
    if zenoh_config is None:
        mode, connect = mode or "client", connect or [DEFAULT_ENDPOINT]
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("scouting/multicast/enabled", "false")
    if mode:
        conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("connect/timeout_ms", str(int(timeout * 1000)))
    conf.insert_json5("connect/exit_on_failure", "true")
    return conf
