"""Forward and analytic inverse kinematics of the UR e-Series arms (UR5e, UR10e), pure numpy.

The emulated controller uses these so ``getInverseKinematics``, ``isPoseWithinSafetyLimits`` and
``actual_q`` give the answers a real arm would: the DH parameters are Universal Robots' published
ones (the standard-DH table in UR's "DH parameters for calculations of kinematics and dynamics"
article), and the inverse is the closed form of K. P. Hawkins, "Analytic Inverse Kinematics for
the Universal Robots UR-5/UR-10 Arms" (2013), up to eight solutions per pose. Frames: ``T_base_flange``
is the tool flange in the robot base frame; a TCP offset is a UR pose in the flange frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import optimize

from cellctl.core import geometry

TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class URArm:
    name: str
    d: tuple[float, float, float, float, float, float]
    a: tuple[float, float, float, float, float, float]
    alpha: tuple[float, float, float, float, float, float]
    joint_min: float = -TWO_PI  # e-Series joints turn +-360 degrees
    joint_max: float = TWO_PI

    @property
    def reach(self) -> float:
        """Shoulder-to-wrist reach, for messages: |a2| + |a3| + the wrist offsets."""
        return abs(self.a[1]) + abs(self.a[2]) + self.d[4] + self.d[5]


_ALPHA = (np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0)
UR10E = URArm("UR10e", d=(0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655), a=(0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0), alpha=_ALPHA)
UR5E = URArm("UR5e", d=(0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996), a=(0.0, -0.425, -0.3922, 0.0, 0.0, 0.0), alpha=_ALPHA)
ARMS = {"UR10e": UR10E, "UR5e": UR5E}


def _dh(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def forward(arm: URArm, q: Sequence[float]) -> np.ndarray:
    """T_base_flange for joint positions ``q`` (radians)."""
    T = np.eye(4)
    for i in range(6):
        T = T @ _dh(float(q[i]), arm.d[i], arm.a[i], arm.alpha[i])
    return T


def forward_tcp(arm: URArm, q: Sequence[float], tcp_offset: Sequence[float] = (0, 0, 0, 0, 0, 0)) -> np.ndarray:
    """T_base_tcp: the flange pose composed with the TCP offset (a UR pose in the flange frame)."""
    return forward(arm, q) @ geometry.pose_to_matrix(tcp_offset)


def _wrap(x: float) -> float:
    return float((x + np.pi) % TWO_PI - np.pi)


def inverse(arm: URArm, T_base_flange: np.ndarray, eps: float = 1e-9, verify: bool = True, q6_des: float = 0.0) -> list[np.ndarray]:
    """Every joint solution (each joint in [-pi, pi)) that puts the flange at ``T_base_flange``.

    ``verify`` re-checks each candidate by forward kinematics (drops spurious branches near
    singularities); the emulator's per-tick tracking turns it off for speed. At the wrist
    singularity (sin q5 = 0) q4 and q6 turn about one axis and q6 is free: ``q6_des`` is tried
    first, then a scan, and the first q6 the elbow can close with is kept."""
    d1, _, _, d4, d5, d6 = arm.d
    a2, a3 = arm.a[1], arm.a[2]
    T = np.asarray(T_base_flange, dtype=float)
    p06 = T[:3, 3]
    p05 = p06 - d6 * T[:3, 2]
    r = float(np.hypot(p05[0], p05[1]))
    if r < abs(d4) - eps:
        return []  # the wrist centre lies inside the cylinder the shoulder offset sweeps
    psi = float(np.arctan2(p05[1], p05[0]))
    phi = float(np.arccos(np.clip(d4 / max(r, eps), -1.0, 1.0)))
    T60 = geometry.invert(T)
    solutions: list[np.ndarray] = []
    for t1 in (psi + phi + np.pi / 2, psi - phi + np.pi / 2):
        s1, c1 = np.sin(t1), np.cos(t1)
        c5 = (p06[0] * s1 - p06[1] * c1 - d4) / d6
        if abs(c5) > 1.0 + 1e-9:
            continue
        c5 = float(np.clip(c5, -1.0, 1.0))
        t5s = (np.arccos(c5), -np.arccos(c5))
        for t5 in t5s[:1] if t5s[0] == t5s[1] else t5s:
            s5 = np.sin(t5)
            t6s: list[float] = []
            if abs(s5) > 1e-12:
                X60, Y60 = T60[:3, 0], T60[:3, 1]
                t6s.append(float(np.arctan2((-X60[1] * s1 + Y60[1] * c1) / s5, (X60[0] * s1 - Y60[0] * c1) / s5)))
            if abs(s5) < 1e-4:  # at or near the singularity the division above is noise: scan as well
                t6s += [q6_des] + list(np.linspace(-np.pi, np.pi, 72, endpoint=False))
            T01_inv = geometry.invert(_dh(t1, d1, 0.0, arm.alpha[0]))
            T45 = _dh(t5, d5, 0.0, arm.alpha[4])

            def elbow(t6: float) -> tuple[np.ndarray, np.ndarray, float, float]:
                T14 = T01_inv @ T @ geometry.invert(T45 @ _dh(t6, d6, 0.0, arm.alpha[5]))  # inv(T01) T06 inv(T46)
                p13 = T14[:3, 3] - d4 * T14[:3, 1]
                n13 = float(np.linalg.norm(p13))
                return T14, p13, n13, (n13 * n13 - a2 * a2 - a3 * a3) / (2.0 * a2 * a3)

            closing = next(((t6, e) for t6 in t6s if abs((e := elbow(t6))[3]) <= 1.0 + 1e-7), None)
            if closing is None and len(t6s) > 2:
                # singular wrist at the edge of reach (arm stretched): one q6 closes the elbow
                # exactly and the scan steps over it, so home in on the scan's nearest miss
                best = min(t6s, key=lambda t6: abs(elbow(t6)[3]))
                step = np.pi / 36
                fit = optimize.minimize_scalar(lambda t6: abs(elbow(t6)[3]), bounds=(best - step, best + step),
                                               method="bounded", options={"xatol": 1e-12})
                if abs(elbow(fit.x)[3]) <= 1.0 + 1e-7:
                    closing = (float(fit.x), elbow(fit.x))
            if closing is not None:
                t6, (T14, p13, n13, c3) = closing
                c3 = float(np.clip(c3, -1.0, 1.0))
                t3s = (np.arccos(c3), -np.arccos(c3))
                for t3 in t3s[:1] if t3s[0] == t3s[1] else t3s:
                    t2 = float(-np.arctan2(p13[1], -p13[0]) + np.arcsin(np.clip(a3 * np.sin(t3) / max(n13, eps), -1.0, 1.0)))
                    T34 = geometry.invert(_dh(t2, 0.0, a2, arm.alpha[1]) @ _dh(t3, 0.0, a3, arm.alpha[2])) @ T14
                    t4 = float(np.arctan2(T34[1, 0], T34[0, 0]))
                    solutions.append(np.array([_wrap(v) for v in (t1, t2, t3, t4, t5, t6)]))
    if verify:
        solutions = [q for q in solutions if np.allclose(forward(arm, q), T, atol=1e-6)]
    return solutions


def nearest(arm: URArm, solutions: list[np.ndarray], qnear: Sequence[float]) -> np.ndarray | None:
    """The solution closest to ``qnear``, each joint shifted by whole turns to the nearest value
    that stays within the joint limits (what UR's ``get_inverse_kin(x, qnear)`` returns)."""
    qn = np.asarray(qnear, dtype=float)
    best, best_cost = None, np.inf
    for q in solutions:
        shifted = q + TWO_PI * np.round((qn - q) / TWO_PI)
        for i in range(6):  # keep within limits after the shift
            while shifted[i] > arm.joint_max:
                shifted[i] -= TWO_PI
            while shifted[i] < arm.joint_min:
                shifted[i] += TWO_PI
        cost = float(np.sum((shifted - qn) ** 2))
        if cost < best_cost:
            best, best_cost = shifted, cost
    return best


def inverse_tcp(
    arm: URArm, T_base_tcp: np.ndarray, qnear: Sequence[float], tcp_offset: Sequence[float] = (0, 0, 0, 0, 0, 0)
) -> np.ndarray | None:
    """Joint positions nearest ``qnear`` that put the TCP at ``T_base_tcp``, or None."""
    T_base_flange = np.asarray(T_base_tcp, dtype=float) @ geometry.invert(geometry.pose_to_matrix(tcp_offset))
    return nearest(arm, inverse(arm, T_base_flange), qnear)
