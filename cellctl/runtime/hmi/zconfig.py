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
from typing import TYPE_CHECKING, Any

import zenoh

from cellctl.core.errors import ConfigError
from cellctl.runtime import log

if TYPE_CHECKING:  # imported lazily: `cellctl ctl` and `cellctl status` need no config models
    from cellctl.runtime.config import LoadedConfig

_log = log.get(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ZENOH_DEFAULT_MAX_MESSAGE = 1 << 30
MIN_MAX_MESSAGE = 1 << 20  # the cell's receive limit when the Zenoh file leaves Zenoh's default (1 GiB)
ENVELOPE = 64 * 1024  # bytes a query needs beyond its payload (key, selector, encoding, attachments)
ENCRYPTED_LINKS = ("tls", "quic")  # link protocols that authenticate the cell and encrypt the session
# what a peer sends that makes other sessions receive something in a cell's name
FORGING_MESSAGES = frozenset({"put", "delete", "reply", "declare_queryable", "liveliness_token"})


def _load_file(path: Path) -> zenoh.Config:
    if not path.is_file():
        raise ConfigError(f"{path}: no such Zenoh config file")
    try:
        return zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh.ZError: the file is not JSON5 or names an unknown key
        raise ConfigError(f"{path}: not a valid Zenoh config: {str(exc).splitlines()[0]}") from None


def _get(conf: zenoh.Config, key: str) -> Any:
    return json.loads(conf.get_json(key))


def resolve_path(loaded: "LoadedConfig", path: str) -> Path:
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


def endpoints(conf: zenoh.Config, which: str) -> list[str]:
    """The ``listen`` or ``connect`` endpoints the session will use in its mode (Zenoh's defaults
    included: a peer with no listen endpoints listens on tcp/[::]:0, every interface)."""
    value = _get(conf, f"{which}/endpoints")
    if isinstance(value, dict):  # mode-dependent: {"router": [...], "peer": [...], "client": [...]}
        value = value.get(_get(conf, "mode") or "peer") or []
    return [str(e) for e in value or []]


def max_message_size(conf: zenoh.Config) -> int:
    """Bytes the cell's transport takes in one message: a larger query is dropped unanswered."""
    return int(_get(conf, "transport/link/rx/max_message_size"))


def daemon_config(loaded: "LoadedConfig") -> tuple[zenoh.Config, str]:
    """The daemon's Zenoh config and a description of where it came from, for errors and logs."""
    from cellctl.runtime.config import HmiSection

    hmi: HmiSection = loaded.config.hmi
    if hmi.zenoh_config:
        path = resolve_path(loaded, hmi.zenoh_config)
        conf, explicit, source = _load_file(path), hmi.model_fields_set, str(path)
    else:
        conf, explicit, source = zenoh.Config(), set(HmiSection.model_fields), f"{loaded.path} [hmi]"
    overridden: list[str] = []
    if hmi.zenoh_config and "listen" in explicit and endpoints(conf, "listen") != list(hmi.listen):
        overridden.append(f"listen {endpoints(conf, 'listen')} -> {list(hmi.listen)}")
    if hmi.zenoh_config and "connect" in explicit and endpoints(conf, "connect") != list(hmi.connect):
        overridden.append(f"connect {endpoints(conf, 'connect')} -> {list(hmi.connect)}")
    if "mode" in explicit:
        conf.insert_json5("mode", json.dumps(hmi.mode))
    if "listen" in explicit:
        conf.insert_json5("listen/endpoints", json.dumps(list(hmi.listen)))
    if "connect" in explicit:
        conf.insert_json5("connect/endpoints", json.dumps(list(hmi.connect)))
    if "multicast_scouting" in explicit:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(hmi.multicast_scouting))
    if overridden:
        _log.warning("[hmi] endpoints override the Zenoh file's", config=str(loaded.path), zenoh_config=source,
                     changes="; ".join(overridden))
    if not hmi.zenoh_config:
        # HMIs reach a cell over the network: no shared-memory pool (tens of MiB once a large
        # reply goes to a client on the same machine)
        conf.insert_json5("transport/shared_memory/enabled", "false")
    rx = max_message_size(conf)
    if rx == ZENOH_DEFAULT_MAX_MESSAGE:
        # nothing a cell receives is large: do not let a peer make it buffer a gigabyte
        conf.insert_json5("transport/link/rx/max_message_size", str(max(MIN_MAX_MESSAGE, 4 * hmi.max_payload)))
    elif rx < hmi.max_payload + ENVELOPE:
        raise ConfigError(f"{source}: transport/link/rx/max_message_size ({rx} bytes) must be at least hmi.max_payload "
                          f"({hmi.max_payload}) + {ENVELOPE} bytes, or commands the cell accepts are dropped unanswered")
    if hmi.require_access_control:
        listen_from = f"[hmi] listen in {loaded.path}" if "listen" in explicit else None
        connect_from = f"[hmi] connect in {loaded.path}" if "connect" in explicit else None
        check_locked_down(conf, source, cell_id=loaded.config.cell.id, listen_from=listen_from,
                          connect_from=connect_from)
    return conf, source


def check_locked_down(conf: zenoh.Config, source: str, cell_id: str | None = None, *,
                      listen_from: str | None = None, connect_from: str | None = None) -> None:
    """Refuse a config that would let an unauthenticated or unlisted peer command the cell, reach it
    over an unencrypted link, or put, answer or declare liveliness in a cell's name."""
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
    for which, set_by in (("listen", listen_from), ("connect", connect_from)):
        for ep in endpoints(conf, which):
            protocol = ep.split("/", 1)[0]
            if protocol not in ENCRYPTED_LINKS:
                default = _get(conf, f"{which}/endpoints") == _get(zenoh.Config(), f"{which}/endpoints")
                where = set_by or f"{source} {which}/endpoints" + (" (Zenoh's default)" if default else "")
                raise ConfigError(f"{where}: hmi.require_access_control is set but the cell would {which} on "
                                  f"{protocol} ({ep}), which neither encrypts nor authenticates the cell: use tls/ "
                                  "endpoints")
    for rule in acl.get("rules") or []:
        problem = forging_grant(rule, cell_id)
        if problem:
            raise ConfigError(f"{source}: access_control rule {rule.get('id')!r} {problem}")


def forging_grant(rule: dict, cell_id: str | None) -> str:
    """Why an ACL rule lets a peer make other sessions receive something in a cell's name
    (a publication, a reply, a queryable, a liveliness token), or '' when it does not.

    Such messages are allowed towards peers (egress) only; from a peer (ingress) only to a
    neighbouring cell's own principal, on that one cell's keys (``cellctl/<that cell>/**``)."""
    if rule.get("permission") != "allow" or "ingress" not in (rule.get("flows") or ["ingress", "egress"]):
        return ""
    forging = sorted(FORGING_MESSAGES & set(rule.get("messages") or []))
    if not forging:
        return ""
    own = zenoh.KeyExpr(f"cellctl/{cell_id}/**") if cell_id else None
    for key in rule.get("key_exprs") or []:
        try:
            ke = zenoh.KeyExpr(key)
        except zenoh.ZError:
            continue  # Zenoh refuses the file itself
        if not ke.intersects(zenoh.KeyExpr("cellctl/**")):
            continue
        chunks = str(ke).split("/")
        if own is not None and ke.intersects(own):
            return (f"allows {', '.join(forging)} from peers (ingress) on {key}, this cell's own keys: another "
                    "principal could forge what operators see; allow these messages on egress only")
        if len(chunks) < 2 or any(c in chunks[1] for c in "*$"):
            return (f"allows {', '.join(forging)} from peers (ingress) on {key}, which covers every cell: a "
                    "principal could forge any cell, or a ghost one; name one neighbouring cell's keys "
                    "(cellctl/<cell>/**) for that cell's principal only")
    return ""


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
