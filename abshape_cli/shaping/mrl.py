"""MultiGrid Reinforcement Learning's potential (Grzes & Kudenko 2008; thesis §2.6.4, §4.4; docs/sources.md: MRL).

A value function V over coarse tiles (a uniform partition, the same construction as UPSA's abstract
states), learned online while the ground learner trains, and used as the potential from the first step.
When the tile changes from z to z' after k ground steps with ground rewards summing to R (the thesis's
abstract reward for MRL, §4.6.4), V is updated by the SMDP-style TD rule

    V(z) ← V(z) + α_v·(R + γ^k·V(z') − V(z)),   with V(z') = 0 when the episode terminated.

Choices the sources leave open (ours): α_v = 0.1; γ the ground learner's; V starts at 0 everywhere; the
γ^k discount for a k-step stay (docs/sources.md: MRL marks it unverified); no update on time-limit truncation
(the stay is cut short, so its sum is not a sample of the tile's return).
"""

from __future__ import annotations

from abshape_cli.abstraction.partition import UniformPartition


class MRLPotential:
    """Φ(s) = V(z(s)), V learned by TD over coarse tiles as the learner moves (a dynamic potential)."""

    def __init__(self, partition: UniformPartition, *, gamma: float, alpha: float = 0.1):
        self.partition, self.gamma, self.alpha = partition, gamma, alpha
        self.values = [0.0] * partition.n_states
        self.updates = 0

    def abstract_state(self, obs) -> int:
        return self.partition.index(obs)

    def summary(self) -> dict:
        """How much the online values learned over a training run, for the stage's summary."""
        return {"td_updates": self.updates}

    def value(self, z: int) -> float:
        return self.values[z]

    def observe(self, z: int, z_next: int, reward: float, steps: int, terminated: bool) -> None:
        # TD target R + γ^k·V(z'), V(z') = 0 at termination (thesis §4.4, docs/sources.md: MRL)
        target = reward + (0.0 if terminated else self.gamma ** steps * self.values[z_next])
        self.values[z] += self.alpha * (target - self.values[z])
        self.updates += 1

    def end_episode(self) -> None:
        """Nothing to do: MRL learns on every tile change."""
