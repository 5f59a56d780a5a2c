"""UPSA's potential: Φ(s) = V(Z(s)) from a solved AMDP, revised as the learner finds new transitions."""

from __future__ import annotations

import numpy as np

from abshape_cli.abstraction.amdp import AMDP, extend
from abshape_cli.abstraction.partition import StateAbstraction
from abshape_cli.abstraction.value_iteration import value_iteration
from abshape_cli.errors import AbshapeError


class AMDPPotential:
    """Φ from a solved AMDP over a uniform partition: UPSA's potential (thesis §4.3).

    With ``revise=True`` every abstract transition the learner makes that the AMDP lacks is added to it,
    and the AMDP is re-solved at the end of the episode: the thesis's re-solve on meeting an unseen
    abstract state (§4.3), applied to every new transition (its future work, §6.4.1). A new transition's
    reward is the ground reward accumulated over it (``mean-return``) or −1 (``step-penalty``).

    Φ(s) = ``scale``·V(Z(s)): 1 is the thesis's potential; :func:`potential_scale` gives the factor of a rule.
    """

    def __init__(self, partition: StateAbstraction, amdp: AMDP, values: np.ndarray, *, gamma: float,
                 reward_mode: str, unseen: str, tol: float, revise: bool, scale: float = 1.0):
        self.partition, self.amdp, self.scale = partition, amdp, scale
        self.values = (scale * values).tolist()  # list indexing is faster than numpy scalar indexing
        self.gamma, self.reward_mode, self.unseen, self.tol, self.revise = gamma, reward_mode, unseen, tol, revise
        self.grid: tuple[int, ...] | None = getattr(partition, "bins", None)  # unseen="nearest" fills over it
        self._known = set(zip(amdp.src.tolist(), amdp.dst.tolist()))
        self._pending: dict[tuple[int, int], float] = {}
        self.revisions = 0

    def abstract_state(self, obs) -> int:
        return self.partition.index(obs)

    def summary(self) -> dict:
        """What the revision did over a training run, for the stage's summary."""
        return {"revisions": self.revisions, "abstract_transitions_after": int(len(self.amdp.src)),
                "potential_scale": self.scale}

    def value(self, z: int) -> float:
        return self.values[z]

    def observe(self, z: int, z_next: int, reward: float, steps: int, terminated: bool) -> None:
        if self.revise and z_next != z and (z, z_next) not in self._known:
            self._pending.setdefault((z, z_next), reward if self.reward_mode == "mean-return" else -1.0)

    def end_episode(self) -> None:
        if not self._pending:
            return
        pairs = np.array(list(self._pending), dtype=np.int64)
        self.amdp = extend(self.amdp, pairs[:, 0], pairs[:, 1], np.array(list(self._pending.values())))
        self._known.update(self._pending)
        self._pending.clear()
        solved = value_iteration(self.amdp, self.gamma, tol=self.tol, unseen=self.unseen, grid=self.grid)
        self.values = (self.scale * solved.values).tolist()
        self.revisions += 1


def potential_scale(amdp: AMDP, rule: str) -> float:
    """The factor c of Φ = c·V under ``shaping.scale = rule``: 1 for ``value`` (the thesis); for ``auto``
    the ground reward one unit of the AMDP's reward stands for (:attr:`AMDP.reward_unit`), so that Φ
    estimates ground returns (docs/upsa.md: Φ is the shaped learner's initial Q, Wiewiora 2003)."""
    if rule == "value":
        return 1.0
    if not np.isfinite(amdp.reward_unit):
        raise AbshapeError("this AMDP was stored before its reward unit was recorded, which shaping.scale=auto "
                           "needs; rebuild it (train without --amdp/--solve, or build-amdp --force)")
    return amdp.reward_unit
