"""The emulated arm's motion: one move along a path with an online trapezoidal profile
(``Motion``), and the controller's part that starts moves, advances them every tick, follows a
linear move with continuous joint solutions, and checks poses against the joint limits and the
safety planes (``ArmMotion``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from structlog import get_logger

from cellctl.core import geometry
from fakes import ur_kinematics as kin

log = get_logger(__name__)



class Motion:
    """One move along a path parameter u in [0, 1] with an online trapezoidal profile: the speed
    is the least of the commanded limit, what acceleration allows, and what still lets it stop at
    the end (sqrt(2 a d)). A stop turns it into a deceleration ramp; a speed fraction of 0 freezes it."""

    def __init__(self, kind: str, q0: np.ndarray, T0: np.ndarray, q1: np.ndarray | None, T1: np.ndarray | None,
                 v: float, a: float, length_lin: float, length_ang: float):
        self.kind = kind  # "linear" (TCP straight line) or "joint"
        self.q0, self.T0, self.q1, self.T1 = q0, T0, q1, T1
        self.v, self.a = v, a
        self.length_lin, self.length_ang = length_lin, length_ang
        self.u = 0.0
        self.ud = 0.0
        self.stop_decel: float | None = None  # in u/s^2 once a stop was requested
        limits = [(length_lin, v, a), (length_ang, v, a)]
        vmax, amax = math.inf, math.inf
        for length, vel, acc in limits:
            if length > 1e-12:
                vmax = min(vmax, vel / length)
                amax = min(amax, acc / length)
        self.vmax, self.amax = vmax, amax
        self.done = not math.isfinite(vmax)  # nothing to do
        if self.kind == "linear" and T0 is not None and T1 is not None:
            self._R0 = T0[:3, :3]
            self._rv = geometry.matrix_to_rotvec(T0[:3, :3].T @ T1[:3, :3])

    def request_stop(self, decel: float) -> None:
        """Decelerate at ``decel`` (m/s^2 along the path, rad/s^2 for rotation-only moves)."""
        length = self.length_lin if self.length_lin > 1e-9 else max(self.length_ang, 1e-9)
        d = decel / length
        self.stop_decel = d if self.stop_decel is None else max(self.stop_decel, d)

    def advance(self, dt: float, speed_fraction: float = 1.0) -> None:
        if self.done:
            return
        if not math.isfinite(dt):
            self.u, self.ud, self.done = (1.0 if self.stop_decel is None else self.u), 0.0, True
            return
        if self.stop_decel is not None:
            ud = max(0.0, self.ud - self.stop_decel * dt)
            self.u = min(1.0, self.u + 0.5 * (self.ud + ud) * dt)
            self.ud = ud
            if ud <= 0.0 or self.u >= 1.0:
                self.done, self.ud = True, 0.0
            return
        remaining = 1.0 - self.u
        ud = min(self.vmax * speed_fraction, self.ud + self.amax * dt, math.sqrt(2.0 * self.amax * remaining))
        if speed_fraction > 0 and ud <= 0.0:
            ud = min(self.amax * dt, remaining / dt)
        self.ud = max(ud, 0.0)
        self.u = min(1.0, self.u + self.ud * dt)
        if 1.0 - self.u < 1e-12:
            self.u, self.ud, self.done = 1.0, 0.0, True

    def tcp_at(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = self.T0[:3, 3] + self.u * (self.T1[:3, 3] - self.T0[:3, 3])
        T[:3, :3] = self._R0 @ geometry.rotvec_to_matrix(self.u * self._rv)
        return T

    def q_at(self) -> np.ndarray:
        return self.q0 + self.u * (self.q1 - self.q0)


class ArmMotion:
    """The controller's motion part (a mixin of ``Controller``: it shares the controller's state,
    ``q``, ``T_tcp``, ``motion``, ``tcp_offset``, ``settings``)."""

    # --- kinematics -------------------------------------------------------------------------------
    def forward_tcp(self, q: Sequence[float], tcp: Sequence[float] | None = None) -> np.ndarray:
        return kin.forward_tcp(self.arm, q, self.tcp_offset if tcp is None else tcp)

    def solve_ik(self, T_base_tcp: np.ndarray, qnear: Sequence[float] | None = None, verify: bool = True) -> np.ndarray | None:
        T_flange = T_base_tcp @ geometry.invert(geometry.pose_to_matrix(self.tcp_offset))
        sols = kin.inverse(self.arm, T_flange, verify=verify)
        return kin.nearest(self.arm, sols, self.q if qnear is None else qnear)

    def in_safety_box(self, p: Sequence[float]) -> bool:
        lo, hi = self.settings.safety_box_min, self.settings.safety_box_max
        if lo is None or hi is None:
            return True
        return all(lo[i] - 1e-9 <= p[i] <= hi[i] + 1e-9 for i in range(3))

    def within_safety_limits(self, pose: Sequence[float]) -> bool:
        """UR's is_within_safety_limits(pose): reachable by inverse kinematics within joint limits
        and inside the safety planes (here: the configured box)."""
        T = geometry.pose_to_matrix(pose)
        return self.in_safety_box(T[:3, 3]) and self.solve_ik(T) is not None

    # --- moves ------------------------------------------------------------------------------------
    def speed_fraction(self) -> float:
        if self.fault_active("move_stall") is not None:
            return 0.0
        return self.speed_slider

    def _follow(self, T_from: np.ndarray, T_to: np.ndarray, q: np.ndarray) -> np.ndarray | None:
        """Joint positions at ``T_to`` reached continuously along the line from ``T_from``: the
        line is walked in steps small enough for no joint to jump (a long step happens when the
        simulation runs much faster than real time), or None where the arm cannot follow it."""
        steps = max(1, int(np.ceil(np.linalg.norm(T_to[:3, 3] - T_from[:3, 3]) / 0.01)))
        r_rel = geometry.matrix_to_rotvec(T_from[:3, :3].T @ T_to[:3, :3])
        for k in range(1, steps + 1):
            s = k / steps
            T = np.eye(4)
            T[:3, 3] = T_from[:3, 3] + s * (T_to[:3, 3] - T_from[:3, 3])
            T[:3, :3] = T_from[:3, :3] @ geometry.rotvec_to_matrix(s * r_rel)
            q_next = self.solve_ik(T, q, verify=False)
            if q_next is None or np.max(np.abs(q_next - q)) > 0.5:
                log.info("emulator follow failed", step=k, steps=steps, no_ik=q_next is None,
                         jump=None if q_next is None else float(np.max(np.abs(q_next - q))), q=q.round(3).tolist())
                return None
            q = q_next
        return q

    def _advance_motion(self, dt_real: float) -> None:
        m = self.motion
        T_prev = self.T_tcp
        q_prev = self.q
        if m is not None and not m.done:
            m.advance(self.sim_dt(dt_real), self.speed_fraction())
            if m.kind == "joint":
                self.q = m.q_at()
                self.T_tcp = self.forward_tcp(self.q)
            else:
                T = m.tcp_at()
                if not self.in_safety_box(T[:3, 3]):
                    self.T_tcp = T
                    self.protective_stop("TCP position limit")
                    m.done = True
                elif m.done or self._ticks % self._ik_every == 0:
                    q = self._follow(self.forward_tcp(self.q), T, self.q)  # from where q is, not the last T
                    if q is None:
                        # no continuous joint solution on the way: the arm cannot follow the line
                        self.protective_stop("linear move through a singularity or out of reach")
                        m.done = True
                    else:
                        self.q = q
                    self.T_tcp = T
                else:
                    self.T_tcp = T
            if m.done:
                self.motion = None
        if dt_real > 0:
            dp = (self.T_tcp[:3, 3] - T_prev[:3, 3]) / dt_real
            dr = geometry.matrix_to_rotvec(self.T_tcp[:3, :3] @ T_prev[:3, :3].T) / dt_real
            self.tcp_speed = np.concatenate([dp, dr])
            self.qd = (self.q - q_prev) / dt_real
        if self.motion is None:
            self.tcp_speed = np.zeros(6)
            self.qd = np.zeros(6)

    def moving(self) -> bool:
        return self.motion is not None and not self.motion.done

    def start_linear(self, T_target: np.ndarray, v: float, a: float) -> Motion:
        dist = float(np.linalg.norm(T_target[:3, 3] - self.T_tcp[:3, 3]))
        _, angle = geometry.pose_distance(geometry.matrix_to_pose(self.T_tcp), geometry.matrix_to_pose(T_target))
        m = Motion("linear", self.q.copy(), self.T_tcp.copy(), None, T_target, v, a, dist, angle)
        self.motion = None if m.done else m
        self.counters["moves"] += 1
        return m

    def start_joint(self, q_target: np.ndarray, v: float, a: float) -> Motion:
        span = float(np.max(np.abs(q_target - self.q)))
        m = Motion("joint", self.q.copy(), None, q_target.copy(), None, v, a, 0.0, span)
        self.motion = None if m.done else m
        self.counters["moves"] += 1
        return m
