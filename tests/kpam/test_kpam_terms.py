"""Each kPAM term against hand-computed values, and every analytic Jacobian against finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common.geometry import make_X, rot_axis_angle
from services.planner.kpam.pose import Parametrisation, exp_so3, left_jacobian, log_so3, right_jacobian_inv
from services.planner.kpam.terms import AxisAlignment, HalfSpace, KeypointL2, OrientedTarget, PointTarget, PointToPlane

IDENTITY = Parametrisation(np.eye(4), np.zeros(3))
P_W = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 2.0], [0.0, 0.0, 0.3], [0.0, 0.0, -0.2]])
Z = np.array([0.0, 0.0, 1.0])


def at(x, p_W=P_W, pose=IDENTITY):
    return pose.evaluate(np.asarray(x, dtype=float), p_W)


def test_point_target_value():
    term = PointTarget("p", 0, np.array([1.0, 1.0, 0.5]), 1e-3)
    ev = at([0, 1, 0, 0, 0, 0])  # translate by +y: p0 -> (1, 1, 0)
    res, jac = term.equality(ev)
    d_rotation = [[0, 0, 0], [0, 0, 1], [0, -1, 0]]  # -[p0]x: turning about z moves p0 along +y
    assert np.allclose(res, [0, 0, -0.5]) and np.allclose(jac, np.hstack([np.eye(3), d_rotation]))
    assert term.residuals(ev) == {"p": pytest.approx(0.5)} and term.satisfied(ev) is False
    assert term.satisfied(at([0, 1, 0.5, 0, 0, 0])) is True


def test_axis_alignment_value():
    term = AxisAlignment("a", 2, 1, Z, weight=3.0, tolerance=0.01)  # axis from p2 to p1: +z
    assert term.cost(at(np.zeros(6)))[0] == pytest.approx(0.0) and term.satisfied(at(np.zeros(6)))
    ev = at([0, 0, 0, np.pi / 2, 0, 0])  # about x by 90 deg: +z -> -y
    assert term.cost(ev)[0] == pytest.approx(3.0 * (1 - 0) ** 2)
    assert term.residuals(ev)["a"] == pytest.approx(np.pi / 2)
    assert np.linalg.norm(term.equality(ev)[0]) == pytest.approx(1.0) and term.satisfied(ev) is False
    flipped = at([0, 0, 0, np.pi, 0, 0])  # upside down: no component across the axis, but 180 deg off
    assert term.cost(flipped)[0] == pytest.approx(3.0 * 4.0) and term.satisfied(flipped) is False
    assert AxisAlignment("a", 2, 1, Z, 1.0, None).equality(ev)[0].shape == (0,)


def test_keypoint_l2_value():
    term = KeypointL2("l2", np.array([0, 1]), np.array([[1.0, 0.0, 1.0], [0.0, 0.0, 2.0]]), weight=2.0)
    ev = at([0, 0, 0.5, 0, 0, 0])
    assert term.cost(ev)[0] == pytest.approx(2.0 * (0.5**2 + 0.5**2))
    assert term.residuals(ev) == {"l2": pytest.approx(0.5)}


def test_half_space_value():
    term = HalfSpace("h", np.array([2, 3]), Z, 0.1, 1e-6)  # z <= 0.1 for z = 0.3 and -0.2
    ev = at(np.zeros(6))
    g, jac = term.inequality(ev)
    assert np.allclose(g, [-0.2, 0.3]) and np.allclose(jac[:, :3], [-Z, -Z])
    assert term.residuals(ev) == {"h": pytest.approx(0.2)} and term.satisfied(ev) is False
    assert term.residuals(at([0, 0, -0.2, 0, 0, 0])) == {"h": 0.0}


def test_point_to_plane_value():
    term = PointToPlane("pl", np.array([2, 3]), Z, 0.1, weight=2.0)
    ev = at(np.zeros(6))
    assert term.cost(ev)[0] == pytest.approx(2.0 * (0.2**2 + 0.3**2))
    assert term.residuals(ev) == {"pl": pytest.approx(0.3)} and term.satisfied(ev) is None


def test_oriented_target_value():
    X_WT = make_X(rot_axis_angle(Z, 0.3), [1.0, 0.0, 0.1])
    term = OrientedTarget("o", 0, np.eye(3), X_WT, 1e-4, 1e-3)
    res = term.residuals(at(np.zeros(6)))
    assert res == {"o": pytest.approx(0.1), "o.rotation": pytest.approx(0.3)}
    assert term.satisfied(at([0, 0, 0.1, 0, 0, 0])) is False
    exact = term.anchors(P_W).T_action  # T X_WK = X_WT with X_WK = (I, p0)
    assert np.allclose(exact @ make_X(p=P_W[0]), X_WT)


def test_so3_jacobians_match_finite_differences():
    rng = np.random.default_rng(0)
    for w in [rng.normal(size=3), np.array([1e-8, 0, 0]), rng.normal(size=3) * 2.5]:
        d = 1e-6
        for i in range(3):
            e = np.eye(3)[i] * d
            dR = exp_so3(w + e) @ exp_so3(w).T  # = Exp(Jl e)
            assert np.allclose(log_so3(dR) / d, left_jacobian(w)[:, i], atol=1e-6)
            assert np.allclose((log_so3(exp_so3(w) @ exp_so3(e)) - w) / d, right_jacobian_inv(w)[:, i], atol=1e-5)


def test_transform_agrees_with_evaluated_points():
    rng = np.random.default_rng(1)
    pose = Parametrisation(make_X(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3)), rng.normal(size=3))
    x = rng.normal(size=6)
    T = pose.transform(x)
    assert np.allclose(pose.evaluate(x, P_W).q_W, P_W @ T[:3, :3].T + T[:3, 3])
    assert np.allclose(pose.evaluate(x, P_W).R_action, T[:3, :3])


def _random_terms(rng):
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    X_WT = make_X(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3))
    return [PointTarget("p", 0, rng.normal(size=3), 1e-4), AxisAlignment("a", 1, 2, n, 1.7, 0.01),
            KeypointL2("l2", np.array([0, 3]), rng.normal(size=(2, 3)), 0.8), HalfSpace("h", np.arange(4), n, 0.2, 1e-6),
            PointToPlane("pl", np.array([1, 2]), n, -0.1, 2.0),
            OrientedTarget("o", 3, Rotation.random(random_state=rng).as_matrix(), X_WT, 1e-4, 1e-3)]


@pytest.mark.parametrize("part", ["cost", "equality", "inequality"])
def test_jacobians_match_finite_differences(part):
    rng = np.random.default_rng(2)
    p_W = rng.normal(size=(4, 3)) * 0.1
    pose = Parametrisation(make_X(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3) * 0.1), rng.normal(size=3) * 0.1)
    for term in _random_terms(rng):
        for _ in range(3):
            x = rng.normal(size=6) * 0.5
            value, jac = getattr(term, part)(pose.evaluate(x, p_W))
            fd = np.zeros((np.size(value), 6))
            for i in range(6):
                e = np.eye(6)[i] * 1e-6
                hi, lo = getattr(term, part)(pose.evaluate(x + e, p_W))[0], getattr(term, part)(pose.evaluate(x - e, p_W))[0]
                fd[:, i] = (np.atleast_1d(hi) - np.atleast_1d(lo)) / 2e-6
            assert np.allclose(np.reshape(jac, fd.shape), fd, atol=1e-6, rtol=1e-5), (term.name, part)
