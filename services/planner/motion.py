"""Collision-free joint-space paths: OMPL's RRTConnect between two configurations, shortcut and smoothed,
returned dense; and the dense check of any path along the curve the controller will execute
(``common.robot.joint_path``)."""

from __future__ import annotations

import numpy as np
from ompl import base as ob, geometric as og, util as ou

from common.errors import ErrorCode, KpamError
from common.robot.joint_path import joint_curve
from common.robot.model import Q_MAX, Q_MIN
from services.planner.collision import CollisionWorld

PLAN_TIME = 5.0  # [s] RRTConnect's budget for one query
PLAN_ATTEMPTS = 3  # seeds a FREE query tries (seed, seed + 1, ...) while the path found grazes the padding
RESOLUTION = 0.01  # [rad] the largest joint-space step between configurations checked along a path
N_ARM = len(Q_MAX)
ESCAPE_STEPS = (0.03, 0.06, 0.12)  # [rad] the joint-space lengths of the way out of a start within the padding
ESCAPE_TRIES = 32  # random directions per length

ou.setLogLevel(ou.LOG_WARN)


def first_collision(world: CollisionWorld, path: np.ndarray) -> str | None:
    """Where the curve through ``path`` first collides, and the contact pair; None where it is free (checked
    every RESOLUTION [rad] of arc length, and at its end)."""
    curve = joint_curve(path)
    s = np.append(np.arange(0.0, curve.length, RESOLUTION), curve.length)
    for si, q in zip(s, curve.at(s)):
        contact = world.contact(q)
        if contact is not None:
            return f"{'at its start' if si == 0.0 else f'at {si / max(curve.length, 1e-12):.0%} of the way'}: {contact}"
    return None


def check_path(world: CollisionWorld, path: np.ndarray, what: str = "the path") -> None:
    """UNREACHABLE naming where and what ``path`` first hits, if it does."""
    found = first_collision(world, path)
    if found is not None:
        raise KpamError(ErrorCode.UNREACHABLE, f"{what} collides {found}")


def densify(path: np.ndarray) -> np.ndarray:
    """The polyline through ``path`` with waypoints at most RESOLUTION [rad] apart."""
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / RESOLUTION)))
        out.append(a + np.linspace(0.0, 1.0, n + 1)[1:, None] * (b - a))
    return np.vstack(out)


def free_path(world: CollisionWorld, q_start: np.ndarray, q_goal: np.ndarray, seed: int) -> np.ndarray:
    """A dense collision-free path from q_start to q_goal [rad], deterministic in ``seed``; UNREACHABLE naming
    the contact pair where an end collides, or saying that none was found in PLAN_TIME. A start within the
    padding (free in ``world.unpadded()``) leaves it first (``escape``)."""
    contact = world.contact(q_goal)
    if contact is not None:
        raise KpamError(ErrorCode.UNREACHABLE, f"the goal configuration collides: {contact}")
    contact = world.contact(q_start)
    if contact is not None:
        out = escape(world, q_start, seed)
        if out is None:
            raise KpamError(ErrorCode.UNREACHABLE, f"the start configuration collides: {contact}"
                                                   + (" (within the padding, and no way out of it)"
                                                      if world.unpadded().contact(q_start) is None else ""))
        return np.vstack([out[:-1], free_path(world, out[-1], q_goal, seed)])
    straight = densify(np.stack([q_start, q_goal]))
    blocked = first_collision(world, straight)
    if blocked is None:
        return straight
    found = None
    for attempt in range(PLAN_ATTEMPTS):
        found = _rrt_connect(world, q_start, q_goal, seed + attempt)
        if found is None:
            break  # no path within PLAN_TIME: another seed would spend as long
        if first_collision(world, found) is None:
            return found
    if found is None:
        raise KpamError(ErrorCode.UNREACHABLE, f"no collision-free joint path found in {PLAN_TIME:.0f} s "
                                               f"(the straight one collides {blocked})")
    check_path(world, found, f"the planned path (of {PLAN_ATTEMPTS} seeds, the last)")
    return found


def _rrt_connect(world: CollisionWorld, q_start: np.ndarray, q_goal: np.ndarray, seed: int) -> np.ndarray | None:
    """OMPL's RRTConnect from q_start to q_goal, shortcut and B-spline smoothed, dense: the smoothed path where
    it is free, else the shortcut one (whose corners the smoothing cut where OMPL's coarser check passed), which
    the curve through it can still graze; None where no path was found in PLAN_TIME."""
    # OMPL draws from a global seed generator: reset it, then build every sampler anew (determinism per query)
    ou.setLogLevel(ou.LOG_NONE)  # it logs an error when the generator has been used before, as it always has here
    ou.RNG.setSeed(int(seed) % (2**31 - 1) + 1)
    ou.setLogLevel(ou.LOG_WARN)
    space = ob.RealVectorStateSpace(N_ARM)
    bounds = ob.RealVectorBounds(N_ARM)
    for i in range(N_ARM):
        bounds.setLow(i, float(Q_MIN[i]))
        bounds.setHigh(i, float(Q_MAX[i]))
    space.setBounds(bounds)
    setup = og.SimpleSetup(space)
    setup.setStateValidityChecker(lambda state: world.contact(np.array([state[i] for i in range(N_ARM)])) is None)
    info = setup.getSpaceInformation()
    info.setStateValidityCheckingResolution(RESOLUTION / space.getMaximumExtent())
    setup.setPlanner(og.RRTConnect(info))
    start, goal = space.allocState(), space.allocState()
    for i in range(N_ARM):
        start[i], goal[i] = float(q_start[i]), float(q_goal[i])
    setup.setStartAndGoalStates(start, goal)
    if not setup.solve(PLAN_TIME) or not setup.haveExactSolutionPath():
        return None
    setup.simplifySolution()
    solution = setup.getSolutionPath()
    simplified = _waypoints(solution)
    setup.getPathSimplifier().smoothBSpline(solution)
    smoothed = densify(_waypoints(solution))
    return smoothed if first_collision(world, smoothed) is None else densify(simplified)


def escape(world: CollisionWorld, q_start: np.ndarray, seed: int) -> np.ndarray | None:
    """A dense straight segment from q_start, which collides only within the padding, to a configuration
    clear of it: the first of ESCAPE_TRIES random directions at the shortest of ESCAPE_STEPS [rad] whose end
    is free and whose segment is free of the unpadded geometry (deterministic in ``seed``); None where the start
    collides unpadded too, or no direction leads out. A lift can end within the padding of a fixture over it."""
    exact = world.unpadded()
    if exact.contact(q_start) is not None:
        return None
    rng = np.random.default_rng(seed)
    for step in ESCAPE_STEPS:
        for u in rng.normal(size=(ESCAPE_TRIES, N_ARM)):
            q = np.clip(q_start + step * u / np.linalg.norm(u), Q_MIN, Q_MAX)
            segment = densify(np.stack([q_start, q]))
            if world.contact(q) is None and first_collision(exact, segment) is None:
                return segment
    return None


def _waypoints(solution) -> np.ndarray:
    return np.array([[state[i] for i in range(N_ARM)] for state in solution.getStates()])

