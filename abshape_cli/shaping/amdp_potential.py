"""UPSA's potential: Φ(s) = V(Z(s)) from a solved AMDP, revised as the learner finds new transitions."""

from __future__ import annotations

import numpy as np

from abshape_cli.abstraction.amdp import AMDP, extend
from abshape_cli.abstraction.partition import StateAbstraction
from abshape_cli.abstraction.value_iteration import value_iteration


class AMDPPotential:
    """Φ from a solved AMDP over a uniform partition: UPSA's potential (thesis §4.3).

    With ``revise=True`` every abstract transition the learner makes that the AMDP lacks is added to it,
    and the AMDP is re-solved at the end of the episode: the thesis's re-solve on meeting an unseen
    abstract state (§4.3), applied to every new transition (its future work, §6.4.1). A new transition's
    reward is the ground reward accumulated over it (``mean-return``) or −1 (``step-penalty``).
    """

    def __init__(self, partition: StateAbstraction, amdp: AMDP, values: np.ndarray, *, gamma: float,
                 reward_mode: str, unseen: str, tol: float, revise: bool):
        self.partition, self.amdp = partition, amdp
        self.values = values.tolist()  # list indexing is faster than numpy scalar indexing
        self.gamma, self.reward_mode, self.unseen, self.tol, self.revise = gamma, reward_mode, unseen, tol, revise
        self._known = set(zip(amdp.src.tolist(), amdp.dst.tolist()))
        self._pending: dict[tuple[int, int], float] = {}
        self.revisions = 0

    def abstract_state(self, obs) -> int:
        return self.partition.index(obs)

    def summary(self) -> dict:
        """What the revision did over a training run, for the stage's summary."""
        return {"revisions": self.revisions, "abstract_transitions_after": int(len(self.amdp.src))}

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
        self.values = value_iteration(self.amdp, self.gamma, tol=self.tol, unseen=self.unseen).values.tolist()
        self.revisions += 1
