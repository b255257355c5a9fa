"""Campaigns: configs, the store, the NaN policy, workers over the bus, fault tolerance and resume."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from common.bus import Bus, BusConfig, free_loopback_endpoint
from common.errors import ErrorCode, KpamError
from common.messages import EvaluateRequest
from common.provenance import code_commit
from services.risk.campaign import Campaign, CampaignStopped, build_algorithm, rollout_seeds
from services.risk.campaign_config import ConfigError, parse_config
from services.risk.evaluation import run
from services.risk.pool import BusPool, LocalPool
from services.risk.problems import make_problem
from services.risk.report import import_report, write_report
from services.risk.scenarios import SCENARIOS, make_scenario
from services.risk.splitting import MultilevelSplitting, SplittingConfig
from services.risk.store import Store
from services.risk.worker import WorkerCore
from services.supervisor import Supervisor

FOUR_BRANCH = """
scenario = "{scenario}"
algorithm = "splitting"
seed = 11
budget = 50000
workers = {workers}
batch_size = 25
[splitting]
samples_per_level = 500
"""


def config_text(scenario="analytic/four-branch", workers=1):
    return FOUR_BRANCH.format(scenario=scenario, workers=workers)


def run_local(store: Store, text: str) -> tuple[str, dict]:
    config = parse_config(text)
    cid = store.create_campaign(text)
    return cid, Campaign(store, cid, config, LocalPool(config.batch_size), show_progress=False).run()


@pytest.mark.parametrize("text,needle", [
    ("scenario = ", "not valid TOML"),
    ('algorithm = "splitting"\nseed = 1\nbudget = 10', "missing required key 'scenario'"),
    ('scenario = "nope"\nalgorithm = "naive"\nseed = 1\nbudget = 10', "unknown risk scenario 'nope'"),
    ('scenario = "analytic/four-branch"\nalgorithm = "magic"\nseed = 1\nbudget = 10', "'magic' is not one of"),
    ('scenario = "analytic/four-branch"\nalgorithm = "naive"\nseed = 1\nbudget = 0', "budget must be at least 1"),
    ('scenario = "analytic/four-branch"\nalgorithm = "naive"\nseed = "one"\nbudget = 5', "seed: expected int"),
    ('scenario = "analytic/four-branch"\nalgorithm = "naive"\nseed = 1\nbudget = 5\ncolour = 1', "unknown keys ['colour']"),
    ('scenario = "analytic/four-branch"\nalgorithm = "splitting"\nseed = 1\nbudget = 5\n[splitting]\nlevel_probability = 2.0',
     "level_probability"),
])
def test_a_bad_config_is_a_clear_error(text, needle):
    with pytest.raises(ConfigError) as err:
        config = parse_config(text)
        build_algorithm(config, make_scenario(config.scenario))
    assert needle in str(err.value)


def test_the_cli_reports_a_bad_config_and_exits_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('scenario = "analytic/four-branch"\nalgorithm = "naive"\nseed = 1\nbudget = -3\n')
    r = subprocess.run([sys.executable, "-m", "services.cli", "risk", "run", str(bad), "--in-process", "--store", str(tmp_path / "s.sqlite")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "budget must be at least 1" in r.stderr


def test_a_campaign_stores_every_evaluation_once_and_matches_the_library(tmp_path):
    store = Store(tmp_path / "s.sqlite")
    cid, result = run_local(store, config_text())
    ev = store.evaluations(cid)
    assert np.array_equal(ev["idx"], np.arange(result["n_evaluations"]))
    assert np.array_equal(ev["seed"], rollout_seeds(11, ev["idx"]))
    problem = make_problem("four-branch")
    direct = run(MultilevelSplitting(SplittingConfig(problem.threshold, samples_per_level=500), problem.x_prior, seed=11), problem.risk)
    assert result["probability"] == direct.probability and result["n_evaluations"] == direct.n_evaluations
    assert store.campaign(cid).status == "done"


def test_nan_risks_are_stored_as_failed_evaluations_and_counted(tmp_path):
    store = Store(tmp_path / "s.sqlite")
    cid, result = run_local(store, config_text("faulty/linear-d2-b3-nan"))
    ev = store.evaluations(cid)
    n_nan = int(np.isnan(ev["risk"]).sum())
    assert n_nan > 0 and result["n_nan_evaluations"] == n_nan
    assert len(ev["idx"]) == result["n_evaluations"]  # none dropped
    assert np.all(ev["x"][np.isnan(ev["risk"]), 0] > 2.0)


def test_a_worker_refuses_a_malformed_batch_and_answers_the_next():
    core = WorkerCore("w")
    bad = EvaluateRequest("c", "analytic/four-branch", np.arange(2), np.arange(2), np.zeros((2, 5)), np.zeros(2, int))
    with pytest.raises(KpamError) as err:
        core.evaluate(bad)
    assert err.value.code is ErrorCode.INVALID_FIELD and "2 continuous inputs" in err.value.message
    good = EvaluateRequest("c", "analytic/four-branch", np.arange(2), np.arange(2), np.zeros((2, 2)), np.zeros(2, int))
    assert np.allclose(core.evaluate(good).risks, -3.0)


def test_a_risk_that_raises_becomes_nan_for_the_failing_evaluations(monkeypatch):
    base = make_scenario("analytic/four-branch")
    monkeypatch.setitem(SCENARIOS, "test/raises", lambda: dataclasses.replace(base, make_risk=lambda: _raise_on_negative))
    core = WorkerCore("w")
    req = EvaluateRequest("c", "test/raises", np.arange(3), np.arange(3), np.array([[1.0, 0], [-1.0, 0], [2.0, 0]]), np.zeros(3, int))
    risks = core.evaluate(req).risks
    assert risks[0] == 1.0 and np.isnan(risks[1]) and risks[2] == 2.0


def _raise_on_negative(xs, ys, seeds):
    if np.any(xs[:, 0] < 0):
        raise RuntimeError("simulated crash")
    return xs[:, 0]


@pytest.fixture
def workers(tmp_path):
    """A router and two worker processes on a private loopback endpoint."""
    sup = Supervisor(free_loopback_endpoint(), tmp_path / "logs")
    sup.start("router", ["router", "--listen", sup.endpoint])
    for i in range(2):
        sup.start(f"worker{i}", ["risk", "worker", "--instance", f"w{i}", "--connect", sup.endpoint])
    yield sup
    sup.stop()


@pytest.mark.e2e
@pytest.mark.slow
def test_killing_a_worker_mid_campaign_loses_nothing(tmp_path, workers):
    text = config_text("bench/four-branch-2ms", workers=2)
    store = Store(tmp_path / "s.sqlite")
    _, reference = run_local(Store(tmp_path / "ref.sqlite"), config_text("analytic/four-branch"))
    cid = store.create_campaign(text)
    with Bus(BusConfig(connect=(workers.endpoint,))) as bus:
        pool = BusPool(bus, batch_size=25)
        pool.wait_for(2, timeout=30)

        def kill_when_busy():
            """Kill worker 0 once 300 evaluations are stored and some are its own (a loaded machine can start it late)."""
            deadline = time.monotonic() + 60.0
            while time.monotonic() < deadline:
                ev = store.evaluations(cid)
                if len(ev["idx"]) >= 300 and "w0" in set(ev["worker"]):
                    break
                time.sleep(0.02)
            workers.procs["worker0"].kill()

        killer = threading.Thread(target=kill_when_busy)
        killer.start()
        result = Campaign(store, cid, parse_config(text), pool, show_progress=False).run()
        killer.join()
        pool.close()
    ev = store.evaluations(cid)
    assert workers.procs["worker0"].poll() is not None
    assert np.array_equal(ev["idx"], np.arange(result["n_evaluations"]))  # each index exactly once
    assert set(ev["worker"]) == {"w0", "w1"} and (ev["worker"][-100:] == "w1").all()
    assert result["probability"] == reference["probability"]


def started_campaign(args: list[str], store_path, n: int, **popen) -> tuple[subprocess.Popen, str, Store]:
    """`kpam risk ARGS --no-progress` started, once it has stored ``n`` evaluations (or after 60 s): the process,
    its campaign id and the store."""
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "risk", *args, "--no-progress", "--store", str(store_path)],
                            stdout=subprocess.PIPE, text=True, **popen)
    cid = proc.stdout.readline().split("campaign ")[1].split()[0]
    store = Store(store_path)
    deadline = time.monotonic() + 60
    while len(store.evaluations(cid)["idx"]) < n and time.monotonic() < deadline:
        time.sleep(0.05)
    return proc, cid, store


@pytest.mark.e2e
@pytest.mark.slow
def test_a_killed_campaign_resumes_to_the_bit_identical_result(tmp_path):
    text = config_text("bench/four-branch-2ms", workers=2)
    (tmp_path / "c.toml").write_text(text)
    store_path = tmp_path / "s.sqlite"
    cmd = [sys.executable, "-m", "services.cli", "risk"]
    first, cid, store = started_campaign(["run", str(tmp_path / "c.toml"), "--spawn"], store_path, 400, cwd=tmp_path)
    first.send_signal(signal.SIGKILL)
    first.wait()
    interrupted_at = len(store.evaluations(cid)["idx"])
    assert 400 <= interrupted_at and store.campaign(cid).state == "interrupted"  # its process is gone
    listed = subprocess.run([*cmd, "list", "--store", str(store_path)], capture_output=True, text=True, cwd=tmp_path)
    assert f"{cid}  interrupted" in listed.stdout
    second = subprocess.run([*cmd, "resume", cid, "--spawn", "--no-progress", "--store", str(store_path)],
                            capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert second.returncode == 0, second.stdout + second.stderr
    assert f"reused {interrupted_at} stored evaluations" in second.stdout
    _, uninterrupted = run_local(Store(tmp_path / "ref.sqlite"), config_text("analytic/four-branch"))
    resumed = store.campaign(cid).result
    assert resumed["probability"] == uninterrupted["probability"]
    assert resumed["levels"] == uninterrupted["levels"] and resumed["n_evaluations"] == uninterrupted["n_evaluations"]


def test_a_stop_ends_a_campaign_once_the_replies_in_hand_are_stored_and_a_resume_finishes_it_bit_identically(tmp_path):
    text = config_text()
    store = Store(tmp_path / "s.sqlite")
    cid = store.create_campaign(text)

    def stored() -> int:
        return len(store.evaluations(cid)["idx"])

    with pytest.raises(CampaignStopped):
        Campaign(store, cid, parse_config(text), LocalPool(25), show_progress=False, stop=lambda: stored() >= 60).run()
    assert stored() == 75 and store.campaign(cid).status == "interrupted"  # the sub-batch of 25 that passed 60, whole
    resumed = Campaign(store, cid, parse_config(text), LocalPool(25), show_progress=False)
    assert resumed.run()["probability"] == run_local(Store(tmp_path / "ref.sqlite"), text)[1]["probability"]
    assert resumed.reused == 75


@pytest.mark.e2e
def test_ctrl_c_stops_a_campaign_with_how_to_resume_it_and_no_traceback(tmp_path):
    # 2 ms an evaluation, 100,000 of them: still running when interrupted
    (tmp_path / "c.toml").write_text('scenario = "bench/four-branch-2ms"\nalgorithm = "naive"\nseed = 1\nbudget = 100000\nworkers = 1\n')
    store_path = tmp_path / "s.sqlite"
    run, cid, store = started_campaign(["run", str(tmp_path / "c.toml"), "--in-process"], store_path, 100, stderr=subprocess.PIPE,
                                       env={**os.environ, "PYTHONFAULTHANDLER": "1"})
    run.send_signal(signal.SIGINT)
    try:
        _, err = run.communicate(timeout=30)
    except subprocess.TimeoutExpired:  # where it hangs: faulthandler dumps every thread on SIGABRT
        run.send_signal(signal.SIGABRT)
        pytest.fail(f"still running 30 s after SIGINT:\n{run.communicate(timeout=10)[1][-4000:]}")
    n = len(store.evaluations(cid)["idx"])
    assert run.returncode == 130 and "Traceback" not in err, err
    assert f"campaign {cid} keeps its {n:,} stored evaluations: `kpam risk resume {cid}`" in err and n >= 100


def test_the_report_lists_every_evaluation_as_a_json_line(tmp_path):
    store = Store(tmp_path / "s.sqlite")
    cid, _ = run_local(store, 'scenario = "analytic/four-branch"\nalgorithm = "naive"\nseed = 2\nbudget = 40\nworkers = 1\n')
    write_report(store, cid, tmp_path / "report")
    lines = [json.loads(line) for line in (tmp_path / "report" / "evaluations.jsonl").read_text().splitlines()]
    stored = store.evaluations(cid)
    assert [line["index"] for line in lines] == stored["idx"].tolist() == list(range(40))
    assert [line["risk"] for line in lines] == stored["risk"].tolist() and all(line["detail"] is None for line in lines)


def test_a_store_made_before_the_code_column_reads_its_evaluations_as_of_unknown_code(tmp_path):
    with sqlite3.connect(tmp_path / "old.sqlite") as db:
        db.executescript("CREATE TABLE evaluations (campaign TEXT NOT NULL, idx INTEGER NOT NULL, seed INTEGER NOT NULL, "
                         "x BLOB NOT NULL, y INTEGER NOT NULL, risk REAL, nan INTEGER NOT NULL, worker TEXT NOT NULL, "
                         "time REAL NOT NULL, PRIMARY KEY (campaign, idx));")
        db.execute("INSERT INTO evaluations VALUES ('c', 0, 7, ?, 1, 0.5, 0, 'w', 1.0)", (np.zeros(2).tobytes(),))
    store = Store(tmp_path / "old.sqlite")
    store.insert("c", np.array([1]), np.array([8]), np.zeros((1, 2)), np.array([2]), np.array([0.25]), "w", code="abc1234")
    ev = store.evaluations("c")
    assert ev["code"] == [None, "abc1234"] and ev["risk"].tolist() == [0.5, 0.25] and ev["detail"] == [None, None]


def test_an_imported_report_resumes_in_another_store_to_the_same_result(tmp_path):
    text = 'scenario = "analytic/four-branch"\nalgorithm = "naive"\nseed = 3\nbudget = 60\nworkers = 1\nbatch_size = 7\n'
    here = Store(tmp_path / "here.sqlite")
    cid, reference = run_local(here, text)
    write_report(here, cid, tmp_path / "report")
    jsonl = tmp_path / "report" / "evaluations.jsonl"
    lines = [json.loads(line) for line in jsonl.read_text().splitlines()[:25]]  # as if it stopped after 25
    assert {line["code"] for line in lines} == {code_commit()}  # the evaluating checkout's, with every evaluation
    jsonl.write_text("".join(json.dumps({**line, "code": "abc1234"}) + "\n" for line in lines))  # as if made elsewhere
    there = Store(tmp_path / "there.sqlite")
    assert import_report(there, tmp_path / "report") == (cid, 25)
    assert there.campaign(cid).state == "interrupted" and there.campaign(cid).config == text
    campaign = Campaign(there, cid, parse_config(text), LocalPool(7), show_progress=False)
    assert campaign.run()["probability"] == reference["probability"] and campaign.reused == 25
    a, b = here.evaluations(cid), there.evaluations(cid)
    assert np.array_equal(a["idx"], b["idx"]) and np.array_equal(a["seed"], b["seed"]) and np.array_equal(a["risk"], b["risk"])
    assert np.array_equal(a["time"][:25], b["time"][:25])  # when each was first stored travels with it
    assert b["code"] == ["abc1234"] * 25 + [code_commit()] * 35  # and which code made it
    write_report(there, cid, tmp_path / "resumed")
    assert f"{{'abc1234': 25, '{code_commit()}': 35}} (**mixed**: resumed on other code)" in (tmp_path / "resumed" / "report.md").read_text()
    other = Store(tmp_path / "other.sqlite")
    other.restore_campaign(cid, text + "# edited\n", 0.0)
    with pytest.raises(KeyError, match="another config"):  # never merged into a campaign of another config
        import_report(other, tmp_path / "report")
