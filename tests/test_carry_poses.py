"""The carry height of a pick-and-place (services.episodes.pick_place._carry_poses) against a scripted IK: the
first of CARRY_RAISES whose two carry poses both have IK."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from common.errors import ErrorCode, KpamError
from common.geometry import make_X
from services.episodes.pick_place import CARRY_RAISES, _carry_poses
from services.episodes.toolkit import EpisodeFailed

X_LIFTED = make_X(p=[0.5, 0.2, 0.25])
X_APPROACH = make_X(p=[0.4, -0.3, 0.30])  # the higher of the two: the carry is measured from it
Z = [X_APPROACH[2, 3] + r for r in CARRY_RAISES]  # [m] the carry heights, in the order tried
Q_START = np.full(7, 0.1)  # [rad] the commanded configuration


class ScriptedIk:
    """IK that reaches the limited poses (``limit``: "up" is the pose over the lift, x > 0.45 m, "over"
    the one over the approach) only at or below ``ceiling_z`` [m], else UNREACHABLE (``code`` scripts
    another error). Its solution encodes the pose's height, and every call is recorded."""

    def __init__(self, ceiling_z: float, limit: tuple[str, ...] = ("up", "over"), code: ErrorCode = ErrorCode.UNREACHABLE):
        self.ceiling_z, self.limit, self.code, self.calls = ceiling_z, limit, code, []

    def ik(self, X_WG, q_seed=None, seed=0):
        which = "up" if X_WG[0, 3] > 0.45 else "over"
        self.calls.append((which, X_WG[2, 3], np.array(q_seed)))
        if which in self.limit and X_WG[2, 3] > self.ceiling_z + 1e-9:
            raise KpamError(self.code, "scripted")
        return SimpleNamespace(q=np.full(7, X_WG[2, 3]))


def _carry(ik: ScriptedIk) -> tuple[np.ndarray, np.ndarray]:
    return _carry_poses(SimpleNamespace(stack=ik, X_WG_lifted=X_LIFTED, q=Q_START, seed=3), X_APPROACH)


def test_the_first_raise_with_ik_for_both_poses_is_taken_the_second_seeded_by_the_first():
    ik = ScriptedIk(ceiling_z=1.0)
    up, over = _carry(ik)
    np.testing.assert_allclose(up[:3, 3], [*X_LIFTED[:2, 3], Z[0]])  # straight up from the lift
    np.testing.assert_allclose(over[:3, 3], [*X_APPROACH[:2, 3], Z[0]])  # straight above the approach
    np.testing.assert_allclose(up[:3, :3], X_LIFTED[:3, :3])
    np.testing.assert_allclose(over[:3, :3], X_APPROACH[:3, :3])
    (first, _, seed_up), (second, _, seed_over) = ik.calls
    assert (first, second) == ("up", "over")
    np.testing.assert_array_equal(seed_up, Q_START)
    np.testing.assert_array_equal(seed_over, np.full(7, Z[0]))  # the up pose's solution


@pytest.mark.parametrize("limit", [("up", "over"), ("up",), ("over",)], ids=["both", "up", "over"])
def test_a_carry_pose_out_of_reach_brings_the_carry_down_to_the_next_raise(limit):
    ik = ScriptedIk(ceiling_z=Z[1], limit=limit)
    up, over = _carry(ik)
    assert up[2, 3] == over[2, 3] == pytest.approx(Z[1])
    assert any(z == pytest.approx(Z[0]) for _, z, _ in ik.calls)  # the first raise was tried


def test_no_raise_with_ik_is_a_planning_failure_that_names_the_heights():
    ik = ScriptedIk(ceiling_z=0.0)
    with pytest.raises(EpisodeFailed) as exc:
        _carry(ik)
    assert exc.value.category == "planning" and "0.20" in exc.value.reason and "scripted" in exc.value.reason
    assert sorted({round(z, 6) for _, z, _ in ik.calls}) == sorted(round(z, 6) for z in Z)  # every raise tried


def test_another_ik_error_is_a_planning_failure_that_says_so():
    with pytest.raises(EpisodeFailed) as exc:
        _carry(ScriptedIk(ceiling_z=0.0, code=ErrorCode.INVALID_FIELD))
    assert exc.value.category == "planning" and "invalid_field" in exc.value.reason
