"""Universal Robots arm over RTDE, through the ur-rtde client (``rtde_control``, ``rtde_receive``,
``rtde_io``), plus a small dashboard-server client of its own.

- ``codes``: what the controller's numbers mean (modes, status bits, the progress register);
- ``options``: ``[driver.robot]`` and the cell-wide settings the driver is given;
- ``dashboard``: the dashboard-server client (port 29999);
- ``calls``: every rtde_control / rtde_io call on one thread with a deadline; rtde_io quarantine;
- ``session``: the ur-rtde interfaces of one connection, reconnecting after a drop;
- ``robot``: ``URRobot``, the Robot Protocol on top of a session.

The registry reaches the driver as ``ur-rtde://HOST`` (``drivers.ur:URRobot``).
"""

from drivers.ur.calls import release_quarantined
from drivers.ur.codes import MoveProgress, RobotSample
from drivers.ur.options import RobotLimits, URRobotOptions
from drivers.ur.robot import URRobot

__all__ = ["MoveProgress", "RobotLimits", "RobotSample", "URRobot", "URRobotOptions", "release_quarantined"]
