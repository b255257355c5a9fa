"""Two stored campaigns of the same samples, index by index: over the indices both hold, whether each rollout gave
the same risk, outcome, failure category, reason and simulated time (a rollout is a function of its campaign seed and
index, whatever process, interruption or service placement ran it), and both failure counts.

    python -m bench.risk_same_rollouts 20261222-061242-9668df ID   # ID: services/risk/campaigns/pipeline-shelf-conditional-1k-local.toml's
"""

from __future__ import annotations

import argparse

import numpy as np

from bench.report import write
from services.risk.campaign_config import parse_config
from services.risk.scenarios import make_scenario
from services.risk.service import DEFAULT_STORE
from services.risk.store import REPLAYED_DETAILS, Store, replay_differences


def main(first: str, second: str, store_path: str) -> None:
    store = Store(store_path)
    configs = [parse_config(store.campaign(c).config, c) for c in (first, second)]
    threshold = make_scenario(configs[0].scenario).threshold
    a, b = store.evaluations(first), store.evaluations(second)
    common = np.intersect1d(a["idx"], b["idx"])
    ia, ib = np.searchsorted(a["idx"], common), np.searchsorted(b["idx"], common)
    same_input = np.array_equal(a["x"][ia], b["x"][ib]) and np.array_equal(a["y"][ia], b["y"][ib]) and np.array_equal(a["seed"][ia], b["seed"][ib])
    differs = [replay_differences(a["risk"][i], a["detail"][i], b["risk"][j], b["detail"][j]) for i, j in zip(ia, ib)]
    risk_differs = np.array(["risk" in d for d in differs], bool)
    detail_differs = np.array([bool(set(d) - {"risk"}) for d in differs], bool)
    fails = [int((np.nan_to_num(ev["risk"][at], nan=np.inf) >= threshold).sum()) for ev, at in ((a, ia), (b, ib))]
    body = (f"| | {first} | {second} |\n|---|---|---|\n"
            f"| scenario, seed, services | `{configs[0].scenario}`, {configs[0].seed}, {configs[0].services} | "
            f"`{configs[1].scenario}`, {configs[1].seed}, {configs[1].services} |\n"
            f"| failures over the {len(common):,} common indices | {fails[0]} | {fails[1]} |\n\n"
            f"Same (x, y, rollout seed) at every common index: **{same_input}**. Rollouts whose risk differs: "
            f"**{int(risk_differs.sum())}**; whose {', '.join(REPLAYED_DETAILS)} differ: **{int(detail_differs.sum())}** "
            f"(first: {(common[risk_differs | detail_differs][:5]).tolist()}).\n")
    write(f"risk_same_rollouts_{first}_{second}", "Risk: two campaigns of the same samples, rollout by rollout", body)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("first")
    parser.add_argument("second")
    parser.add_argument("--store", default=str(DEFAULT_STORE), help=f"the risk store (default {DEFAULT_STORE})")
    args = parser.parse_args()
    main(args.first, args.second, args.store)
