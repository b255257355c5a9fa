"""Table 4.2's per-start counts (services.sc_tables.failures_by_start) from a `kpam eval` trials file."""

from __future__ import annotations

import json

from services.sc_tables import failures_by_start


def test_failures_are_counted_by_start_and_the_stood_up_lying_starts_with_those_turned_first(tmp_path):
    rows = [dict(pipeline="kpam/completed", lying=False, success=True), dict(pipeline="kpam/completed", lying=False, success=False),
            dict(pipeline="kpam/completed", lying=True, success=True, regrasped=1, turned=1),
            dict(pipeline="kpam/completed", lying=True, success=False, regrasped=1, turned=0),
            dict(pipeline="kpam/completed", lying=True, success=False, regrasped=0, turned=0),
            dict(pipeline="kpam/none", lying=True, success=False, regrasped=1, turned=1)]  # another pipeline's
    path = tmp_path / "trials.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert failures_by_start(path, "kpam/completed") == {"upright": "1/2", "lying": "2/3", "stood up": "2", "turned": "1"}
