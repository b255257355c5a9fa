"""`kpam eval`'s bookkeeping: per-trial seeds and the fig. 3-8 summary, on hand-made results."""

from __future__ import annotations

import pytest

from services.evaluate import (build_parser, collision_summary, markdown, paired_difference, pipelines_of, summarise,
                               trial_lying, trial_seed)
from services.episodes.pick_place import PickPlaceResult


def result(success: bool, failure: str = "", handle: float = 0.01) -> PickPlaceResult:
    return PickPlaceResult(seed=1, task="mug_on_rack", success=success, failure=failure, believed_success=success,
                           keypoint_errors={"handle_center": handle}, placement_errors={"handle_center": 2 * handle},
                           perception_latency_s=0.03, kpam_solve_s=0.002)


def test_trial_seeds_are_deterministic_distinct_and_depend_on_the_run_seed():
    seeds = [trial_seed(0, i) for i in range(200)]
    assert seeds == [trial_seed(0, i) for i in range(200)]
    assert len(set(seeds)) == 200
    assert trial_seed(1, 0) != trial_seed(0, 0)
    assert [trial_lying("mixed", i) for i in range(4)] == [False, True, False, True]
    assert not trial_lying("upright", 1) and trial_lying("lying", 0)


def test_summary_by_hand():
    rs = [result(True, handle=0.01), result(True, handle=0.03), result(False, "grasp", 0.02), result(False, "perception", 0.06)]
    s = summarise(rs)
    assert (s["trials"], s["successes"], s["success_rate"]) == (4, 2, 0.5)
    assert s["ci95"][0] == pytest.approx(0.150, abs=1e-3) and s["ci95"][1] == pytest.approx(0.850, abs=1e-3)  # Wilson, 2 of 4
    assert s["keypoint_error_m"]["handle_center"] == pytest.approx(0.03)  # every trial that detected
    assert s["placement_error_m"]["handle_center"] == pytest.approx(0.04)  # successes only
    assert s["failures"] == {"perception": 1, "planning": 0, "grasp": 1, "execution": 0}
    assert s["by_subset"] == {}  # no documented subset: not a mug task
    assert s["belief"] == {"believed success, succeeded": 2, "believed success, failed": 0,
                           "believed failure, succeeded": 0, "believed failure, failed": 2}
    rs[0].subset, rs[1].subset, rs[2].subset, rs[3].subset = "small", "regular", "regular", "small"
    assert summarise(rs)["by_subset"] == {"regular": {"trials": 2, "successes": 1}, "small": {"trials": 2, "successes": 1}}
    table = markdown("mug_on_rack", {"kpam": s}, "kpam eval mug_on_rack", "val", "abc1234")
    assert "| kpam | 2/4 (50%) | 15%–85% |" in table and "handle_center 3.00" in table
    assert "4 `val` trials" in table and "at commit abc1234" in table


def test_cli_defaults_are_development_runs_of_kpam():
    args = build_parser().parse_args(["mug_on_shelf"])
    assert (args.split, args.method, args.start, args.seed) == ("val", "kpam", "upright", None)
    for bad in (["no_such_task"], ["mug_on_shelf", "--split", "train"]):
        with pytest.raises(SystemExit):
            build_parser().parse_args(bad)


def test_the_paired_difference_of_two_methods_on_the_same_trials():
    kpam = [result(True)] * 18 + [result(False, "grasp")] * 2
    pose = [result(True)] * 12 + [result(False, "perception")] * 8
    d = paired_difference(kpam, pose)
    assert d["difference"] == pytest.approx(0.3)
    assert 0.0 < d["ci95"][0] < 0.3 < d["ci95"][1] <= 0.6
    assert paired_difference(kpam, kpam) == {"difference": 0.0, "ci95": [0.0, 0.0]}
    # the same rates, discordant both ways: the paired interval is wider than for pairs that agree
    mixed = [result(False, "grasp")] * 2 + [result(True)] * 18  # loses 2 trials pose places, wins 8
    wide = paired_difference(mixed, pose)
    assert wide["difference"] == pytest.approx(0.3) and wide["ci95"][1] - wide["ci95"][0] > d["ci95"][1] - d["ci95"][0]
    with pytest.raises(ValueError, match="paired"):
        paired_difference(kpam, pose[:5])
    assert "kPAM minus the pose baseline on the same trials: +30%" in markdown(
        "mug_on_rack", {"kpam": summarise(kpam), "pose": summarise(pose)}, "cmd", "val", "abc1234", d)


def test_pipelines_are_method_geometry_pairs_on_the_same_trials():
    args = build_parser().parse_args(["mug_on_rack", "--pipelines", "pose/template,kpam/keypoints,kpam/completed"])
    assert pipelines_of(args) == {"pose/template": ("pose", "template"), "kpam/keypoints": ("kpam", "keypoints"),
                                  "kpam/completed": ("kpam", "completed")}
    assert pipelines_of(build_parser().parse_args(["mug_on_rack", "--method", "both"])) == {"kpam": ("kpam", None),
                                                                                            "pose": ("pose", None)}  # the task's
    for bad in ("kpam/template", "kpam/nothing", "kpam", "kpam/none,kpam/none", ","):
        with pytest.raises(SystemExit):
            build_parser().parse_args(["mug_on_rack", "--pipelines", bad])


def test_the_false_negative_rate_counts_trials_whose_claimed_moves_collided():
    moved = {"what": "transfer", "t_start": 1.0, "t_end": 2.0}
    rs = [result(True) for _ in range(5)]
    for r in rs[:4]:
        r.claimed_moves, r.planning_s = [moved], [{"what": "transfer", "s": 0.5}, {"what": "pre-grasp", "s": 0.1}]
    rs[0].collisions = [{"what": "transfer", "a": "mug", "b": "shelf", "t": 1.5, "depth_mm": 1.0}]
    s = collision_summary(rs)
    assert (s["claimed_trials"], s["false_negatives"], s["collided_pairs"]) == (4, 1, ["transfer: mug–shelf"])
    assert s["planning_s"]["transfer"] == {"p50": 0.5, "p95": 0.5, "plans": 4}
    assert s["false_negative_ci95"][0] < 0.25 < s["false_negative_ci95"][1]
    table = markdown("mug_on_rack", {"kpam/completed": summarise(rs)}, "cmd", "val", "abc1234")
    assert "| kpam/completed | 4 | 1 (25%) |" in table and collision_summary(rs[4:])["false_negative_ci95"] is None
