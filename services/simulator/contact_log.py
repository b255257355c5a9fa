"""The world's log of contacts, for the truth only (scoring: did a motion the pipeline claimed free collide?).

After every control target, each contact of a robot link with something not the robot, and of an object
with anything, extends its open span or opens one: (a, b, t_start, t_end, deepest penetration). A robot
link is named ``robot/<body>``, an object by its own name (its top body's), a fixture part by its geom's name
(``bin_floor``, ``rack_post``; an unnamed geom by its fixture's name), the world body's own geoms "world". The first MAX_CONTACT_SPANS spans are kept; the later ones are counted in ``dropped``.
"""

from __future__ import annotations

import mujoco
import numpy as np

from common.messages import MAX_CONTACT_SPANS, ROBOT_BODY_PREFIX, ContactSpan


class ContactLog:
    def __init__(self, model: mujoco.MjModel, robot_body: str, object_names: set[str]):
        robot_root = model.body_rootid[model.body(robot_body).id]
        names: list[str] = []
        owner_of_geom = np.empty(model.ngeom, dtype=int)
        for g in range(model.ngeom):
            body = int(model.geom_bodyid[g])
            root = int(model.body_rootid[body])
            top = model.body(root).name
            if body == 0:
                name = "world"
            elif root == robot_root:
                name = ROBOT_BODY_PREFIX + model.body(body).name
            else:
                name = top if top in object_names or not model.geom(g).name else model.geom(g).name
            if name not in names:
                names.append(name)
            owner_of_geom[g] = names.index(name)
        self.names = names
        self._owner = owner_of_geom
        robot = np.array([n.startswith(ROBOT_BODY_PREFIX) for n in names])
        obj = np.array([n in object_names for n in names])
        # pairs logged: an object with anything, a robot link with anything not the robot
        self._logged = (obj[:, None] | obj[None, :] | (robot[:, None] ^ robot[None, :])).tolist()
        self._spans: list[list] = []  # [a, b, t_start, t_end, depth] with a, b indices into names
        self._open: dict[tuple[int, int], int] = {}  # pair -> its span's index (-1: not kept, the log was full)
        self.dropped = 0

    def update(self, data: mujoco.MjData) -> None:
        """Extend or open the spans of the contacts now; close those that ended."""
        n = data.ncon
        if not n and not self._open:
            return
        current: dict[tuple[int, int], float] = {}
        if n:
            pairs = self._owner[data.contact.geom[:n]].tolist()
            for (a, b), dist in zip(pairs, data.contact.dist[:n].tolist()):
                if a != b and self._logged[a][b]:
                    key = (a, b) if a < b else (b, a)
                    current[key] = max(current.get(key, 0.0), -dist)
        for key in [k for k in self._open if k not in current]:
            del self._open[key]
        t = float(data.time)
        for key, depth in current.items():
            i = self._open.get(key)
            if i is None:
                if len(self._spans) >= MAX_CONTACT_SPANS:
                    self.dropped += 1
                    self._open[key] = -1
                    continue
                self._open[key] = len(self._spans)
                self._spans.append([key[0], key[1], t, t, depth])
            elif i >= 0:
                span = self._spans[i]
                span[3], span[4] = t, max(span[4], depth)

    def spans(self) -> list[ContactSpan]:
        return [ContactSpan(self.names[a], self.names[b], t0, t1, round(depth, 6)) for a, b, t0, t1, depth in self._spans]
