"""Collision-aware planning (kPAM-SC, thesis ch. 4): the planner's FCL world, OMPL paths around the
fixtures, and the held object's mesh."""

import mujoco
import numpy as np
import pytest
import trimesh

from common.errors import ErrorCode, KpamError
from common.geometry import make_X
from common.messages import CollisionScene, PathKind, PlanRequest, TriangleMesh
from common.objects.mug import mug_trimesh, sample_mug_params
from common.robot.gripper import RIM_DEPTH
from common.robot.model import Q_HOME
from common.scenes import tabletop_fixtures
from services.planner.collision import HELD, MESH_PADDING, PADDING, CollisionWorld
from services.planner.core import PlannerCore
from services.planner import motion
from services.planner.motion import densify, first_collision, free_path

R_DOWN = np.diag([1.0, -1.0, -1.0])  # G's approach (+z) straight down, its opening axis along -y_W
SHELF_TOP = 0.10  # [m] tabletop_fixtures' shelf board, upper surface
SHELF_XY = (0.45, -0.42)  # [m]


def held_mug_G() -> tuple[TriangleMesh, float]:
    """A procedural mug held by its rim, hanging below the pads (its rim RIM_DEPTH above them); its height [m]."""
    params = sample_mug_params(np.random.default_rng(3))
    mesh = mug_trimesh(params)
    X_GO = make_X(np.diag([1.0, -1.0, -1.0]), [params.outer_radius(params.height), 0.0, params.height - RIM_DEPTH])
    mesh.apply_transform(X_GO)
    return TriangleMesh(mesh.vertices, mesh.faces), params.height


@pytest.fixture(scope="module")
def planner():
    return PlannerCore()


@pytest.fixture(scope="module")
def world():
    return CollisionWorld(CollisionScene(tabletop_fixtures()))


def test_home_is_free_and_kinematics_match_the_planners(world, planner):
    assert world.contact(Q_HOME) is None
    rng = np.random.default_rng(0)
    for q in rng.uniform(-1.0, 1.0, (5, 7)):
        np.testing.assert_allclose(world.X_WG(q), planner.ik.fk(q), atol=1e-6)


def test_a_straight_line_through_the_racks_post_collides_and_a_free_path_goes_around(planner, world):
    q_a = planner.ik.solve(make_X(R_DOWN, [0.5, 0.22, 0.10]), Q_HOME).q
    X_b = make_X(R_DOWN, [0.5, 0.58, 0.10])  # the post stands at (0.5, 0.38) between them, 24 cm tall
    joint = PlanRequest(q_a, X_b, PathKind.JOINT, seed=1, collision=CollisionScene(tabletop_fixtures()))
    with pytest.raises(KpamError) as exc:
        planner.plan(joint)
    assert exc.value.code is ErrorCode.UNREACHABLE and "rack_post" in exc.value.message
    free = planner.plan(PlanRequest(q_a, X_b, PathKind.FREE, seed=1, collision=CollisionScene(tabletop_fixtures())))
    path = free.path
    np.testing.assert_allclose(path[0], q_a)
    np.testing.assert_allclose(world.X_WG(path[-1])[:3, 3], X_b[:3, 3], atol=1e-3)
    assert np.abs(np.diff(path, axis=0)).max() <= 0.0101  # dense: the controller follows what was checked
    assert first_collision(world, path) is None
    again = planner.plan(PlanRequest(q_a, X_b, PathKind.FREE, seed=1, collision=CollisionScene(tabletop_fixtures())))
    np.testing.assert_array_equal(again.path, path)  # deterministic in its seed


def test_the_planner_refuses_to_put_a_held_mug_into_the_shelf_board(planner):
    mesh, height = held_mug_G()
    scene = CollisionScene(tabletop_fixtures(), held_G=mesh, gripper_width=0.02)
    q_up = planner.ik.solve(make_X(R_DOWN, [SHELF_XY[0], SHELF_XY[1] + 0.15, 0.35]), Q_HOME).q
    tcp_z_resting = SHELF_TOP + height - RIM_DEPTH  # [m] the mug's bottom on the board
    into = make_X(R_DOWN, [*SHELF_XY, tcp_z_resting - 0.03])
    with pytest.raises(KpamError) as exc:
        planner.plan(PlanRequest(q_up, into, PathKind.FREE, seed=0, collision=scene))
    assert exc.value.code is ErrorCode.UNREACHABLE and f"{HELD} <-> shelf_board" in exc.value.message
    above = make_X(R_DOWN, [*SHELF_XY, tcp_z_resting + 0.03])
    reply = planner.plan(PlanRequest(q_up, above, PathKind.FREE, seed=0, collision=scene))
    assert first_collision(CollisionWorld(scene), reply.path) is None
    # without the mesh, the same goal is free for the gripper alone: the refusal is the held object's
    planner.plan(PlanRequest(q_up, into, PathKind.FREE, seed=0, collision=CollisionScene(tabletop_fixtures())))


def test_an_obstacle_mesh_in_the_world_blocks_the_gripper(planner):
    box = trimesh.creation.box([0.1, 0.1, 0.1], make_X(p=[0.5, 0.0, 0.05]))
    scene = CollisionScene(tabletop_fixtures(), obstacles_W=[TriangleMesh(box.vertices, box.faces)])
    world = CollisionWorld(scene)
    q = planner.ik.solve(make_X(R_DOWN, [0.5, 0.0, 0.08]), Q_HOME).q
    assert str(world.contact(q)).endswith("obstacle 0")
    assert CollisionWorld(CollisionScene(tabletop_fixtures())).contact(q) is None
    assert first_collision(world, densify(np.stack([Q_HOME, q]))) is not None


SPHERE_TOP = 0.29  # [m] of sphere_world's sphere


@pytest.fixture(scope="module")
def sphere_world():
    """The tabletop with a perceived mesh, a 4 cm sphere in the air, and the fingers closed (over its top)."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.04)
    sphere.apply_translation([0.5, 0.0, SPHERE_TOP - 0.04])
    return CollisionWorld(CollisionScene(tabletop_fixtures(), [TriangleMesh(sphere.vertices, sphere.faces)],
                                         gripper_width=0.0))


def q_above_sphere(planner, world: CollisionWorld, gap: float) -> np.ndarray:
    """The arm with the hand pointing down, its lowest box ``gap`` [m] above the sphere's top."""
    q = planner.ik.solve(make_X(R_DOWN, [0.5, 0.0, 0.5]), Q_HOME).q
    world.X_WG(q)  # poses world.data at q
    m, d = world.model, world.data
    boxes = [g for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
             and m.body_rootid[m.geom_bodyid[g]] == m.body("iiwa_link_0").id]
    lowest = min(d.geom_xpos[g][2] - np.abs(d.geom_xmat[g].reshape(3, 3))[2] @ m.geom_size[g] for g in boxes)
    return planner.ik.solve(make_X(R_DOWN, [0.5, 0.0, 0.5 - lowest + SPHERE_TOP + gap]), q).q


def test_a_perceived_mesh_is_kept_padding_plus_its_growth_away(planner, sphere_world):
    """The robot's primitives are padded by PADDING and a mesh is grown by MESH_PADDING: the hand collides with
    a sphere's mesh below the sum of the two, and is free above it; unpadded, only on touching it."""
    margin = PADDING + MESH_PADDING
    assert str(sphere_world.contact(q_above_sphere(planner, sphere_world, margin - 0.002))).endswith("obstacle 0")
    assert sphere_world.contact(q_above_sphere(planner, sphere_world, margin + 0.002)) is None
    assert sphere_world.unpadded().contact(q_above_sphere(planner, sphere_world, 0.002)) is None
    assert sphere_world.unpadded().contact(q_above_sphere(planner, sphere_world, -0.002)) is not None


def test_a_free_path_leaves_a_start_within_the_padding_and_refuses_one_in_contact(planner, sphere_world):
    q_goal = planner.ik.solve(make_X(R_DOWN, [0.45, 0.15, 0.45]), Q_HOME).q
    q_near = q_above_sphere(planner, sphere_world, 0.004)
    assert sphere_world.contact(q_near) is not None
    path = free_path(sphere_world, q_near, q_goal, seed=0)
    np.testing.assert_allclose(path[[0, -1]], [q_near, q_goal])
    assert np.abs(np.diff(path, axis=0)).max() <= 0.0101
    out = next(k for k, q in enumerate(path) if sphere_world.contact(q) is None)
    assert first_collision(sphere_world.unpadded(), path[:out + 1]) is None  # the way out touches nothing
    assert first_collision(sphere_world, path[out:]) is None  # and from there the padding holds
    with pytest.raises(KpamError) as exc:
        free_path(sphere_world, q_above_sphere(planner, sphere_world, -0.003), q_goal, seed=0)
    assert exc.value.code is ErrorCode.UNREACHABLE and "the start configuration collides" in exc.value.message


def test_collision_messages_are_validated_and_round_trip():
    mesh, _ = held_mug_G()
    scene = CollisionScene(tabletop_fixtures(), [mesh], mesh, 0.03)
    back = PlanRequest.decode(PlanRequest(Q_HOME, np.eye(4), PathKind.FREE, collision=scene).encode())
    np.testing.assert_array_equal(back.collision.held_G.faces, mesh.faces)
    np.testing.assert_array_equal(back.collision.obstacles_W[0].vertices, mesh.vertices)
    bad = mesh.vertices.copy()
    bad[5, 1] = np.nan
    with pytest.raises(KpamError) as exc:
        TriangleMesh(bad, mesh.faces)
    assert exc.value.code is ErrorCode.NOT_FINITE
    with pytest.raises(KpamError) as exc:
        TriangleMesh(np.zeros((30_000, 3)), mesh.faces)
    assert exc.value.code is ErrorCode.OVERSIZE
    with pytest.raises(KpamError) as exc:
        TriangleMesh(mesh.vertices, mesh.faces + len(mesh.vertices))
    assert exc.value.code is ErrorCode.INVALID_FIELD and "outside" in exc.value.message
    with pytest.raises(KpamError) as exc:
        PlanRequest(Q_HOME, np.eye(4), PathKind.FREE)
    assert exc.value.code is ErrorCode.INVALID_FIELD and "CollisionScene" in exc.value.message


def test_a_free_paths_ik_goals_start_from_its_seeds_then_from_distinct_random_configurations():
    from common.robot.model import Q_MAX, Q_MIN
    from services.planner.core import GOAL_TRIES, goal_starts

    q_seed = Q_HOME + 0.1
    scene = CollisionScene(tabletop_fixtures())
    starts = goal_starts(PlanRequest(Q_HOME, np.eye(4), PathKind.FREE, seed=3, collision=scene, q_seed_goal=q_seed))
    assert len(starts) == GOAL_TRIES and np.array_equal(starts[0], q_seed) and np.array_equal(starts[1], Q_HOME)
    rest = np.stack(starts[2:])
    assert np.all(rest >= Q_MIN) and np.all(rest <= Q_MAX) and len(np.unique(rest.round(6), axis=0)) == GOAL_TRIES - 2
    again = goal_starts(PlanRequest(Q_HOME, np.eye(4), PathKind.FREE, seed=3, collision=scene, q_seed_goal=q_seed))
    assert all(np.array_equal(a, b) for a, b in zip(starts, again))  # deterministic in the request's seed


def test_a_free_path_that_grazes_the_padding_is_planned_again_with_the_next_seed(planner, world, monkeypatch):
    q_a = planner.ik.solve(make_X(R_DOWN, [0.5, 0.22, 0.10]), Q_HOME).q
    q_b = planner.ik.solve(make_X(R_DOWN, [0.5, 0.58, 0.10]), q_a).q  # the rack's post between them
    through_post, around = densify(np.stack([q_a, q_b])), free_path(world, q_a, q_b, seed=1)
    assert first_collision(world, through_post) is not None
    seeds = []

    def scripted(world_, q_start, q_goal, seed):
        seeds.append(seed)
        return through_post if len(seeds) == 1 else around

    monkeypatch.setattr(motion, "_rrt_connect", scripted)
    np.testing.assert_array_equal(free_path(world, q_a, q_b, seed=7), around)
    assert seeds == [7, 8]
    monkeypatch.setattr(motion, "_rrt_connect", lambda *args: through_post)
    with pytest.raises(KpamError) as exc:
        free_path(world, q_a, q_b, seed=7)
    assert f"of {motion.PLAN_ATTEMPTS} seeds" in exc.value.message and "rack_post" in exc.value.message
