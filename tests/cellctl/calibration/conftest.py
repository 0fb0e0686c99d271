from __future__ import annotations

import pytest

from cellctl.runtime.config import load_config

# the goal: a true T_flange_camera 5 mm / 2 degrees off the nominal
CAMERA_ERROR = "[0.003, -0.004, 0.0, 0.02, -0.025, 0.01]"


@pytest.fixture(scope="module")
def camera_session(tmp_path_factory):
    """15 stations around the board at 0.5 mm depth noise, 640x480 to keep the default run quick."""
    from fakes.calibration_tool import record_camera_session

    loaded = load_config(None, [f"sim.truth.camera_error={CAMERA_ERROR}", "sim.depth_noise=0.0005",
                                "camera.width=640", "camera.height=480"])
    out = tmp_path_factory.mktemp("camera-session")
    truth = record_camera_session(loaded.config, out, 15)
    return loaded, out, truth
