"""UR e-Series kinematics: the emulator's answers to getInverseKinematics and reach checks."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.core import geometry
from fakes import ur_kinematics as kin

ARMS = [kin.UR10E, kin.UR5E]
joint = st.floats(min_value=-np.pi, max_value=np.pi - 1e-6, allow_nan=False)


@pytest.mark.parametrize("arm", ARMS, ids=lambda a: a.name)
def test_zero_configuration_is_the_stretched_arm_of_the_dh_table(arm):
    # at q = 0 the upper and lower arm lie along -x, the wrist offsets along -y and -z
    T = kin.forward(arm, [0.0] * 6)
    d1, _, _, d4, d5, d6 = arm.d
    assert T[:3, 3] == pytest.approx([arm.a[1] + arm.a[2], -(d4 + d6), d1 - d5], abs=1e-9)
    assert T[:3, 2] == pytest.approx([0.0, -1.0, 0.0], abs=1e-9)  # the flange faces -y


@pytest.mark.parametrize("arm", ARMS, ids=lambda a: a.name)
@settings(max_examples=150, deadline=None)
@given(q=st.lists(joint, min_size=6, max_size=6))
def test_inverse_finds_the_configuration_forward_kinematics_came_from(arm, q):
    T = kin.forward(arm, q)
    sols = kin.inverse(arm, T)
    assert sols, "a pose reached by forward kinematics must have a solution"
    for s in sols:
        assert np.allclose(kin.forward(arm, s), T, atol=1e-6)
    q = np.asarray(q)
    # generic configurations (away from the wrist singularity) come back exactly, mod 2 pi
    if abs(np.sin(q[4])) > 1e-3:
        best = kin.nearest(arm, sols, q)
        assert best is not None and np.allclose(best, q, atol=1e-5), (best, q)


def test_nearest_picks_the_branch_closest_to_qnear_and_shifts_by_whole_turns():
    arm = kin.UR10E
    q = np.array([-0.3, -1.2, 1.4, -1.7, -1.57, 0.2])
    sols = kin.inverse(arm, kin.forward(arm, q))
    assert len(sols) == 8
    assert np.allclose(kin.nearest(arm, sols, q), q, atol=1e-6)
    shifted = q + np.array([2 * np.pi, 0, 0, 0, 0, -2 * np.pi])
    got = kin.nearest(arm, sols, shifted)
    assert np.allclose(got, shifted, atol=1e-6)  # same pose, joints 1 and 6 one turn round
    far_branch = max(sols, key=lambda s: float(np.sum((s - q) ** 2)))
    assert np.allclose(kin.nearest(arm, sols, far_branch), far_branch, atol=1e-6)


@pytest.mark.parametrize("arm", ARMS, ids=lambda a: a.name)
def test_poses_beyond_reach_or_inside_the_shoulder_cylinder_have_no_solution(arm):
    far = geometry.pose_to_matrix([arm.reach + 0.2, 0.0, arm.d[0], 0.0, np.pi, 0.0])
    assert kin.inverse(arm, far) == []
    on_axis = geometry.pose_to_matrix([0.0, 0.0, 0.5, 0.0, 0.0, 0.0])  # wrist centre on the base axis
    assert kin.inverse(arm, on_axis) == []


def test_tcp_offset_is_composed_in_the_flange_frame():
    arm = kin.UR10E
    q = [0.1, -1.3, 1.6, -1.9, -1.57, 0.4]
    tcp = [0.0, 0.0, 0.12, 0.0, 0.0, 0.0]
    T_flange = kin.forward(arm, q)
    T_tcp = kin.forward_tcp(arm, q, tcp)
    assert T_tcp[:3, 3] == pytest.approx(T_flange[:3, 3] + 0.12 * T_flange[:3, 2], abs=1e-12)
    q_back = kin.inverse_tcp(arm, T_tcp, q, tcp)
    assert np.allclose(q_back, q, atol=1e-6)
