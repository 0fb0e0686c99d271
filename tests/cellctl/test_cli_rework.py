"""`cellctl rework` on recorded-style captures of the simulated layered panel, as an engineer runs
it: first scan, plan, fire (the fake capture tool), rework, and the errors it gives."""

from __future__ import annotations

import json

import pytest

from cellctl.cli import main
from cellctl.inspection.rework import plan_digest
from cellctl.planning.plan import load_plan

SMALL = ["--width", "640", "--height", "480"]


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    d = tmp_path_factory.mktemp("rework")
    assert main(["fake", "capture", "--scene", "layered_panel", "--out", str(d / "before"), *SMALL]) == 0
    assert main(["plan", "--capture", str(d / "before"), "--out", str(d / "plan")]) == 0
    assert main(["fake", "capture", "--scene", "layered_panel", "--fire", str(d / "plan" / "plan.json"), "--truth",
                 "--seed", "3", "--out", str(d / "after"), *SMALL]) == 0
    return d


def test_rework_writes_the_residue_picture_and_a_rework_plan(scans, capsys):
    d = scans
    out = d / "rw"
    rc = main(["rework", "--plan", str(d / "plan" / "plan.json"), "--before", str(d / "before"),
               "--capture", str(d / "after"), "--out", str(out), "--stack", "aero_3layer"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "residue area" in printed and "of topcoat or above" in printed
    summary = json.loads((out / "residue.json").read_text())
    truth = json.loads((d / "after" / "truth.json").read_text())
    true_left = truth["top_layer_m2"]["topcoat"] / truth["part_area_m2"]
    assert summary["residue_fraction"] == pytest.approx(true_left, abs=0.015)
    assert f"{summary['residue_area_m2'] * 1e4:.2f} cm2" in printed.replace("\n", " ")
    assert summary["shading_from"] == "first scan" and summary["layer"] == "topcoat" and summary["pass"] == 1
    rework = load_plan(out / "plan.json")
    assert rework.kind == "rework" and rework.meta["stack"] == "aero_3layer"
    assert rework.follows["sha256"] == plan_digest(load_plan(d / "plan" / "plan.json"))
    assert rework.follows["pass"] == 1 and rework.meta["pass"] == 2
    for name in ("residue.png", "plan.png", "plan.script"):
        assert (out / name).stat().st_size > 1000
    # the same captures after the last allowed pass: reported, no plan
    rc = main(["rework", "--plan", str(d / "plan" / "plan.json"), "--capture", str(d / "after"), "--out", str(out),
               "--stack", "aero_3layer", "--pass", "9"])
    assert rc == 0 and not (out / "plan.json").exists()
    assert "no rework: pass 9 was the last" in capsys.readouterr().out.replace("\n", " ")


@pytest.mark.parametrize("extra, words", [
    (["--stack", "nope"], "--stack: no stack named 'nope'"),
    (["--stack", "aero_3layer", "--layer", "lacquer"], "--layer: no layer 'lacquer' in the stack"),
    ([], "which coating stack? give --stack or set process.stack"),
])
def test_rework_errors_are_one_line(scans, capsys, extra, words):
    d = scans
    rc = main(["rework", "--plan", str(d / "plan" / "plan.json"), "--capture", str(d / "after"),
               "--out", str(d / "bad"), *extra])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and words in err and "\n" not in err
