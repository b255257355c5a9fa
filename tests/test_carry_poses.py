"""The carry height of a pick-and-place (services.pick_place._carry_poses) against a scripted IK: the
first of CARRY_RAISES whose two carry poses both have IK."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from common.errors import ErrorCode, KpamError
from common.geometry import make_X
from services.pick_place import CARRY_RAISES, _carry_poses

X_LIFTED = make_X(p=[0.5, 0.2, 0.25])
X_APPROACH = make_X(p=[0.4, -0.3, 0.30])  # the higher of the two: the carry is measured from it
Z = [X_APPROACH[2, 3] + r for r in CARRY_RAISES]  # [m] the carry heights, in the order tried


class ScriptedIk:
    """IK that reaches every pose at or below ``ceiling_z`` [m] (with ``over_only``, only the pose above
    the approach, x < 0.45 m, is limited), else UNREACHABLE; ``code`` replaces UNREACHABLE to script
    another error."""

    def __init__(self, ceiling_z: float, over_only: bool = False, code: ErrorCode = ErrorCode.UNREACHABLE):
        self.ceiling_z, self.over_only, self.code, self.asked = ceiling_z, over_only, code, []

    def ik(self, X_WG, q_seed=None, seed=0):
        self.asked.append(X_WG[:3, 3].copy())
        if X_WG[2, 3] > self.ceiling_z + 1e-9 and not (self.over_only and X_WG[0, 3] > 0.45):
            raise KpamError(self.code, "scripted")
        return SimpleNamespace(q=np.zeros(7))


def _carry(ik: ScriptedIk) -> tuple[np.ndarray, np.ndarray]:
    return _carry_poses(SimpleNamespace(stack=ik, X_WG_lifted=X_LIFTED, q=np.zeros(7), seed=3), X_APPROACH)


def test_the_first_raise_with_ik_for_both_poses_is_taken():
    up, over = _carry(ScriptedIk(ceiling_z=1.0))
    np.testing.assert_allclose(up[:3, 3], [*X_LIFTED[:2, 3], Z[0]])  # straight up from the lift
    np.testing.assert_allclose(over[:3, 3], [*X_APPROACH[:2, 3], Z[0]])  # straight above the approach
    np.testing.assert_allclose(up[:3, :3], X_LIFTED[:3, :3])
    np.testing.assert_allclose(over[:3, :3], X_APPROACH[:3, :3])


@pytest.mark.parametrize("over_only", [False, True], ids=["both out of reach", "the pose above the approach out of reach"])
def test_a_carry_out_of_reach_comes_down_to_the_next_raise(over_only):
    ik = ScriptedIk(ceiling_z=Z[1], over_only=over_only)
    up, over = _carry(ik)
    assert up[2, 3] == over[2, 3] == pytest.approx(Z[1])
    assert any(p[2] == pytest.approx(Z[0]) for p in ik.asked)  # the first raise was tried


def test_with_no_raise_reachable_the_lowest_is_returned_for_the_moves_to_fail_on():
    up, over = _carry(ScriptedIk(ceiling_z=0.0))
    assert up[2, 3] == over[2, 3] == pytest.approx(Z[-1])


def test_another_ik_error_is_not_taken_for_out_of_reach():
    with pytest.raises(KpamError) as err:
        _carry(ScriptedIk(ceiling_z=0.0, code=ErrorCode.INVALID_FIELD))
    assert err.value.code is ErrorCode.INVALID_FIELD
