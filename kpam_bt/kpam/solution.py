"""The kPAM solver's result, in a module light enough for tree ports (no proxsuite, no Pinocchio).

`kpam_bt.kpam.solver` re-exports `KpamSolution`; skills type their ``kpam_solution`` and
``action`` ports with it, so ``kpam-bt show`` can build and check a tree without loading the solver.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class KpamSolution:
    """The action and how well it meets the spec.

    `T_action` is a 4x4 world-frame transform (the object's keypoints p_W move to T_action p_W);
    `cost` is the spec's cost (preferences excluded); `residuals` maps each term's place in the
    spec (``costs[0]``, ``constraints[1]``) to its cost (costs) or its violation (constraints);
    `max_violation` [m or rad] is the largest constraint violation; `conflicting` describes the
    constraints an infeasible spec cannot meet together.
    """

    T_action: np.ndarray
    cost: float
    residuals: dict[str, float]
    max_violation: float
    iterations: int
    status: str  # 'optimal' | 'infeasible' | 'max_iterations'
    solve_time_s: float
    conflicting: tuple[str, ...] = ()

    @property
    def message(self) -> str:
        if self.status == "infeasible":
            return f"infeasible: {' conflicts with '.join(self.conflicting)}"
        return self.status
