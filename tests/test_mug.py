"""The procedural mug category: ranges, keypoints against geometry, a real handle opening, fixtures."""

from dataclasses import astuple

import mujoco
import numpy as np
import pytest

from common.objects import mug
from common.objects.fixtures import PEG_RADIUS, add_container, add_mug_rack, add_shelf, add_table
from common.objects.mug import (
    COLLISION_GROUP,
    VISUAL_GROUP,
    add_mug,
    is_small,
    mug_keypoints,
    mug_trimesh,
    sample_mug_params,
)
from common.objects.textures import TextureKind, TextureSpec, digit_image, sample_texture

SEEDS = range(60)
SOLID = TextureSpec(TextureKind.SOLID, (0.8, 0.2, 0.2))


def _compile_mug(params, texture=SOLID, peg_radius: float | None = None):
    """A spec with the mug at the origin and, optionally, a long static peg along y through the
    handle centre; returns (model, data)."""
    spec = mujoco.MjSpec()
    add_mug(spec, spec.worldbody, "mug", params, texture, pos=np.zeros(3))
    if peg_radius is not None:
        c = mug_keypoints(params)["handle_center"]
        spec.worldbody.add_geom(name="peg", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                                size=[peg_radius, 0, 0], fromto=[c[0], -0.1, c[2], c[0], 0.1, c[2]])
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def _geoms(model, prefix: str) -> list[int]:
    return [i for i in range(model.ngeom) if model.geom(i).name.startswith(prefix)]


@pytest.mark.parametrize("seed", SEEDS)
def test_sampled_params_lie_in_their_ranges(seed):
    p = sample_mug_params(np.random.default_rng(seed))
    ranges = {"radius": mug.RADIUS, "taper": mug.TAPER, "height": mug.HEIGHT,
              "wall_thickness": mug.WALL, "bottom_thickness": mug.BOTTOM,
              "handle_height": mug.OPENING, "handle_width": mug.OPENING,
              "handle_thickness": mug.HANDLE_THICKNESS, "handle_exponent": mug.HANDLE_EXPONENT,
              "mass": mug.MASS, "friction": mug.FRICTION}
    for name, (lo, hi) in ranges.items():
        assert lo <= getattr(p, name) <= hi, name
    half_extent = p.handle_height / 2 + p.handle_thickness  # [m] opening centre to handle top
    assert 0.0 < p.handle_z - half_extent and p.handle_z + half_extent < p.height


def test_small_mugs_are_flagged_and_sampled_often_enough():
    params = [sample_mug_params(np.random.default_rng(s)) for s in range(400)]
    small = [is_small(p) for p in params]
    for p, flag in zip(params, small):
        assert flag == (min(p.handle_height, p.handle_width) < 0.02)
    assert 0.15 < np.mean(small) < 0.45


@pytest.mark.parametrize("seed", SEEDS[:20])
def test_keypoints_match_the_compiled_geometry(seed):
    p = sample_mug_params(np.random.default_rng(seed))
    model, data = _compile_mug(p)
    kp = mug_keypoints(p)
    assert kp["top_center"][2] == pytest.approx(p.height)
    top_of_walls = max(data.geom_xpos[g][2] + model.geom_rbound[g] for g in _geoms(model, "mug_wall"))
    assert top_of_walls >= p.height
    for name, p_MK in kp.items():
        np.testing.assert_allclose(data.site(f"mug_{name}").xpos, p_MK)

    # The handle centre lies inside the opening: clear of every capsule by about half the opening,
    # closed in by the handle (+x, +z, -z) and the wall (-x), open along the peg direction (+-y).
    c = kp["handle_center"]
    handle = _geoms(model, "mug_handle")
    for g in handle:
        a, b = np.split(_capsule_ends(model, data, g), 2)
        t = np.clip(np.dot(c - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
        clearance = np.linalg.norm(c - (a + t * (b - a))) - model.geom_size[g][0]
        assert clearance > min(p.handle_height, p.handle_width) / 2 - 1e-3
    groups = np.zeros(6, np.uint8)
    groups[COLLISION_GROUP] = 1
    geomid = np.zeros(1, np.int32)
    for direction, expected in [((1, 0, 0), "mug_handle"), ((0, 0, 1), "mug_handle"),
                                ((0, 0, -1), "mug_handle"), ((-1, 0, 0), "mug_wall"),
                                ((0, 1, 0), None), ((0, -1, 0), None)]:
        dist = mujoco.mj_ray(model, data, c, np.array(direction, float), groups, 1, -1, geomid)
        if expected is None:
            assert dist < 0, (direction, model.geom(geomid[0]).name)
        else:
            assert dist >= 0 and model.geom(geomid[0]).name.startswith(expected), direction


def _capsule_ends(model, data, g: int) -> np.ndarray:
    """The two end points (6,) [m] of capsule geom g's axis, in the world."""
    axis = data.geom_xmat[g].reshape(3, 3)[:, 2] * model.geom_size[g][1]
    return np.r_[data.geom_xpos[g] - axis, data.geom_xpos[g] + axis]


@pytest.mark.parametrize("seed", SEEDS[:20])
def test_compiled_mug_has_a_free_joint_and_primitive_collision_geoms(seed):
    model, _ = _compile_mug(sample_mug_params(np.random.default_rng(seed)))
    assert model.njnt == 1 and model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    mug_body = model.body("mug").id
    assert np.all(model.geom_bodyid == mug_body)
    colliding = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    assert colliding.sum() == 1 + mug.N_WALL_BOXES + mug.N_HANDLE_CAPSULES
    assert not np.any(model.geom_type[colliding] == mujoco.mjtGeom.mjGEOM_MESH)
    assert np.all(model.geom_group[colliding] == COLLISION_GROUP)
    visual = model.geom("mug_visual")
    assert visual.type[0] == mujoco.mjtGeom.mjGEOM_MESH and visual.group[0] == VISUAL_GROUP
    assert visual.contype[0] == 0 and visual.conaffinity[0] == 0


@pytest.mark.parametrize("seed", SEEDS)
def test_rack_peg_passes_through_the_handle_opening_without_touching(seed):
    p = sample_mug_params(np.random.default_rng(seed))
    model, data = _compile_mug(p, peg_radius=PEG_RADIUS)
    peg = model.geom("peg").id
    for g in _geoms(model, "mug_handle") + _geoms(model, "mug_wall"):
        assert mujoco.mj_geomDistance(model, data, peg, g, 0.05, None) > 0.0, model.geom(g).name
    # The check can fail: a peg wider than the opening touches the handle or the wall.
    model, data = _compile_mug(p, peg_radius=min(p.handle_height, p.handle_width) / 2 + 0.002)
    peg = model.geom("peg").id
    distances = [mujoco.mj_geomDistance(model, data, peg, g, 0.05, None)
                 for g in _geoms(model, "mug_handle") + _geoms(model, "mug_wall")]
    assert min(distances) < 0.0


def test_peg_is_thinner_than_the_smallest_handle_opening():
    assert 2 * PEG_RADIUS < mug.OPENING[0]


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_same_seed_gives_same_params_and_identical_geometry(seed):
    def build():
        rng = np.random.default_rng(seed)
        p = sample_mug_params(rng)
        return p, _compile_mug(p, sample_texture(rng))[0]

    (p1, m1), (p2, m2) = build(), build()
    assert astuple(p1) == astuple(p2)
    for field in ("geom_type", "geom_size", "geom_pos", "geom_quat", "mesh_vert", "mesh_face",
                  "body_mass", "body_inertia", "tex_data", "mat_rgba"):
        np.testing.assert_array_equal(getattr(m1, field), getattr(m2, field), err_msg=field)
    assert astuple(sample_mug_params(np.random.default_rng(seed + 1000))) != astuple(p1)


def test_image_texture_goes_in_through_spec_data():
    image = digit_image(np.random.default_rng(3))
    texture = TextureSpec(TextureKind.IMAGE, (1.0, 1.0, 1.0), image=image)
    model, _ = _compile_mug(sample_mug_params(np.random.default_rng(0)), texture)
    assert model.ntex == 1 and (model.tex_height[0], model.tex_width[0]) == image.shape[:2]
    np.testing.assert_array_equal(model.tex_data[: image.size], image.ravel())
    assert model.mat_texid[model.geom("mug_visual").matid[0], mujoco.mjtTextureRole.mjTEXROLE_RGB] == 0


@pytest.mark.parametrize("seed", SEEDS[:10])
def test_trimesh_is_watertight_with_positive_volume(seed):
    p = sample_mug_params(np.random.default_rng(seed))
    mesh = mug_trimesh(p)
    assert mesh.is_watertight and mesh.volume > 0
    np.testing.assert_allclose(mesh.bounds[1][2], p.height, atol=1e-9)


def test_mug_rests_on_the_table_on_its_bottom_only():
    spec = mujoco.MjSpec()
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    add_table(spec.worldbody)
    p = sample_mug_params(np.random.default_rng(5))
    add_mug(spec, spec.worldbody, "mug", p, SOLID, pos=np.array([0.6, 0.0, 0.002]))
    model = spec.compile()
    data = mujoco.MjData(model)
    for _ in range(500):  # [1 s]
        mujoco.mj_step(model, data)
    pairs = {frozenset((model.geom(c.geom1).name, model.geom(c.geom2).name)) for c in data.contact}
    assert pairs == {frozenset(("table_top", "mug_bottom"))}
    assert data.ncon <= 4
    assert abs(data.body("mug").xpos[2]) < 5e-4 and np.linalg.norm(data.qvel) < 1e-2


def test_fixtures_compile_with_their_semantic_sites():
    spec = mujoco.MjSpec()
    add_table(spec.worldbody)
    add_shelf(spec.worldbody, "shelf", np.array([0.7, 0.35, 0.25]))
    add_mug_rack(spec.worldbody, "rack", np.array([0.7, -0.3, 0.0]), yaw=np.pi / 2)
    add_container(spec.worldbody, "bin", np.array([0.5, 0.3, 0.0]))
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert data.site("table_surface").xpos[2] == pytest.approx(0.0)
    assert data.site("shelf_surface").xpos[2] == pytest.approx(0.25)
    tip, root = data.site("rack_peg_tip").xpos, data.site("rack_peg_root").xpos
    peg_dir = (tip - root) / np.linalg.norm(tip - root)
    np.testing.assert_allclose(data.site("rack_peg_tip").xmat.reshape(3, 3)[:, 0], peg_dir, atol=1e-9)
    assert peg_dir[2] > 0 and peg_dir[1] > 0.9  # tilted up, pointing along world +y (yaw 90 deg)
    assert model.geom("rack_peg").size[0] == PEG_RADIUS
    assert data.site("bin_floor").xpos[2] == pytest.approx(0.008)
    for name in ("shelf_support_left", "shelf_support_right", "rack_base", "bin_floor"):
        bottom = data.geom(name).xpos[2] - model.geom(name).size[2]
        assert bottom == pytest.approx(0.0, abs=1e-9), name  # stands on the table top


def test_every_seed_samples_a_valid_mug():
    """Seeds whose handle fills the mug's height once made the handle-height range negative by rounding."""
    for seed in range(3000):
        p = sample_mug_params(np.random.default_rng(seed))
        assert 0.0 < p.handle_z - p.handle_height / 2.0 and p.handle_z + p.handle_height / 2.0 < p.height
