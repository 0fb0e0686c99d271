"""The standoff check before a tile fires: the end effector's distance sensors against what the
plan expects at the settled pose (docs/calibration.md). Within ``limits.touch_up`` the pose is
corrected and the robot re-settles; beyond it, or with a sensor that reads nothing or is stuck
where all three are needed, the tile does not fire and the job holds with the reason.
"""

from __future__ import annotations

from urllib.parse import urlsplit

from cellctl.calibration.standoff import (
    SensorGeometry,
    StandoffCheck,
    StandoffWatch,
    expected_on_local,
    expected_on_surface,
    local_surface,
)
from cellctl.core.errors import CellError
from cellctl.core.vocab import Cause
from cellctl.runtime.supervisor.context import CellContext
from cellctl.runtime.supervisor.reporting import Fault


class StandoffStep:
    def __init__(self, ctx: CellContext):
        self.ctx = ctx
        section = ctx.config.distance_sensors
        scheme = urlsplit(str(ctx.config.devices.distance_sensors)).scheme
        self.geometry = SensorGeometry.from_config(section) if section.sensors and scheme != "none" else None
        self._watch: StandoffWatch | None = None
        self._job: str | None = None

    @property
    def enabled(self) -> bool:
        return self.geometry is not None

    def check(self, job, tile, actual_pose) -> StandoffCheck:
        """Read the sensors at the settled ``actual_pose`` and judge them against the plan."""
        assert self.geometry is not None
        if self._job != job.id:  # a new job: the stuck-sensor history starts again
            self._job = job.id
            self._watch = StandoffWatch(self.geometry, count=self.ctx.config.distance_sensors.stuck_readings)
        try:
            reading = self.ctx.devices.distance_sensors.read()
        except CellError as exc:
            raise Fault(Cause.DISTANCE_SENSOR, f"tile {tile.id}: distance sensors: {exc}") from None
        geom, config = self.geometry, self.ctx.config
        surface = getattr(job, "surface", None)
        if surface is not None:  # the job's own model, while it is in memory
            expected = lambda T: expected_on_surface(surface, geom, T)
        else:  # after a restart or from a plan file: the tile's neighbourhood from the plan alone
            local = local_surface(job.plan, tile)
            expected = lambda T: expected_on_local(local, geom, T)
        touch_up = config.limits.touch_up
        return self._watch.check(tile.id, tile.pose, job.plan.focal_length + tile.focus_offset, actual_pose,
                                 config.T_flange_laser, reading.distances, expected, touch_up.standoff, touch_up.angle)
