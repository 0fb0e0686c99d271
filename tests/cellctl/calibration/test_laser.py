"""Laser focus and TCP: marks fired by the fake laser from a true focal length and laser frame off the
nominal, measured in the fake camera's colour; the issue's goals and the refusals."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

from cellctl.calibration.errors import CalibrationError
from cellctl.calibration.laser import cross_pattern, plan_marks, read_laser_session, sequence, solve_laser, standoff_order
from cellctl.cli import main
from cellctl.core import geometry
from cellctl.runtime.config import load_config
from fakes.laser_marks_tool import record_laser_session

# true focal length 1.2 mm longer than nominal, the beam 0.5 mm off the nominal axis and turned 0.57 deg
TRUTH = ["sim.truth.focal_length_error=0.0012", "sim.truth.laser_error=[0.0004, -0.0003, 0.0, 0.0, 0.0, 0.01]"]
SMALL = ["camera.width=640", "camera.height=480"]  # the default run's images; full size is in the slow case


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    loaded = load_config(None, [*TRUTH, *SMALL])
    out = tmp_path_factory.mktemp("laser-session")
    session, truth = record_laser_session(loaded.config, out)
    return loaded.config, out, session, truth


def _check_goal(config, session, truth):
    cal = solve_laser(session, config)
    assert abs(cal.focal_length - truth["focal_length"]) < 0.0003, cal.summary()
    assert np.linalg.norm(cal.tcp() - np.asarray(truth["tcp_flange"])) < 0.0005, cal.summary()
    # and it was worth doing: the nominal frames were off by more than the goals allow
    assert abs(config.laser.focal_length - truth["focal_length"]) > 0.001
    assert np.linalg.norm(cal.nominal_tcp() - np.asarray(truth["tcp_flange"])) > 0.001
    return cal


def test_finds_the_true_focal_length_and_laser_tcp(recorded):
    config, _, session, truth = recorded
    cal = _check_goal(config, session, truth)
    assert all(m.found for m in cal.marks)
    body = cal.body()
    assert body["change_from_nominal"]["focal_length_mm"] == pytest.approx(1.2, abs=0.3)
    assert len(body["marks"]) == config.calibration.laser.marks


def test_the_offline_cli_writes_the_laser_calibration_the_config_then_uses(recorded, tmp_path):
    config, out, _, truth = recorded
    assert main(["calibrate", "laser", "--from", str(out), "--out", str(tmp_path), *sum((["--set", s] for s in SMALL), [])]) == 0
    data = json.loads((tmp_path / "laser-calibration.json").read_text())
    assert data["kind"] == "laser" and data["id"].startswith("laser-")
    assert abs(data["focal_length"] - truth["focal_length"]) < 0.0003
    used = load_config(None, [f"frames.calibration={tmp_path / 'laser-calibration.json'}"]).config
    assert used.laser.focal_length == pytest.approx(data["focal_length"])
    assert np.allclose(used.T_flange_laser, np.asarray(data["T_flange_laser"]))


def test_a_focus_outside_the_series_is_refused(tmp_path):
    config = load_config(None, ["sim.truth.focal_length_error=0.0065", *SMALL]).config
    session, _ = record_laser_session(config)
    with pytest.raises(CalibrationError, match="narrowest line is at the end of the standoffs fired"):
        solve_laser(session, config)


def test_marks_that_did_not_burn_are_named(recorded):
    config, _, session, _ = recorded
    blank = replace(session, after=session.before)
    with pytest.raises(CalibrationError, match=r"0 of 11 marks measured, needs 5 \(#0: no mark found"):
        solve_laser(blank, config)


def test_the_run_as_data_has_every_mark_at_its_standoff_with_a_low_power_cross():
    config = load_config(None).config
    params = config.calibration.laser
    seq = sequence(config)
    assert len(seq["marks"]) == params.marks and len(seq["capture_pose"]) == 6
    coupon = np.asarray(params.coupon)
    marks = plan_marks(coupon, config.laser.focal_length, params)
    standoffs = sorted(m.standoff for m in marks)
    assert standoffs[0] == pytest.approx(config.laser.focal_length - 5 * params.standoff_step)
    assert standoffs[-1] == pytest.approx(config.laser.focal_length + 5 * params.standoff_step)
    for m in marks:
        T = geometry.pose_to_matrix(m.pose)
        # beam into the coupon, focal plane where planned, the mark's centre on the coupon
        assert T[:3, 2] @ coupon[:3, 2] == pytest.approx(-1.0)
        assert (T[:3, 3] - m.centre) @ coupon[:3, 2] == pytest.approx(m.standoff)
        assert m.power == params.power and m.pattern.clip is not None
    # consecutive marks are far apart in standoff, so a drift cannot pass for focus
    fired = [m.standoff for m in marks]
    assert min(abs(a - b) for a, b in zip(fired, fired[1:])) >= 2 * params.standoff_step - 1e-9
    assert sorted(standoff_order(11)) == list(range(11))
    cross = cross_pattern(0.008, 0.0002)
    assert cross.area() == pytest.approx(2 * 0.008 * 0.0002 - 0.0002**2)


def test_a_session_folder_missing_its_marks_is_named(recorded, tmp_path):
    _, out, _, _ = recorded
    shutil.copytree(out, tmp_path / "s")
    (tmp_path / "s" / "marks.json").unlink()
    from cellctl.core.errors import CaptureError

    with pytest.raises(CaptureError, match="marks.json: missing"):
        read_laser_session(tmp_path / "s")


@pytest.mark.slow
def test_full_resolution_goal():
    config = load_config(None, TRUTH).config
    session, truth = record_laser_session(config)
    _check_goal(config, session, truth)
