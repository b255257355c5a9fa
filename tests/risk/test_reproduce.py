"""`kpam reproduce` and `kpam risk replay` on the pipeline scenarios with the shipped keypoint-error models."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from services.results_doc import write_results
from services.risk import reproduce
from services.risk.campaign import Campaign
from services.risk.campaign_config import parse_config
from services.risk.pool import LocalPool
from services.risk.service import main as risk_main
from services.risk.store import Store, replay_differences


def test_results_go_between_the_targets_markers_and_replace_what_was_there(tmp_path):
    doc = tmp_path / "results.md"
    doc.write_text("# Results\n\nbefore\n")
    write_results("table-8.2", "| a |", doc)
    write_results("table-8.2", "| b |", doc)
    text = doc.read_text()
    assert text.count("<!-- reproduce:table-8.2 -->") == 1 and "| b |" in text and "| a |" not in text and "before" in text


def test_a_rows_config_parses_with_its_stopping_rule():
    config = parse_config(reproduce.campaign_text("pipeline/mug_on_shelf/full", reproduce.FULL, stop=True))
    assert config.naive.stop_failures == reproduce.STOP_FAILURES and config.naive.stop_half_width == reproduce.STOP_HALF_WIDTH
    assert config.budget == reproduce.FULL.cap and config.scenario == "pipeline/mug_on_shelf/full"


@pytest.mark.slow
def test_quick_reproductions_share_their_rows_campaigns_and_write_table_and_plot(tmp_path, capsys):
    store = tmp_path / "risk.sqlite"
    for target in ("fig-8-4", "table-8.3"):
        assert reproduce.main([target, "--quick", "--in-process", "--store", str(store), "--out", str(tmp_path / target)]) == 0
        assert (tmp_path / target / f"{target}.png").stat().st_size > 0
        assert "rollouts" in (tmp_path / target / f"{target}.md").read_text()
    campaigns = Store(store).campaigns()
    assert len(campaigns) == 3  # the conditional row was run once, for the figure, and reused by the table
    assert all(c.state == "done" for c in campaigns)


@pytest.mark.slow
def test_a_stored_rollout_replays_to_the_same_outcome_with_a_video(tmp_path, capsys):
    text = 'scenario = "pipeline/mug_on_shelf/conditional"\nalgorithm = "naive"\nseed = 4\nbudget = 1\nworkers = 1\nbatch_size = 1\n'
    store = Store(tmp_path / "s.sqlite")
    cid = store.create_campaign(text)
    Campaign(store, cid, parse_config(text), LocalPool(1), show_progress=False).run()
    video = tmp_path / "replay.mp4"
    with pytest.raises(SystemExit) as done:
        risk_main(["replay", cid, "0", "--store", str(tmp_path / "s.sqlite"), "--video", str(video)])
    assert done.value.code == 0, capsys.readouterr().out
    assert "replay matches" in capsys.readouterr().out and video.stat().st_size > 0


ROW_SCENARIO = "analytic/linear-d2-b3"  # P = 1.35e-3, cheap to evaluate
ROW_BUDGET = reproduce.Budget(cap=5_000, workers=1, batch_size=1000, check_every=1000)


def _stored_campaign(store: Store, seed: int) -> str:
    """A done naive campaign without a stopping rule (its sampling batch is 1,000, as a row's with ROW_BUDGET)."""
    text = f'scenario = "{ROW_SCENARIO}"\nalgorithm = "naive"\nseed = {seed}\nbudget = {ROW_BUDGET.cap}\nworkers = 1\nbatch_size = 1000\n'
    cid = store.create_campaign(text)
    Campaign(store, cid, parse_config(text), LocalPool(1000), show_progress=False).run()
    return cid


def test_a_row_read_from_a_stored_campaign_of_its_samples_is_the_row_its_own_campaign_gives(tmp_path, monkeypatch):
    monkeypatch.setattr(reproduce, "STOP_FAILURES", 2)
    store = Store(tmp_path / "s.sqlite")
    row = reproduce.reused_row(store, "row", ROW_SCENARIO, _stored_campaign(store, reproduce.SEED), ROW_BUDGET, stop=True)
    own = reproduce.campaign_text(ROW_SCENARIO, ROW_BUDGET, stop=True)
    cid = store.create_campaign(own)
    Campaign(store, cid, parse_config(own), LocalPool(1000), show_progress=False).run()
    ran = store.evaluations(cid)
    assert 2 <= row.failures == int((ran["risk"] >= 3.0).sum()) and row.n == len(ran["risk"]) < ROW_BUDGET.cap
    assert np.array_equal(row.evaluations["x"], ran["x"]) and row.campaign.endswith(f"(its first {row.n:,})")


def test_a_stored_campaign_shorter_than_the_rows_stopping_point_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(reproduce, "STOP_FAILURES", 10**6)  # never reached: the row runs to its cap
    store = Store(tmp_path / "s.sqlite")
    text = f'scenario = "{ROW_SCENARIO}"\nalgorithm = "naive"\nseed = {reproduce.SEED}\nbudget = 1000\nworkers = 1\nbatch_size = 1000\n'
    cid = store.create_campaign(text)
    Campaign(store, cid, parse_config(text), LocalPool(1000), show_progress=False).run()
    with pytest.raises(RuntimeError, match="holds 1000 evaluations; the row needs more than 1000"):
        reproduce.reused_row(store, "row", ROW_SCENARIO, cid, ROW_BUDGET, stop=True)


def test_reuse_of_a_campaign_that_no_row_of_the_target_has_is_a_usage_error(tmp_path, capsys):
    store = Store(tmp_path / "s.sqlite")
    cid = store.create_campaign(reproduce.campaign_text(reproduce.BASELINE, reproduce.FULL, stop=True))
    with pytest.raises(SystemExit):
        reproduce.main(["table-8.3", "--reuse", cid, "--store", str(tmp_path / "s.sqlite"), "--out", str(tmp_path / "o")])
    assert f"table-8.3 has no row of {reproduce.BASELINE}" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        reproduce.main(["table-8.2", "--reuse", "no-such-id", "--store", str(tmp_path / "s.sqlite"), "--out", str(tmp_path / "o")])
    assert "no campaign 'no-such-id'" in capsys.readouterr().err


def test_a_stored_campaign_of_other_samples_or_other_risks_is_refused_as_a_row(tmp_path):
    store = Store(tmp_path / "s.sqlite")
    with pytest.raises(RuntimeError, match="does not hold this row's samples"):
        reproduce.reused_row(store, "row", ROW_SCENARIO, _stored_campaign(store, reproduce.SEED + 1), ROW_BUDGET, stop=True)
    cid = _stored_campaign(store, reproduce.SEED)
    with sqlite3.connect(tmp_path / "s.sqlite") as db:
        db.execute("UPDATE evaluations SET risk = risk + 1 WHERE campaign = ? AND idx = 1", (cid,))
    with pytest.raises(RuntimeError, match="evaluation 1 .* replays with another risk"):
        reproduce.reused_row(store, "row", ROW_SCENARIO, cid, ROW_BUDGET, stop=True)


def test_a_replay_differs_by_its_risk_or_by_a_detail_both_sides_hold():
    stored = {"success": True, "reason": "placed", "sim_time_s": 28.816, "wall_time_s": 0.9}
    assert replay_differences(0.01, {**stored, "wall_time_s": 2.0}, 0.01, stored) == []  # wall time is no outcome
    assert replay_differences(np.nan, {}, np.nan, None) == []
    assert replay_differences(0.01 + 1e-8, {**stored, "sim_time_s": 28.8}, 0.01, stored) == ["risk", "sim_time_s"]
    assert replay_differences(0.01, {"reason": "dropped"}, 0.01, stored) == ["reason"]


def test_rows_compare_pairwise_over_the_rollouts_both_ran():
    def row(failed):
        return reproduce.Row("r", "s", "c", np.array(failed, bool), 0.0, {})

    first = row([1, 1, 0, 0, 1, 0])
    assert reproduce._paired_cell(first, first) == "–"
    cell = reproduce._paired_cell(row([1, 0, 1, 1]), first)  # the first four of `first`: 1 1 0 0
    assert cell.startswith("1 / 2 / 1 of 4 (p = ")
