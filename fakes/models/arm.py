"""The simulated arm's fault kinds, shared by both arm models.

The arm has two behaviour models on purpose, held to the same Robot contract
(tests/drivers/test_robot_contract.py): ``fakes.robot.FakeRobot`` moves the TCP along a straight
line timed by distance, speed and acceleration, with a reach sphere, computed lazily from the
clock (microseconds per call, so the supervisor's tests and benchmarks run thousands of tiles);
``fakes.ur_controller.model.Controller`` is a UR e-Series controller with its kinematics, joint
solutions, safety planes, program runtime and control script, ticked at 500 Hz behind RTDE for
the real ur-rtde driver. What they share is what a fault does to an arm, below.
"""

from __future__ import annotations

# fault kind -> what it does to the arm, in both models
ARM_FAULTS: dict[str, str] = {
    "robot_protective_stop": "protective stop: the arm stops where it is and refuses moves until recovered",
    "robot_estop": "emergency stop: the arm stops; recovery is refused while the stop lasts",
    "robot_link_down": "the link to the controller drops: calls fail as unavailable",
    "move_stall": "a move makes no progress (and reports moving) until it is stopped",
    "not_remote": "the controller is in local control: moves are refused",
}

# faults only a networked controller has
RTDE_FAULTS: dict[str, str] = {
    "robot_link_silent": "the link goes silent without closing, as with a pulled cable",
}
