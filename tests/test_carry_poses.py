"""The carry height of a pick-and-place (services.pick_place._carry_poses) against a scripted planner:
the first of CARRY_RAISES whose two carry lines are straight, else the first whose poses have IK."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from common.errors import ErrorCode, KpamError
from common.geometry import make_X
from common.messages import PathKind
from services.pick_place import CARRY_RAISES, _carry_poses

X_LIFTED = make_X(p=[0.5, 0.2, 0.25])
X_APPROACH = make_X(p=[0.4, -0.3, 0.30])  # the higher of the two: the carry is measured from it
Z = [X_APPROACH[2, 3] + r for r in CARRY_RAISES]  # [m] the carry heights, in the order tried


class ScriptedPlanner:
    """IK reaches every pose at or below ``ik_z`` [m]; straight lines reach those at or below ``line_z``
    (the pose above the approach, x < 0.45 m, only; the line up always); ``code`` replaces
    UNREACHABLE to script another error."""

    def __init__(self, ik_z: float, line_z: float, code: ErrorCode = ErrorCode.UNREACHABLE):
        self.ik_z, self.line_z, self.code, self.lines = ik_z, line_z, code, []

    def ik(self, X_WG, q_seed=None, seed=0):
        if X_WG[2, 3] > self.ik_z + 1e-9:
            raise KpamError(self.code, "scripted: no IK")
        return SimpleNamespace(q=np.zeros(7))

    def plan(self, q_start, X_WG, kind=PathKind.JOINT, seed=0):
        assert kind is PathKind.CARTESIAN
        self.lines.append(X_WG[:3, 3].copy())
        if X_WG[0, 3] < 0.45 and X_WG[2, 3] > self.line_z + 1e-9:
            raise KpamError(self.code, "scripted: the line breaks")
        return SimpleNamespace(path=np.zeros((2, 7)))


def _carry(planner: ScriptedPlanner) -> tuple[np.ndarray, np.ndarray]:
    return _carry_poses(SimpleNamespace(stack=planner, X_WG_lifted=X_LIFTED, q=np.zeros(7), seed=3), X_APPROACH)


def test_the_first_raise_with_straight_lines_is_taken():
    up, over = _carry(ScriptedPlanner(ik_z=1.0, line_z=1.0))
    np.testing.assert_allclose(up[:3, 3], [*X_LIFTED[:2, 3], Z[0]])  # straight up from the lift
    np.testing.assert_allclose(over[:3, 3], [*X_APPROACH[:2, 3], Z[0]])  # straight above the approach
    np.testing.assert_allclose(up[:3, :3], X_LIFTED[:3, :3])


def test_a_lower_carry_with_straight_lines_beats_a_higher_one_with_ik_only():
    planner = ScriptedPlanner(ik_z=1.0, line_z=Z[1])
    up, over = _carry(planner)
    assert up[2, 3] == over[2, 3] == pytest.approx(Z[1])
    assert any(p[2] == pytest.approx(Z[0]) for p in planner.lines)  # the first raise was tried


def test_without_straight_lines_the_first_raise_with_ik_is_taken():
    up, over = _carry(ScriptedPlanner(ik_z=Z[1], line_z=0.0))
    assert up[2, 3] == over[2, 3] == pytest.approx(Z[1])


def test_with_no_raise_reachable_the_lowest_is_returned_for_the_moves_to_fail_on():
    up, over = _carry(ScriptedPlanner(ik_z=0.0, line_z=0.0))
    assert up[2, 3] == over[2, 3] == pytest.approx(Z[-1])


def test_another_planner_error_is_not_taken_for_out_of_reach():
    with pytest.raises(KpamError) as err:
        _carry(ScriptedPlanner(ik_z=0.0, line_z=0.0, code=ErrorCode.INVALID_FIELD))
    assert err.value.code is ErrorCode.INVALID_FIELD
