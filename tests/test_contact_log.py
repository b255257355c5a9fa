"""The simulator's contact log (truth for scoring) and the scorer's reading of it: which contacts in a move the
pipeline claims collision-free are collisions."""

from __future__ import annotations

import mujoco
import pytest

from common.errors import ErrorCode, KpamError
from common.messages import MAX_CONTACT_SPANS, ContactSpan, WorldTruth
from services.episodes.scoring import Scorer
from services.simulator.contact_log import ContactLog

# a two-link "robot" on a slide above a table, and a ball that drops on the table
MJCF = """
<mujoco>
  <option timestep="0.002"/>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1"/>
    <body name="table" pos="0 0 0.12"><geom type="box" size="0.3 0.3 0.1"/></body>
    <body name="arm_base" pos="0.1 0 0.5">
      <joint name="slide" type="slide" axis="0 0 1" range="-0.5 0.5"/>
      <geom type="capsule" fromto="0 0 0 0 0 0.1" size="0.02"/>
      <body name="arm_tip" pos="0 0 0"><geom type="sphere" size="0.025"/></body>
    </body>
    <body name="ball" pos="-0.1 0 0.3"><freejoint/><geom type="sphere" size="0.03"/></body>
  </worldbody>
  <actuator><position joint="slide" kp="300" kv="30"/></actuator>
</mujoco>
"""


def _run(log: ContactLog, m, d, seconds: float, ctrl: float) -> None:
    d.ctrl[0] = ctrl
    for _ in range(round(seconds / m.opt.timestep)):
        mujoco.mj_step(m, d)
        log.update(d)


def test_spans_open_extend_and_close_and_the_robots_own_contacts_are_not_logged():
    m = mujoco.MjModel.from_xml_string(MJCF)
    d = mujoco.MjData(m)
    log = ContactLog(m, "arm_base", {"ball"})
    assert log.names[:2] == ["world", "table"] and "robot/arm_base" in log.names and "robot/arm_tip" in log.names
    _run(log, m, d, 0.5, 0.0)  # the ball lands and rests; the arm holds above the table (its links touch each other)
    spans = log.spans()
    assert [(s.a, s.b) for s in spans] == [("table", "ball")] and 0.0 < spans[0].t_start < 0.2
    assert spans[0].t_end == pytest.approx(d.time) and spans[0].depth_max > 0.0
    _run(log, m, d, 0.5, -0.3)  # down onto the table, then up again
    _run(log, m, d, 0.5, 0.0)
    hits = [s for s in log.spans() if s.a.startswith("robot/") or s.b.startswith("robot/")]
    assert hits and all({s.a, s.b} & {"table"} for s in hits)
    assert all(0.5 < s.t_start < s.t_end < 1.1 for s in hits)  # closed when the arm left the table
    assert log.dropped == 0


def test_a_full_log_counts_what_it_drops_and_the_truth_refuses_more_spans_than_it_may_carry():
    m = mujoco.MjModel.from_xml_string(MJCF)
    d = mujoco.MjData(m)
    log = ContactLog(m, "arm_base", {"ball"})
    log._spans = [[1, 2, 0.0, 0.0, 0.0]] * MAX_CONTACT_SPANS
    _run(log, m, d, 0.5, 0.0)
    assert len(log.spans()) == MAX_CONTACT_SPANS and log.dropped == 1  # the ball's one resting contact, counted once
    with pytest.raises(KpamError) as err:
        WorldTruth("w", 0.0, {}, [ContactSpan("a", "b", 0.0, 1.0)] * (MAX_CONTACT_SPANS + 1))
    assert err.value.code is ErrorCode.OVERSIZE


def _collisions(spans: list[tuple], moves: list[dict]) -> list[tuple]:
    truth = WorldTruth("w", 20.0, {}, [ContactSpan(a, b, t0, t1, 0.001) for a, b, t0, t1 in spans])
    scorer = Scorer(None, "w", None, "mug")
    return [(c["what"], c["a"], c["b"]) for c in scorer.collisions(truth, moves)]


def test_the_scorer_counts_new_contacts_and_robot_contacts_in_claimed_moves_and_not_the_carried_grasp():
    pre, transfer = {"what": "pre-grasp", "t_start": 5.0, "t_end": 7.0}, {"what": "transfer", "t_start": 10.0, "t_end": 14.0}
    spans = [("table", "mug", 0.1, 9.0),  # resting before the pick: not a collision
             ("robot/wsg_finger_left", "mug", 8.0, 15.0),  # the grasp, carried through the transfer
             ("mug", "shelf", 12.0, 12.5),  # the carried mug hits the shelf
             ("robot/iiwa_link_5", "rack", 3.0, 5.5)]  # a link already touching the rack as the pre-grasp starts
    assert _collisions(spans, [pre, transfer]) == [("pre-grasp", "robot/iiwa_link_5", "rack"), ("transfer", "mug", "shelf")]
    nudged = [("table", "mug", 0.1, 9.0), ("robot/wsg_finger_right", "mug", 6.5, 6.6)]  # fingers hit the mug on the way
    assert _collisions(nudged, [pre]) == [("pre-grasp", "robot/wsg_finger_right", "mug")]
    assert _collisions(spans, []) == [] and _collisions([("mug", "shelf", 15.0, 16.0)], [transfer]) == []


def test_on_the_place_line_the_object_may_touch_only_where_the_task_sets_it_down():
    place = {"what": "place", "t_start": 20.0, "t_end": 21.0}
    spans = [("robot/wsg_finger_left", "mug", 8.0, 22.0), ("bin_floor", "mug", 20.9, 22.0), ("bin_wall_px", "mug", 20.5, 20.6),
             ("bin_wall_ny", "robot/wsg_base", 20.7, 20.8)]
    floor = {**place, "place_contacts": ["bin_floor"]}
    assert _collisions(spans, [floor]) == [("place", "bin_wall_px", "mug"), ("place", "bin_wall_ny", "robot/wsg_base")]
    assert ("place", "bin_floor", "mug") in _collisions(spans, [place])  # a task without place_contacts
    assert ("transfer", "bin_floor", "mug") in _collisions(spans, [{**floor, "what": "transfer"}])
