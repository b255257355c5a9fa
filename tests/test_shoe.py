"""The procedural shoe category: ranges, keypoints against geometry, resting on a table, a heel grasp."""

import mujoco
import numpy as np
from scipy.spatial import ConvexHull
import pytest
import trimesh

from common.objects import shoe
from common.objects.fixtures import add_table
from common.objects.registry import get_category
from common.objects.shoe import COLLISION_GROUP, VISUAL_GROUP, add_shoe, sample_shoe_params, shoe_keypoints
from common.objects.textures import TextureKind, TextureSpec
from common.robot.model import MJCF_PATH, TCP_SITE
from common.scenes import single_object_scene
from services.planner.ik import IkSolver
from services.simulator.scene_builder import build_model
from tests.raw_grasp import grasp_lift_hold

SEEDS = range(60)
SOLID = TextureSpec(TextureKind.SOLID, (0.8, 0.3, 0.2))
COLLISION_ONLY = np.array([g == COLLISION_GROUP for g in range(6)], dtype=np.uint8)  # mj_ray geom groups


def _params(seed: int) -> shoe.ShoeParams:
    return sample_shoe_params(np.random.default_rng(seed))


def _compile(params, table: bool = False, pos=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0), spec=None):
    spec = mujoco.MjSpec() if spec is None else spec
    if table:
        add_table(spec.worldbody)
    add_shoe(spec, spec.worldbody, "shoe", params, SOLID, pos=np.array(pos), quat=np.array(quat))
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def _collision_geoms(model) -> list[int]:
    return [g for g in range(model.ngeom) if model.geom_group[g] == COLLISION_GROUP]


def _geom_corners(model, data, g) -> np.ndarray:
    """(8, 3) world corners of box geom g (of a mesh geom, its bounding box)."""
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    return data.geom_xpos[g] + (signs * model.geom_size[g]) @ data.geom_xmat[g].reshape(3, 3).T


@pytest.mark.parametrize("seed", SEEDS)
def test_sampled_params_lie_in_their_ranges(seed):
    p = _params(seed)
    ranges = {"length": shoe.LENGTH, "width": shoe.WIDTH, "toe_exponent": shoe.TOE_EXPONENT,
              "heel_exponent": shoe.HEEL_EXPONENT, "sole_thickness": shoe.SOLE_THICKNESS,
              "heel_drop": shoe.HEEL_DROP, "collar_height": shoe.COLLAR_HEIGHT, "toe_height": shoe.TOE_HEIGHT,
              "wall_thickness": shoe.WALL, "mass": shoe.MASS, "friction": shoe.FRICTION}
    for name, (lo, hi) in ranges.items():
        assert lo <= getattr(p, name) <= hi, name
    for name, ratio, of in (("heel_width", shoe.HEEL_WIDTH_RATIO, p.width), ("waist_width", shoe.WAIST_RATIO, p.width),
                            ("toe_length", shoe.TOE_LENGTH_RATIO, p.length),
                            ("opening_length", shoe.OPENING_RATIO, p.length),
                            ("throat_height", shoe.THROAT_RATIO, p.collar_height)):
        assert ratio[0] * of <= getattr(p, name) <= ratio[1] * of, name
    assert p.heel_width / 2 < p.throat_x < shoe.BALL_AT * p.length < p.toe_start_x


def test_sampling_is_deterministic_and_varied():
    assert _params(7) == _params(7)
    lengths = [_params(s).length for s in SEEDS]
    assert np.ptp(lengths) > 0.07
    collars = [_params(s).collar_height for s in SEEDS]
    assert min(collars) < 0.06 and max(collars) > 0.12  # low shoes and boots


@pytest.mark.parametrize("seed", SEEDS[:15])
def test_keypoints_match_the_compiled_geometry(seed):
    p = _params(seed)
    model, data = _compile(p)
    kp = shoe_keypoints(p)
    assert set(kp) == set(get_category("shoe").keypoint_names)
    for name, p_SK in kp.items():
        np.testing.assert_allclose(data.site(f"shoe_{name}").xpos, p_SK)
    corners = np.concatenate([_geom_corners(model, data, g) for g in _collision_geoms(model)])
    # toe in front, heel at the back, three of them on the sole plane (z = 0, the lowest point)
    assert kp["toe"][0] == pytest.approx(corners[:, 0].max())
    assert kp["heel_bottom"][0] == pytest.approx(corners[:, 0].min())
    assert corners[:, 2].min() == pytest.approx(0.0, abs=1e-12)
    for name in ("toe", "sole_center", "heel_bottom"):
        assert kp[name][2] == 0.0
    np.testing.assert_allclose(kp["sole_center"], 0.0)
    # the heel top is the top of the heel counter's back box (flat; the collar line slopes), mid-wall
    back = model.geom("shoe_heel_back").id
    assert kp["heel_top"][2] == pytest.approx(_geom_corners(model, data, back)[:, 2].max(), abs=1e-3)
    assert 0.0 < kp["heel_top"][0] - kp["heel_bottom"][0] < p.wall_thickness
    # the opening centre lies inside the collar: between heel counter and throat, above the insole,
    # and a vertical line through it meets no collision geom down to the insole
    c = kp["opening_center"]
    c_H = c + shoe.p_SH(p)
    assert p.wall_thickness < c_H[0] < p.throat_x and c[2] > p.insole_z(c_H[0])
    geomid = np.array([-1], dtype=np.int32)
    dist = mujoco.mj_ray(model, data, c + [0, 0, 0.01], np.array([0.0, 0.0, -1.0]), COLLISION_ONLY, 1, -1, geomid)
    assert model.geom(geomid[0]).name == "shoe_sole_heel" and dist == pytest.approx(0.01 + c[2] - p.insole_z(c_H[0]), abs=1e-6)
    assert kp["toe_top"][2] > p.insole_z(p.toe_start_x) and kp["toe_top"][0] > c[0]
    assert kp["toe"][0] - kp["heel_bottom"][0] == pytest.approx(p.length)


@pytest.mark.parametrize("seed", SEEDS[:10])
def test_visual_meshes_are_closed_outward_and_hidden_from_collisions(seed):
    p = _params(seed)
    for part, (vertices, faces) in shoe.shoe_visual_meshes(p).items():
        mesh = trimesh.Trimesh(vertices, faces, process=True)
        assert mesh.is_winding_consistent and mesh.volume > 0.0, part
    model, _ = _compile(p)
    for name in ("shoe_visual", "shoe_sole_visual"):
        g = model.geom(name)
        assert g.group[0] == VISUAL_GROUP and g.contype[0] == 0 and g.conaffinity[0] == 0
    assert len(_collision_geoms(model)) == len(shoe.sole_pieces(p)) + len(shoe.collision_boxes(p)) == 13


def test_scenes_with_a_shoe_compile_and_start_clear_of_the_fixtures():
    for seed in range(100):
        model, objects = build_model(single_object_scene("shoe", seed))
        (obj,) = objects
        assert obj.category == "shoe" and set(obj.keypoints_O) == set(get_category("shoe").keypoint_names)
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        shoe_body, table = model.body(obj.name).id, model.body("table").id
        for c in data.contact[:data.ncon]:
            bodies = {model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2]}
            assert shoe_body not in bodies or bodies == {shoe_body, table}, f"seed {seed}: the shoe starts in a fixture"


@pytest.mark.parametrize("seed", range(5))
def test_a_dropped_shoe_settles_upright_on_the_table_with_few_contacts(seed):
    p = _params(seed)
    model, data = _compile(p, table=True, pos=(0.6, 0.0, 0.02))
    for _ in range(int(1.5 / model.opt.timestep)):
        mujoco.mj_step(model, data)
    body = data.body("shoe")
    assert body.xpos[2] == pytest.approx(0.0, abs=2e-3)  # sole on the table top
    assert body.xmat.reshape(3, 3)[2, 2] > 0.999  # upright
    assert np.abs(data.qvel).max() < 1e-2
    assert data.ncon <= 16


# ---- raw-MuJoCo heel grasp, in the style of test_physics_grasp.py

CLEARANCE = 0.015  # [m] between each open pad and the heel counter
PAD_DEPTH = 0.018  # [m] TCP (pad centre) below the heel top: the 32 mm pads overlap the wall fully
GRASP_SEEDS = range(10)


def _heel_grasp(seed: int, ik: IkSolver) -> tuple[float, float, float]:
    """Grasp the heel counter from above, lift, hold. Returns the rise [m] of the grasped heel top, the shoe's tilt [rad] in
    the hand from grasp to the end of the lift (the toe sags), and the worst slip [m] of the toe in
    the hand during the hold."""
    rng = np.random.default_rng(seed)
    p = sample_shoe_params(rng)
    yaw = rng.uniform(-np.pi, np.pi)  # [rad] toe direction in the world
    toe_W = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    heel_top = shoe_keypoints(p)["heel_top"]
    pos = np.array([rng.uniform(0.5, 0.62), rng.uniform(-0.12, 0.12), 0.0]) - heel_top[0] * toe_W
    spec = mujoco.MjSpec.from_file(str(MJCF_PATH))
    model, data = _compile(p, table=True, pos=pos, quat=(np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)), spec=spec)
    # G: z down, opening axis y along the shoe (across the heel counter), pads centred on the wall.
    X_WG = np.eye(4)
    X_WG[:3, :3] = np.stack([np.cross(toe_W, [0.0, 0.0, -1.0]), toe_W, [0.0, 0.0, -1.0]], axis=1)
    X_WG[:3, 3] = data.site("shoe_heel_top").xpos - [0.0, 0.0, PAD_DEPTH]
    seen = {"slip": 0.0}

    def on_phase(phase: str) -> None:
        if phase == "grasped":
            seen["z0"], seen["R_GS0"] = data.site("shoe_heel_top").xpos[2], _shoe_in_gripper(data)[0]
        elif phase == "lifted":
            R_GS1, seen["p_GT1"] = _shoe_in_gripper(data)
            seen["tilt"] = np.arccos(np.clip((np.trace(seen["R_GS0"].T @ R_GS1) - 1.0) / 2.0, -1.0, 1.0))
        else:
            seen["slip"] = max(seen["slip"], np.linalg.norm(_shoe_in_gripper(data)[1] - seen["p_GT1"]))

    grasp_lift_hold(model, data, X_WG, p.wall_thickness / 2.0 + CLEARANCE, ik, seed, on_phase)
    return data.site("shoe_heel_top").xpos[2] - seen["z0"], seen["tilt"], seen["slip"]


def _shoe_in_gripper(data) -> tuple[np.ndarray, np.ndarray]:
    """R_GS, the shoe's orientation in the gripper frame G, and p_GT [m], its toe keypoint in G
    (the point farthest from the grasp)."""
    site = data.site(TCP_SITE)
    R_WG = site.xmat.reshape(3, 3)
    return R_WG.T @ data.body("shoe").xmat.reshape(3, 3), R_WG.T @ (data.site("shoe_toe").xpos - site.xpos)


@pytest.mark.slow
def test_shoes_grasped_by_the_heel_counter_rise_and_stay_in_hand():
    ik = IkSolver()
    results = {seed: _heel_grasp(seed, ik) for seed in GRASP_SEEDS}
    # Measured: 10 of 10; the heel top rises 9.7-9.8 cm, the toe sags 1-11 deg at lift-off, then slips <= 2.3 mm in 2 s
    # (object contacts at solref 0.02: sag 0.6 deg more, slip <= 5.2 mm).
    held = [s for s, (rise, tilt, slip) in results.items() if rise >= 0.09 and tilt < np.radians(20.0) and slip < 0.01]
    report = {s: f"rise {r * 100:.1f} cm, sag {np.degrees(t):.1f} deg, toe slip {d * 1000:.1f} mm"
              for s, (r, t, d) in results.items()}
    assert len(held) >= 9, f"held {len(held)} of {len(results)}: {report}"


@pytest.mark.parametrize("seed", SEEDS[:10])
def test_the_soles_collision_pieces_follow_its_outline(seed):
    """The sole collides as the cameras see it: the convex hulls of its pieces (as MuJoCo collides them) stay within
    2 mm of the outline (the boxes of before stood 6-15 mm out) and reach its heel, toe and widest points."""
    p = _params(seed)
    pieces = shoe.sole_pieces(p)
    outside, reach = 0.0, []
    for vertices in pieces.values():
        xy = vertices[:, :2]
        hull = ConvexHull(xy)
        for a, b in hull.simplices:
            q = xy[a] + np.linspace(0.0, 1.0, 21)[:, None] * (xy[b] - xy[a])
            outside = max(outside, float(np.max(np.abs(q[:, 1]) - shoe.half_width(p, q[:, 0]))))
        reach.append((xy[:, 0].min(), xy[:, 0].max(), np.abs(xy[:, 1]).max()))
    assert outside < 2e-3
    lo, hi, wide = np.array(reach).T
    assert lo.min() == 0.0 and hi.max() == pytest.approx(p.length)
    assert wide.max() == pytest.approx(p.width / 2.0, rel=1e-6)
