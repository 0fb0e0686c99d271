"""The command line as a user meets it."""

import json
import subprocess
import sys

import pytest

from cellctl.cli import main


def run(*argv):
    return subprocess.run([sys.executable, "-m", "cellctl", *argv], capture_output=True, text=True, timeout=300)


def test_sim_with_bad_override_fails_in_one_line_and_writes_nothing(tmp_path):
    out = tmp_path / "out"
    r = run("sim", "--set", "laser.tile_size=-1", "--out", str(out))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "laser.tile_size: must be > 0, got -1" in lines[0]
    assert not (out / "journal.sqlite").exists()


def test_sim_writes_plan_picture_and_report(tmp_path, fast_overrides):
    out = tmp_path / "out"
    args = ["sim", "--out", str(out)]
    for o in fast_overrides:
        args += ["--set", o]
    assert main(args) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["final_state"] == "Complete"
    assert report["tiles"]["done"] == report["tiles_planned"] > 0
    plan = json.loads((out / "plan.json").read_text())
    assert plan["schema"] == "cellctl.plan/2" and len(plan["tiles"]) == report["tiles_planned"]
    assert (out / "plan.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    record = json.loads((out / f"{report['job']}.record.json").read_text())  # the part's quality record
    assert record["job"]["status"] == "complete" and record["software"] and (out / f"{report['job']}.record.html").exists()
    assert main(["journal", "verify", "--journal", str(out / "journal.sqlite")]) == 0
    assert main(["journal", "show", "--journal", str(out / "journal.sqlite")]) == 0
    assert main(["journal", "show", report["job"], "--journal", str(out / "journal.sqlite")]) == 0


def test_config_check_prints_resolved_config(sim_config_path, capsys):
    assert main(["config", "check", str(sim_config_path), "--set", "laser.tile_size=0.04"]) == 0
    out = capsys.readouterr().out
    assert "OK" in out and "tile_size = 0.04" in out


def test_config_check_names_every_missing_file(repo_root, capsys):
    """The example cell names a Zenoh config and a serial port this machine does not have."""
    assert main(["config", "check", str(repo_root / "config" / "cell.example.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "hmi.zenoh_config: Zenoh config file /etc/cellctl/zenoh.json5 does not exist" in err[0]
    assert "devices.laser_source: serial port /dev/ttyUSB0 does not exist" in err[0]
    assert main(["config", "check", "--no-files", str(repo_root / "config" / "cell.example.toml")]) == 0


def test_config_check_looks_inside_the_zenoh_config(repo_root, tmp_path, capsys):
    cfg = tmp_path / "cell.toml"
    text = (repo_root / "config" / "cell.example.toml").read_text()
    zenoh = tmp_path / "zenoh.json5"
    zenoh.write_text((repo_root / "config" / "zenoh-cell.example.json5").read_text())
    cfg.write_text(text.replace('zenoh_config = "/etc/cellctl/zenoh.json5"', f'zenoh_config = "{zenoh}"'))
    assert main(["config", "check", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "transport/link/tls/root_ca_certificate: file /etc/cellctl/tls/plant-ca.pem does not exist" in err
    assert "transport/auth/usrpwd/dictionary_file: file /etc/cellctl/zenoh-users.txt does not exist" in err


def test_config_check_bad_file(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text("[cell]\nid = 'x'\n")
    assert main(["config", "check", str(p)]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "required key is missing" in err


def test_plan_from_fake_captures(tmp_path, capsys):
    caps = tmp_path / "caps"
    assert main(["fake", "capture", "--scene", "holes_panel", "--out", str(caps), "--width", "640", "--height", "480"]) == 0
    out = tmp_path / "plan"
    assert main(["plan", "--capture", str(caps), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "coverage" in text
    plan = json.loads((out / "plan.json").read_text())
    assert any("clip" in t for t in plan["tiles"]), "a panel with holes needs clipped tiles"
    assert (out / "plan.script").read_text().count("movel(") == len(plan["tiles"])


def test_plan_with_corrupt_capture_names_the_file(tmp_path, capsys):
    caps = tmp_path / "caps"
    main(["fake", "capture", "--out", str(caps), "--width", "320", "--height", "240"])
    (caps / "depth.png").write_bytes(b"not a png")
    assert main(["plan", "--capture", str(caps), "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "depth.png: not a readable PNG" in err[0]


def test_plan_from_a_realsense_recording_matches_the_capture_folder(tmp_path):
    pytest.importorskip("pyrealsense2")
    folder, rec = tmp_path / "folder", tmp_path / "rec.db3"
    for out in (folder, rec):
        assert main(["fake", "capture", "--scene", "bent_coupon", "--out", str(out), "--width", "320", "--height", "240"]) == 0
    assert (tmp_path / "rec.pose.json").exists()
    plans = []
    for src in (folder, rec):
        out = tmp_path / f"plan-{src.name}"
        assert main(["plan", "--capture", str(src), "--out", str(out)]) == 0
        plans.append(json.loads((out / "plan.json").read_text()))
    a, b = plans
    assert [t["id"] for t in a["tiles"]] == [t["id"] for t in b["tiles"]]
    assert all(abs(x - y) < 1e-6 for ta, tb in zip(a["tiles"], b["tiles"]) for x, y in zip(ta["pose"], tb["pose"]))
