"""`kpam risk report ID`: JSON, Markdown and plots of a stored campaign, and every evaluation as JSON lines."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.stats import norm  # noqa: E402

from services.risk.campaign import threshold_of  # noqa: E402
from services.risk.campaign_config import Algorithm, parse_config  # noqa: E402
from services.risk.scenarios import make_scenario  # noqa: E402
from services.risk.store import Store  # noqa: E402


def write_report(store: Store, campaign_id: str, out_dir: Path) -> list[Path]:
    row = store.campaign(campaign_id)
    config = parse_config(row.config, f"campaign {campaign_id}")
    scenario = make_scenario(config.scenario)
    ev = store.evaluations(campaign_id)
    result = row.result or {"status": row.state}
    out_dir.mkdir(parents=True, exist_ok=True)
    threshold = threshold_of(config, scenario)
    exact = scenario.exact_probability if threshold == scenario.threshold else None  # known at the scenario's threshold only
    failing = ~(ev["risk"] < threshold)  # NaN counts as failing (the NaN policy)
    paths = [_plot_estimate(config, threshold, exact, result, ev, failing, out_dir / "estimate.png")]
    if config.algorithm is Algorithm.SPLITTING and result.get("levels"):
        paths.append(_plot_levels(result, out_dir / "levels.png"))
    if len(ev["idx"]) and ev["x"].shape[1] >= 1:
        paths.append(_plot_failures(ev, failing, out_dir / "failures.png"))
    summary = {
        "campaign": campaign_id, "status": row.state, "created": row.created, "config": row.config, "scenario": scenario.name,
        "exact_probability": exact, "threshold": threshold, "stored_evaluations": int(len(ev["idx"])),
        "nan_evaluations": int(np.isnan(ev["risk"]).sum()), "failing_evaluations": int(failing.sum()),
        "workers": {str(w): int((ev["worker"] == w).sum()) for w in np.unique(ev["worker"])},
        "code": dict(Counter(c or "unknown" for c in ev["code"])), "result": result,
    }
    (out_dir / "report.json").write_text(json.dumps(summary, indent=2))
    (out_dir / "report.md").write_text(_markdown(summary, paths))
    _write_evaluations(ev, out_dir / "evaluations.jsonl")
    return [out_dir / "report.json", out_dir / "report.md", out_dir / "evaluations.jsonl", *paths]


def _write_evaluations(ev: dict, path: Path) -> None:
    """One line per evaluation: index, rollout seed, x, y, risk (null: NaN), worker, when it was stored [s epoch],
    the risk's details and the evaluating checkout's commit (null: unknown)."""
    with open(path, "w") as out:
        for i in range(len(ev["idx"])):
            risk = float(ev["risk"][i])
            out.write(json.dumps({"index": int(ev["idx"][i]), "seed": int(ev["seed"][i]), "x": ev["x"][i].tolist(),
                                  "y": int(ev["y"][i]), "risk": None if np.isnan(risk) else risk,
                                  "worker": str(ev["worker"][i]), "time": float(ev["time"][i]),
                                  "detail": ev["detail"][i], "code": ev["code"][i]}) + "\n")


def import_report(store: Store, folder: Path) -> tuple[str, int]:
    """Put a campaign's report folder (``write_report``: report.json and evaluations.jsonl) back into ``store``
    under its id, so that ``kpam risk resume`` continues it on another machine or checkout: what it stored
    before counts, and its seeds follow from its config and indices as they did. (campaign id, evaluations)."""
    summary = json.loads((folder / "report.json").read_text())
    campaign_id = summary["campaign"]
    parse_config(summary["config"], f"campaign {campaign_id}")  # a config this checkout can run
    with open(folder / "evaluations.jsonl") as lines:
        rows = [json.loads(line) for line in lines if line.strip()]
    store.restore_campaign(campaign_id, summary["config"], float(summary.get("created", rows[0]["time"] if rows else 0.0)))
    if rows:
        store.insert(campaign_id, np.array([r["index"] for r in rows]), [r["seed"] for r in rows],
                     np.array([r["x"] for r in rows], float), np.array([r["y"] for r in rows]),
                     np.array([np.nan if r["risk"] is None else r["risk"] for r in rows], float),
                     [r["worker"] for r in rows], [None if r["detail"] is None else json.dumps(r["detail"]) for r in rows],
                     np.array([r.get("time", 0.0) for r in rows], float), [r.get("code") for r in rows])
    return campaign_id, len(rows)


def _markdown(s: dict, plots: list[Path]) -> str:
    r = s["result"]
    lines = [f"# Risk campaign {s['campaign']}", "", f"- scenario: `{s['scenario']}`", f"- status: {s['status']}",
             f"- stored evaluations: {s['stored_evaluations']:,} (NaN: {s['nan_evaluations']}, failing: {s['failing_evaluations']:,})",
             f"- evaluations per worker: {s['workers']}", f"- evaluations per code commit: {s['code']}"
             + (" (**mixed**: resumed on other code)" if len(s["code"]) > 1 else "")]
    if "probability" in r:
        lines += [f"- **estimate: {r['probability']:.4g}**, 95% CI [{r['ci_low']:.4g}, {r['ci_high']:.4g}] ({r['ci_method']})"]
    if s["exact_probability"] is not None:
        lines += [f"- exact probability: {s['exact_probability']:.4g}"]
    if r.get("levels"):
        lines += ["", "| level | threshold | conditional probability | samples | gamma |", "|---|---|---|---|---|"]
        lines += [f"| {i + 1} | {lv['level']:.4g} | {lv['conditional_probability']:.4g} | {lv['n_samples']} | {lv['gamma']:.3g} |"
                  for i, lv in enumerate(r["levels"])]
    if r.get("visited"):
        lines += ["", f"- distinct failing y: {len(set(r['failures']['ys']))}, y visited: {len(r['visited'])}"]
    lines += ["", "## Config", "", "```toml", s["config"].strip(), "```", ""] + [f"![{p.stem}]({p.name})" for p in plots]
    return "\n".join(lines) + "\n"


def _plot_estimate(config, threshold, exact, result, ev, failing, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(6, 4))
    if config.algorithm is Algorithm.SPLITTING and result.get("levels"):
        levels = result["levels"]
        evals = np.cumsum([lv["n_samples"] for lv in levels])
        est = np.cumprod([lv["conditional_probability"] for lv in levels])
        ax.semilogy(evals, est, "o-", label="P(r > level) after each level (x: N per level)")
        ax.set_ylabel("probability")
    elif config.algorithm is Algorithm.NAIVE and len(failing):
        n = np.arange(1, len(failing) + 1)
        p = np.cumsum(failing) / n
        half = norm.ppf(0.975) * np.sqrt(np.maximum(p * (1 - p), 1e-300) / n)
        ax.plot(n, p, label="running estimate")
        ax.fill_between(n, np.maximum(p - half, 0), p + half, alpha=0.3, label="±1.96 s.e.")
        ax.set_ylabel("probability")
    else:
        seen, distinct = set(), []
        for y, f in zip(ev["y"], failing):
            if f:
                seen.add(int(y))
            distinct.append(len(seen))
        ax.plot(np.arange(1, len(distinct) + 1), distinct, label="distinct failing y")
        ax.set_ylabel("distinct failing y")
    if exact is not None and config.algorithm is not Algorithm.SEARCH:
        ax.axhline(exact, color="k", ls="--", label=f"exact {exact:.3g}")
    ax.set_xlabel("risk evaluations")
    ax.set_title(f"{config.scenario} ({config.algorithm.value}), threshold {threshold:.3g}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_levels(result, path: Path) -> Path:
    levels = result["levels"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(8, 3.5))
    idx = np.arange(1, len(levels) + 1)
    a.plot(idx, [lv["level"] for lv in levels], "o-")
    a.set_xlabel("level")
    a.set_ylabel("risk threshold")
    b.bar(idx, [lv["conditional_probability"] for lv in levels])
    b.set_xlabel("level")
    b.set_ylabel("conditional probability")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_failures(ev, failing, path: Path) -> Path:
    x = ev["x"]
    fig, ax = plt.subplots(figsize=(5, 5))
    second = x[:, 1] if x.shape[1] > 1 else ev["y"]
    ax.scatter(x[~failing, 0], second[~failing], s=3, c="0.7", label="evaluated")
    ax.scatter(x[failing, 0], second[failing], s=6, c="tab:red", label="failing")
    ax.set_xlabel("x[0]")
    ax.set_ylabel("x[1]" if x.shape[1] > 1 else "y index")
    ax.set_title("failure examples")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
