"""Remake the .bag fixtures: ``bent-64x48/`` (a capture folder), ``bent-64x48.bag`` (two frames of
that capture recorded by pyrealsense2 2.54, the last release that writes .bag and drives an L515)
and ``one-frame.bag`` (a single frame, which the 2.59 pipeline does not play).

    .venv/bin/python tests/data/make_bag_fixture.py                               # the capture folder
    PYTHONPATH=. /path/to/rs254-venv/bin/python tests/data/make_bag_fixture.py    # the .bag files

The second venv needs only pyrealsense2==2.54.2.5684, numpy, pillow, pydantic and structlog.
"""

from pathlib import Path

from drivers.capture_folder import read_capture
from fakes.recording import records_bag, write_recording

HERE = Path(__file__).resolve().parent
FOLDER = HERE / "bent-64x48"

if records_bag():
    capture = read_capture(FOLDER)
    write_recording([capture, capture], HERE / "bent-64x48.bag")
    write_recording(capture, HERE / "one-frame.bag")
else:
    from fakes.recording import write_scene_capture

    write_scene_capture("bent_coupon", FOLDER, width=64, height=48, seed=7)
print("wrote", HERE)
