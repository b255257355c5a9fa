"""The evaluation protocol: disjoint, stable instance splits and the ledger that lets a test seed run once."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.errors import KpamError
from common.objects.splits import SPLITS, draw_instance_seed, split_of, split_range
from common.scenes import draw_scene_sample
from services import eval_ledger
from services.evaluate import main as kpam_eval


def test_splits_are_disjoint_cover_their_documented_ranges_and_are_stable():
    # the ranges are part of the protocol: shipped weights were trained on train, results reported on test
    assert SPLITS == {"train": range(0, 10**6), "val": range(2 * 10**6, 3 * 10**6), "test": range(10**6, 2 * 10**6)}
    names = sorted(SPLITS)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert SPLITS[a].stop <= SPLITS[b].start or SPLITS[b].stop <= SPLITS[a].start
    for name in names:
        seeds = [draw_instance_seed(name, np.random.default_rng(k)) for k in range(50)]
        assert all(split_of(s) == name for s in seeds)
        assert seeds == [draw_instance_seed(name, np.random.default_rng(k)) for k in range(50)]
    with pytest.raises(KpamError, match="unknown split 'dev'"):
        split_range("dev")


def test_a_val_scene_and_a_test_scene_of_one_seed_hold_different_instances():
    val, test = draw_scene_sample("mug", "val", 7), draw_scene_sample("mug", "test", 7)
    assert split_of(val.instance_seed) == "val" and split_of(test.instance_seed) == "test"
    assert draw_scene_sample("mug", "val", 7) == val


def test_a_test_seed_is_claimed_once_per_task(tmp_path):
    report = eval_ledger.claim("mug_on_rack", "upright", 12345, "kpam eval mug_on_rack --split test", "abc1234", tmp_path)
    assert report == tmp_path / "mug_on_rack-upright-seed12345"
    (entry,) = eval_ledger.entries(tmp_path)
    assert (entry["task"], entry["seed"], entry["start"], entry["commit"]) == ("mug_on_rack", 12345, "upright", "abc1234")
    with pytest.raises(eval_ledger.SeedUsed, match="test seed 12345 of mug_on_rack was run before"):
        eval_ledger.claim("mug_on_rack", "lying", 12345, "again", "abc1234", tmp_path)
    eval_ledger.claim("shoe_on_rack", "upright", 12345, "another task", "abc1234", tmp_path)
    for seed in eval_ledger.BEFORE_PROTOCOL:
        with pytest.raises(eval_ledger.SeedUsed, match="before the protocol"):
            eval_ledger.claim("mug_on_shelf", "upright", seed, "a seed of the sessions before", "abc1234", tmp_path)
    assert len(eval_ledger.entries(tmp_path)) == 2
    (tmp_path / "mug_on_shelf-upright-seed4242").mkdir()  # another run claiming it at this moment
    with pytest.raises(eval_ledger.SeedUsed, match="report folder"):
        eval_ledger.claim("mug_on_shelf", "upright", 4242, "at the same time", "abc1234", tmp_path)


def test_fresh_seeds_avoid_the_ledger_and_reports_keep_the_trials(tmp_path, monkeypatch):
    draws = iter([0, 777, 777, 778])  # 0 ran before the protocol; 777 is claimed after its first draw
    monkeypatch.setattr(eval_ledger.secrets, "randbelow", lambda n: next(draws))
    assert eval_ledger.fresh_seed("mug_on_rack", tmp_path) == 777
    report = eval_ledger.claim("mug_on_rack", "upright", 777, "cmd", "abc1234", tmp_path)
    assert eval_ledger.fresh_seed("mug_on_rack", tmp_path) == 778
    run = tmp_path / "run"
    run.mkdir()
    for name in ("trials.jsonl", "summary.json", "summary.md"):
        (run / name).write_text(json.dumps({"name": name}))
    eval_ledger.keep(run, report)
    assert json.loads((report / "summary.md").read_text()) == {"name": "summary.md"}


def test_kpam_eval_refuses_a_used_test_seed_before_it_starts_anything(capsys):
    assert kpam_eval(["mug_on_rack", "--split", "test", "--seed", "0", "--in-process", "--trials", "1"]) == 2
    assert "test seed 0 of mug_on_rack was run before (before the protocol)" in capsys.readouterr().err

