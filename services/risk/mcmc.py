"""Metropolis–Hastings moves that leave p_x(x) p_y(y) 1(r(x, y) > level) invariant
(thesis alg. 1 and 5), for many chains stepped in lockstep.

The level set is open (r > level) because splitting places each level at a particle's
risk; for a continuous risk this is the thesis's 1(r >= r_i).

Each step picks, per chain, an X move or a Y move at random (probability
`y_move_probability` for Y), the random switching of thesis sec. 7.4.1. A mixture of
kernels that each satisfy detailed balance with fixed mixing weights does too.

X move: a candidate from a kernel reversible for p_x itself (`Prior.propose_move`), so the
level-set indicator is the only acceptance test and no move is rejected for the prior's sake:
for a Gaussian, conditional sampling (Papaioannou et al. 2015), v = rho u + sigma N(0, 1) in
standard coordinates with rho = sqrt(1 - sigma^2); for a box, a Gaussian random walk folded
back at the faces. (Conditional sampling through the box's isoprobabilistic map to N(0, 1)
shrinks the steps near the faces, where corner-seeking risks fail: the digits failure search
at rho = 0.3, threshold 8, found 9.6 failing images against 16.4 with the folded walk.)

Y move: y' ~ q(. | y), pre-accepted with probability min(1, q(y | y') / q(y' | y)) (the
uniform p_y cancels), then accepted only if r(x, y') > level.

A candidate that is pre-rejected, or identical to the current state, is not evaluated:
the chain stays where it is, which is the outcome evaluation would give anyway.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.risk.empirical import YProposal
from services.risk.priors import Prior


@dataclass(frozen=True, eq=False)
class Candidates:
    """Proposed next states for a batch of chains."""

    xs: np.ndarray  # (n, d)
    ys: np.ndarray  # (n,)
    needs_evaluation: np.ndarray  # (n,) bool: the candidate differs from the current state
    is_x_move: np.ndarray  # (n,) bool


@dataclass(frozen=True, eq=False)
class LevelSetSampler:
    """Proposal and acceptance for chains on p_x(x) p_y(y) 1(r(x, y) > level)."""

    x_prior: Prior | None
    y_proposal: YProposal | None
    y_move_probability: float = 0.5

    def __post_init__(self) -> None:
        if not 0.0 <= self.y_move_probability <= 1.0:
            raise ValueError(f"y_move_probability must be in [0, 1], got {self.y_move_probability}")
        if self.x_prior is None and self.y_proposal is None:
            raise ValueError("x_prior and y_proposal cannot both be None: nothing would move")

    def _x_move_mask(self, rng: np.random.Generator, n: int) -> np.ndarray:
        draws = rng.random(n)
        if self.y_proposal is None:
            return np.ones(n, dtype=bool)
        if self.x_prior is None:
            return np.zeros(n, dtype=bool)
        return draws >= self.y_move_probability

    def propose(self, rng: np.random.Generator, xs: np.ndarray, ys: np.ndarray, x_step_std: np.ndarray) -> Candidates:
        """Candidates for chains at (xs, ys); x_step_std (d,) in (0, 1] is each coordinate's step
        in the prior's standardized unit."""
        n = len(ys)
        is_x_move = self._x_move_mask(rng, n)
        new_xs, new_ys = xs.copy(), ys.copy()
        changed = np.zeros(n, dtype=bool)
        if self.x_prior is not None:
            if np.any(~(x_step_std > 0) | (x_step_std > 1)):
                raise ValueError(f"x_step_std must lie in (0, 1], got {x_step_std}")
            new_xs[is_x_move] = self.x_prior.propose_move(rng, xs, x_step_std)[is_x_move]
            changed |= is_x_move
        if self.y_proposal is not None:
            proposed = self.y_proposal.propose(rng, ys)
            pre_accept = np.log(rng.random(n)) < self.y_proposal.log_ratio(proposed, ys)
            move_y = ~is_x_move & pre_accept & (proposed != ys)
            new_ys = np.where(move_y, proposed, ys)
            changed |= move_y
        return Candidates(new_xs, new_ys, changed, is_x_move)

    @staticmethod
    def accept(
        xs: np.ndarray,
        ys: np.ndarray,
        risks: np.ndarray,
        candidates: Candidates,
        candidate_risks: np.ndarray,
        level: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Next states. candidate_risks holds the risks of the candidates that needed evaluation,
        in order. Returns (xs, ys, risks, moved)."""
        moved = np.zeros(len(ys), dtype=bool)
        moved[candidates.needs_evaluation] = candidate_risks > level
        all_risks = risks.copy()
        all_risks[candidates.needs_evaluation] = candidate_risks
        return (
            np.where(moved[:, None], candidates.xs, xs),
            np.where(moved, candidates.ys, ys),
            np.where(moved, all_risks, risks),
            moved,
        )
