"""The manipulation pipeline as a risk scenario: X the pose on the table, Y held-out instances with a
shape embedding, r a full episode with the true keypoints given; deterministic per seed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.objects.registry import get_category
from common.objects.splits import split_of
from services.risk.campaign import Campaign
from services.risk.campaign_config import load_config, parse_config
from services.risk.pool import LocalPool
from services.risk.store import Store
from services.risk.pipeline import (ERROR_MODELS, RISK_NOT_PLACED, THRESHOLD, error_seed, failed_after, instance_seeds, risk_of,
                                    scene_of, target_floors_m)
from services.episodes.pick_place import PickPlaceResult
from services.episodes.scoring import attempt_outcome
from services.risk.scenarios import SCENARIOS, make_scenario


def test_y_is_500_test_instances_with_a_unit_box_shape_embedding():
    scenario = make_scenario("pipeline/mug_on_shelf")
    assert scenario.y_set.size == 500 and {split_of(int(s)) for s in instance_seeds()} == {"test"}
    z = scenario.y_embedding
    assert z.shape[0] == 500 and z.min() == 0.0 and z.max() == 1.0
    assert len(np.unique(z.round(6), axis=0)) == 500  # no two mugs embed alike
    assert scenario.threshold == THRESHOLD == 0.04


def test_the_seam_puts_the_instance_where_x_says_with_a_texture_from_the_seed():
    a, b = scene_of("mug", np.array([0.5, 0.05, 1.0]), 1_000_007, 3), scene_of("mug", np.array([0.5, 0.05, 1.0]), 1_000_007, 4)
    assert (a.x, a.y, a.yaw, a.instance_seed) == (0.5, 0.05, 1.0, 1_000_007) and not a.lying
    assert a.texture_seed != b.texture_seed
    lying = scene_of("mug", np.array([0.5, 0.05, 1.0, -2.0]), 1_000_007, 3)
    assert lying.lying and lying.roll == -2.0
    assert make_scenario("pipeline/mug_on_shelf-lying").x_prior.dim == 4


def _attempt(worst: float, checks: list[str] | None = None, believed: bool = True) -> dict:
    return attempt_outcome({"a": worst / 2, "b": worst}, checks or [], believed)


def test_an_instance_is_out_of_reach_where_its_handle_cannot_come_within_4_cm_of_the_shelf_tasks_handle_target():
    # mug_on_shelf: bottom centre on the target, upright, handle centre pulled to (0, 7, 5) cm; the best yaw leaves the
    # handle's radial and height offsets from that point
    seeds = instance_seeds()[[0, 125, 343]]
    floors = target_floors_m("mug_on_shelf", seeds)
    mug = get_category("mug")
    for seed, floor in zip(seeds, floors):
        k = mug.keypoints(mug.sample_params(np.random.default_rng(int(seed))))
        v = k["handle_center"] - k["bottom_center"]
        assert floor == pytest.approx(np.hypot(np.hypot(v[0], v[1]) - 0.07, v[2] - 0.05), abs=2e-4)
    assert floors[0] < THRESHOLD <= floors[1] and THRESHOLD <= floors[2]


def test_the_risk_is_the_first_attempts_placement_error_where_its_checks_pass_and_high_otherwise():
    assert risk_of(PickPlaceResult(attempt_outcomes=[_attempt(0.03), _attempt(0.01)])) == 0.03
    not_placed = PickPlaceResult(attempt_outcomes=[_attempt(0.01, ["bottom on the shelf"]), _attempt(0.01)])
    assert risk_of(not_placed) == RISK_NOT_PLACED > THRESHOLD


def test_a_rollout_fails_after_r_retries_by_the_attempt_it_stopped_at():
    detail = {"attempts": [_attempt(0.0, ["not placed"], False), _attempt(0.05, believed=False), _attempt(0.01)]}
    assert [failed_after(detail, r) for r in range(4)] == [True, True, False, False]
    assert [failed_after({"attempts": [_attempt(0.02)]}, r) for r in range(4)] == [False] * 4
    assert failed_after({"error": "RuntimeError: diverged"}, 3) and failed_after(None, 0)  # a NaN evaluation


def test_each_attempt_draws_its_own_keypoint_errors_from_the_rollout_seed():
    assert error_seed(5, 0) == error_seed(5, 0) != error_seed(5, 1) != error_seed(6, 1)
    names = {"pipeline/mug_on_shelf", "pipeline/mug_on_shelf-lying", "pipeline/mug_on_shelf/perception",
             *(f"pipeline/{task}/{model}" for task in ("mug_on_shelf", "mug_on_rack") for model in ERROR_MODELS)}
    assert names <= set(SCENARIOS) and "pipeline/shoe_on_rack/full" not in SCENARIOS  # the models are of mug keypoints


@pytest.mark.slow
def test_a_rollout_is_a_real_episode_and_deterministic_per_seed():
    scenario = make_scenario("pipeline/mug_on_shelf")
    risk = scenario.make_risk()
    rng = np.random.default_rng(5)
    xs, ys, seeds = scenario.x_prior.sample(rng, 2), scenario.y_set.sample(rng, 2), np.array([21, 22])
    first = risk(xs, ys, seeds)
    assert np.array_equal(first, risk(xs, ys, seeds))
    assert np.all((first > 0) & (first < THRESHOLD))  # these two place their mug, a few cm off at most


@pytest.mark.slow
def test_a_campaign_stores_each_rollouts_outcome_with_its_risk(tmp_path):
    text = 'scenario = "pipeline/mug_on_shelf"\nalgorithm = "naive"\nseed = 3\nbudget = 2\nworkers = 1\nbatch_size = 2\n'
    store = Store(tmp_path / "s.sqlite")
    cid = store.create_campaign(text)
    Campaign(store, cid, parse_config(text), LocalPool(2), show_progress=False).run()
    stored = store.evaluations(cid)
    assert len(stored["detail"]) == 2
    for risk, detail, y in zip(stored["risk"], stored["detail"], stored["y"]):
        assert set(detail) >= {"success", "failure", "reason", "placement_errors_m", "sim_time_s", "wall_time_s", "attempts"}
        assert detail["instance_seed"] == instance_seeds()[y] and detail["sim_time_s"] > 0
        first = detail["attempts"][0]
        expected = first["max_error_m"] if not first["failed_checks"] else RISK_NOT_PLACED
        assert risk == pytest.approx(expected, abs=1e-6)  # the details round to a micrometre
        if len(detail["attempts"]) == 1:
            assert first["success"] == (detail["success"] and risk < THRESHOLD)


def test_the_example_campaign_config_loads():
    config = load_config(Path(__file__).parents[2] / "services" / "risk" / "campaigns" / "pipeline-shelf-naive.toml")
    assert config.scenario == "pipeline/mug_on_shelf"


@pytest.mark.slow
def test_a_worker_driving_its_own_services_over_the_bus_gives_the_in_process_rollouts(tmp_path):
    from services.risk.service import run_campaign

    def details(services: str, mode: str) -> tuple[list, list]:
        text = (f'scenario = "pipeline/mug_on_shelf/full"\nalgorithm = "naive"\nseed = 8\nbudget = 2\nworkers = 1\n'
                f'batch_size = 2\nservices = "{services}"\n')
        store = Store(tmp_path / f"{services}.sqlite")
        cid = store.create_campaign(text)
        assert run_campaign(store, cid, parse_config(text), mode)["status"] == "done"
        ev = store.evaluations(cid)
        return list(ev["risk"]), [{k: v for k, v in d.items() if k != "wall_time_s"} for d in ev["detail"]]

    assert details("own", "spawn") == details("local", "in-process")


@pytest.mark.parametrize("name", sorted(p.name for p in (Path(__file__).parents[2] / "services" / "risk" / "campaigns").glob("*.toml")))
def test_every_shipped_campaign_config_loads(name):
    assert load_config(Path(__file__).parents[2] / "services" / "risk" / "campaigns" / name).budget >= 1
