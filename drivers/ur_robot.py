"""The UR driver moved to the ``drivers.ur`` package; this name stays for existing imports and
registry targets (``drivers.ur_robot:URRobot``)."""

from drivers.ur import MoveProgress, RobotLimits, URRobot, URRobotOptions, release_quarantined

__all__ = ["MoveProgress", "RobotLimits", "URRobot", "URRobotOptions", "release_quarantined"]
