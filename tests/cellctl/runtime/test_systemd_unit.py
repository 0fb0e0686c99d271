"""systemd/cellctl.service: the settings the daemon relies on, and systemd's own verdict on it."""

import shutil
import subprocess
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[3] / "systemd" / "cellctl.service"


def settings() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith(("#", "[")):
            key, _, value = line.partition("=")
            out.setdefault(key, []).append(value)
    return out


def test_notify_watchdog_restart_and_state_directory():
    s = settings()
    assert s["Type"] == ["notify"] and s["NotifyAccess"] == ["main"]
    assert s["ExecStart"][0].endswith("cellctl run --config /etc/cellctl/cell.toml")
    assert int(s["WatchdogSec"][0]) > 0 and s["Restart"] == ["on-failure"]
    assert s["StateDirectory"] == ["cellctl"], "$STATE_DIRECTORY holds the journal"
    assert s["User"] != ["root"] and s["User"][0]


def test_hardening_leaves_camera_serial_and_network_working():
    s = settings()
    assert "yes" not in s.get("PrivateDevices", []), "it would hide the serial port and the USB camera"
    assert "yes" not in s.get("RestrictRealtime", []), "ur-rtde asks for real-time priority"
    assert {"dialout", "plugdev"} <= set(s["SupplementaryGroups"][0].split())
    allowed = {v.split()[0] for v in s["DeviceAllow"]}
    assert {"char-ttyUSB", "char-usb_device", "char-video4linux"} <= allowed
    assert {"AF_INET", "AF_INET6", "AF_UNIX"} <= set(s["RestrictAddressFamilies"][0].split())


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_analyze_verify(tmp_path):
    # the unit names /opt/cellctl, which a test machine lacks: verify a copy that starts /bin/true
    copy = tmp_path / "cellctl.service"
    copy.write_text("\n".join(
        "ExecStart=/bin/true" if line.startswith("ExecStart=") else line for line in UNIT.read_text().splitlines()))
    r = subprocess.run(["systemd-analyze", "verify", str(copy)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "cellctl.service" not in r.stderr, r.stderr
