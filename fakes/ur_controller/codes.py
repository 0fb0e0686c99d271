"""What the emulated controller's numbers mean, as UR and ur-rtde define them: robot and safety
modes, safety status bits, runtime states, and the command ids of ur-rtde's control script.

Read from UR's RTDE guide (the values ur-rtde's ``RobotState``/``SafetyStatus`` enums use) and
ur-rtde 1.6.5's ``include/ur_rtde/rtde.h`` (``RobotCommand::Type``).
"""

from __future__ import annotations

# robot_mode (RTDE guide)
NO_CONTROLLER, DISCONNECTED, CONFIRM_SAFETY, BOOTING, POWER_OFF, POWER_ON, IDLE, BACKDRIVE, RUNNING = range(-1, 8)
ROBOT_MODE_NAMES = {
    -1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
    4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING",
}
# safety_mode (RTDE guide)
SAFETY_NORMAL, SAFETY_REDUCED, SAFETY_PROTECTIVE_STOP = 1, 2, 3
SAFETY_SYSTEM_EMERGENCY_STOP = 6
SAFETY_MODE_NAMES = {
    1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
    6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT",
}
# safety_status_bits (RTDE guide; ur-rtde SafetyStatus enum)
BIT_NORMAL, BIT_REDUCED, BIT_PROTECTIVE, BIT_RECOVERY, BIT_SAFEGUARD = 0, 1, 2, 3, 4
BIT_SYSTEM_ESTOP, BIT_ROBOT_ESTOP, BIT_ESTOP, BIT_VIOLATION, BIT_FAULT, BIT_STOPPED_DUE_TO_SAFETY = 5, 6, 7, 8, 9, 10
# runtime_state (RTDE guide; ur-rtde RuntimeState)
STOPPING, STOPPED, PLAYING, PAUSING, PAUSED, RESUMING = range(6)

# ur-rtde RTDE::RobotCommand::Type, read from include/ur_rtde/rtde.h
CMD = {
    "NO_CMD": 0, "MOVEJ": 1, "MOVEJ_IK": 2, "MOVEL": 3, "MOVEL_FK": 4, "SET_PAYLOAD": 17,
    "SET_TCP": 29, "GET_INVERSE_KINEMATICS_ARGS": 30, "PROTECTIVE_STOP": 31, "STOPL": 33, "STOPJ": 34,
    "SET_WATCHDOG": 35, "IS_POSE_WITHIN_SAFETY_LIMITS": 36, "IS_JOINTS_WITHIN_SAFETY_LIMITS": 37,
    "GET_TCP_OFFSET": 40, "GET_FORWARD_KINEMATICS_DEFAULT": 43, "GET_FORWARD_KINEMATICS_ARGS": 44,
    "GET_INVERSE_KINEMATICS_DEFAULT": 46, "IS_STEADY": 47, "GET_ACTUAL_TOOL_FLANGE_POSE": 58,
    "GET_INVERSE_KINEMATICS_HAS_SOLUTION_DEFAULT": 60, "GET_INVERSE_KINEMATICS_HAS_SOLUTION_ARGS": 61,
    "STOP_SCRIPT": 255,
}
# commands the script's main loop treats as "realtime": process and signal ready, no done/clear cycle
REALTIME_CMDS = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71}
RDY_FOR_CMD, DONE_WITH_CMD = 1, 2  # UR_CONTROLLER_RDY_FOR_CMD / _DONE_WITH_CMD

REMOTE_REFUSED = "Command is not allowed due to safety reasons"  # assumption: local-mode reply text
RUNTIME_NAMES = ["STOPPING", "STOPPED", "PLAYING", "PAUSING", "PAUSED", "RESUMING"]
