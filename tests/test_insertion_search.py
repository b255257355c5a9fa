"""The guarded insertion's search (services.episodes.pick_place._insert) against a scripted episode: what it
tries, where it backs off to, and when it stops."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from common.geometry import make_X
from common.messages import ExecStatus
from services.episodes.pick_place import SEARCH_BACKOFF, _insert
from services.episodes.toolkit import EpisodeFailed

X_PLACE = make_X(p=[0.5, 0.3, 0.2])
BACK_W = np.array([0.0, 0.1, 0.0])  # the approach is 10 cm along +y
OFFSETS_W = [np.zeros(3), np.array([0.004, 0.0, 0.0]), np.array([-0.004, 0.0, 0.0])]
PROBE_W = np.array([0.0, 0.0, -0.015])


class ScriptedEpisode:
    """Guarded moves end as scripted: ("contact", short_of_goal [m]), ("done",) or ("unreachable",) for a line,
    "contact" / "free" / "unreachable" for a probe."""

    def __init__(self, lines, probes):
        self.lines, self.probes = list(lines), list(probes)
        self.task = SimpleNamespace(episode=SimpleNamespace(insertion=SimpleNamespace(force=1.0)))
        self.guarded_goals, self.moves = [], []

    def guarded(self, X_WG, axis_W, force, phase):
        self.guarded_goals.append((phase, X_WG[:3, 3].copy(), axis_W))
        if phase == "place":
            kind, *short = self.lines.pop(0)
            if kind == "unreachable":
                raise EpisodeFailed("planning", "place: unreachable")
            stop = X_WG.copy()
            stop[:3, 3] += (short[0] if short else 0.0) * BACK_W / np.linalg.norm(BACK_W)
            return SimpleNamespace(status=ExecStatus.CONTACT if kind == "contact" else ExecStatus.DONE, state=SimpleNamespace(X_WG=stop))
        outcome = self.probes.pop(0)
        if outcome == "unreachable":
            raise EpisodeFailed("planning", "engagement probe: unreachable")
        return SimpleNamespace(status=ExecStatus.CONTACT if outcome == "contact" else ExecStatus.DONE,
                               state=SimpleNamespace(X_WG=X_WG.copy()))

    def move(self, X_WG, kind, phase, category, speed=0.5):
        self.moves.append(X_WG[:3, 3].copy())
        return SimpleNamespace(status=ExecStatus.DONE, state=SimpleNamespace(X_WG=X_WG.copy()))  # as the episode's move


def test_a_blocked_line_backs_off_from_the_contact_onto_the_next_offset():
    ep = ScriptedEpisode(lines=[("contact", 0.04), ("done",)], probes=["contact"])
    X = _insert(ep, X_PLACE, BACK_W, OFFSETS_W, PROBE_W)
    np.testing.assert_allclose(X[:3, 3], X_PLACE[:3, 3] + OFFSETS_W[1] + PROBE_W)  # where the probe met the fixture
    np.testing.assert_allclose(ep.moves[0], X_PLACE[:3, 3] + OFFSETS_W[1] + [0.0, 0.04 + SEARCH_BACKOFF, 0.0])
    phases = [g[0] for g in ep.guarded_goals]
    assert phases == ["place", "place", "engagement probe"]
    np.testing.assert_allclose(ep.guarded_goals[0][2], [0.0, -1.0, 0.0])  # the line's guard is along the insertion


def test_a_line_that_passes_beside_is_a_miss_and_goes_back_the_whole_way():
    ep = ScriptedEpisode(lines=[("done",), ("done",)], probes=["free", "contact"])
    _insert(ep, X_PLACE, BACK_W, OFFSETS_W, PROBE_W)
    np.testing.assert_allclose(ep.moves[0], X_PLACE[:3, 3] + OFFSETS_W[1] + BACK_W)


def test_every_offset_blocked_or_missed_is_an_execution_failure_that_counts_them():
    ep = ScriptedEpisode(lines=[("contact", 0.03), ("done",), ("contact", 0.03)], probes=["free"])
    with pytest.raises(EpisodeFailed) as exc:
        _insert(ep, X_PLACE, BACK_W, OFFSETS_W, PROBE_W)
    assert exc.value.category == "execution" and "2 blocked, 1 passed beside" in exc.value.reason
    assert len(ep.moves) == 2  # no back-off after the last try


def test_a_probe_without_a_straight_path_releases_where_the_line_arrived():
    ep = ScriptedEpisode(lines=[("done",)], probes=["unreachable"])
    X = _insert(ep, X_PLACE, BACK_W, OFFSETS_W, PROBE_W)
    np.testing.assert_allclose(X, X_PLACE)



def test_an_offset_without_a_straight_path_is_skipped():
    ep = ScriptedEpisode(lines=[("unreachable",), ("done",)], probes=["contact"])
    X = _insert(ep, X_PLACE, BACK_W, OFFSETS_W, PROBE_W)
    np.testing.assert_allclose(X[:3, 3], X_PLACE[:3, 3] + OFFSETS_W[1] + PROBE_W)
    assert ep.moves == []  # still at the approach: the next line starts there


def test_every_offset_unreachable_is_a_planning_failure():
    ep = ScriptedEpisode(lines=[("unreachable",)] * 3, probes=[])
    with pytest.raises(EpisodeFailed) as exc:
        _insert(ep, X_PLACE, BACK_W, OFFSETS_W, PROBE_W)
    assert exc.value.category == "planning" and "3 unreachable" in exc.value.reason
