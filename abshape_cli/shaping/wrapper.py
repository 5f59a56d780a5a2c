"""Potential-based reward shaping (Ng, Harada & Russell 1999; thesis §2.5, §4.3) as a Gymnasium wrapper.

The learner receives r + F with F = ω·(γ·Φ(s') − Φ(s)) and Φ(s) = V(Z(s)), the value of the abstract
state of s. Φ(s') is 0 when s' is *terminal*; on time-limit *truncation* s' is not terminal and keeps
its potential (docs/sources.md: time-limit truncation), so the shaping never rewards where the clock ran out.

A potential is any object with ``abstract_state(obs) -> int``, ``value(z) -> float`` and two hooks,
``observe(z, z_next, reward, steps, terminated)`` (called when the abstract state changes or the episode
terminates, with the ground reward accumulated and the steps spent in ``z``) and ``end_episode()``:
UPSA's revised AMDP uses them to extend and re-solve its AMDP, MRL to learn its values online.
"""

from __future__ import annotations

import math
import warnings
from typing import Protocol

import gymnasium as gym
import numpy as np

from abshape_cli.config import SHAPE_ON
from abshape_cli.errors import AbshapeError


class Potential(Protocol):
    """What the wrapper reads. A potential may also define ``value_at(obs, z)``, Φ at the ground state itself
    (an interpolated :class:`~abshape_cli.shaping.amdp_potential.AMDPPotential`); the wrapper then uses it."""

    def abstract_state(self, obs) -> int: ...
    def value(self, z: int) -> float: ...
    def observe(self, z: int, z_next: int, reward: float, steps: int, terminated: bool) -> None: ...
    def end_episode(self) -> None: ...


class PotentialShaping(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Add F = ω(γΦ(s') − Φ(s)) to the reward; the unshaped reward stays in ``info``.

    With ``shape_on="every-step"`` (standard PBRS, our default) F is added on every transition. With
    ``shape_on="abstract-change"`` (the thesis's wording in §4.3) it is added only when the abstract
    state changes, and on termination.

    ``info["raw_reward"]`` holds the environment's reward and ``info["shaping"]`` the term F.

    With ``relabel=True`` the wrapper returns the environment's reward unshaped (``info["shaping"]`` still
    says what F would have been) and a learner shapes the transitions it samples from its replay with
    :meth:`sampled_shaping`, under the potential as it is then (``shaping.relabel``).

    Example:
        >>> import gymnasium as gym
        >>> class Constant:
        ...     def abstract_state(self, obs): return 0
        ...     def value(self, z): return -10.0
        ...     def observe(self, z, z_next, reward, steps, terminated): pass
        ...     def end_episode(self): pass
        >>> env = PotentialShaping(gym.make("MountainCar-v0"), Constant(), gamma=0.9, omega=1.0)
        >>> _ = env.reset(seed=0)
        >>> _, reward, _, _, info = env.step(0)
        >>> round(reward, 6), info["raw_reward"], round(info["shaping"], 6)   # 0.9·(−10) − (−10) = 1
        (0.0, -1.0, 1.0)

    Change logs:
        v0.1.0 - first version.
    """

    def __init__(self, env: gym.Env, potential: Potential, *, gamma: float, omega: float = 1.0,
                 shape_on: str = "every-step", relabel: bool = False):
        if shape_on not in SHAPE_ON:
            raise ValueError(f"Expect shape_on in {SHAPE_ON}, actually: {shape_on!r}")
        if relabel and shape_on != "every-step":
            raise ValueError(f"Expect shape_on='every-step' with relabel=True, actually: {shape_on!r}")
        gym.utils.RecordConstructorArgs.__init__(self, gamma=gamma, omega=omega, shape_on=shape_on, relabel=relabel)
        gym.Wrapper.__init__(self, env)
        self.potential, self.gamma, self.omega, self.relabel = potential, gamma, omega, relabel
        self.every_step = shape_on == "every-step"
        self._value_at = getattr(potential, "value_at", lambda obs, z: potential.value(z))
        self._along = getattr(potential, "along", lambda observations: np.array(
            [self._value_at(obs, potential.abstract_state(obs)) for obs in observations]))
        self._z, self._phi, self._tile_reward, self._tile_steps = 0, 0.0, 0.0, 0

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._start(obs)
        self._tile_reward, self._tile_steps = 0.0, 0
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        z = self.potential.abstract_state(obs)
        self._tile_reward += reward
        self._tile_steps += 1
        if z != self._z or terminated:
            self.potential.observe(self._z, z, self._tile_reward, self._tile_steps, terminated)
            self._tile_reward, self._tile_steps = 0.0, 0
        shaping = self._shaping(obs, z, terminated)
        if terminated or truncated:
            self.potential.end_episode()
        info["raw_reward"], info["shaping"] = reward, shaping
        return obs, reward if self.relabel else reward + shaping, terminated, truncated, info

    def _start(self, obs) -> None:
        self._z = self.potential.abstract_state(obs)
        self._phi = self._value_at(obs, self._z)

    def _shaping(self, obs, z: int, terminated: bool) -> float:
        """F of the step into ``obs`` (abstract state ``z``) from the state the wrapper holds, which then moves
        to ``obs`` (on every step, or where the abstract state changed)."""
        changed = z != self._z
        phi_next = 0.0 if terminated else self._value_at(obs, z)
        shaping = self.omega * (self.gamma * phi_next - self._phi) if self.every_step or changed or terminated else 0.0
        if self.every_step or changed:
            self._z, self._phi = z, phi_next
        return shaping

    def shaped_rewards(self, obs: np.ndarray, rewards: np.ndarray, terminated: bool) -> np.ndarray:
        """The rewards a learner would have received on an episode played without the wrapper (``obs``: its
        length + 1 observations; ``terminated``: whether its last step terminated it), shaped by the current
        potential, which it does not revise (the potential's AMDP has seen an exploration's episodes already);
        with ``relabel``, unshaped, as :meth:`step` gives them."""
        if self.relabel:
            return np.asarray(rewards, dtype=np.float64)
        held = self._z, self._phi
        self._start(obs[0])
        last = len(rewards) - 1
        shaped = np.array([r + self._shaping(o, self.potential.abstract_state(o), terminated and t == last)
                           for t, (o, r) in enumerate(zip(obs[1:], rewards))])
        self._z, self._phi = held
        return shaped

    def sampled_shaping(self, obs: np.ndarray, next_obs: np.ndarray, terminated: np.ndarray) -> np.ndarray:
        """F = ω(γΦ(s') − Φ(s)) of a batch of transitions (s, s') under the current potential, Φ(s') = 0 where
        ``terminated`` (``relabel``: what a learner adds to each reward it samples from its replay)."""
        following = np.where(np.asarray(terminated, dtype=bool), 0.0, self._along(next_obs))
        return self.omega * (self.gamma * following - self._along(obs))

    def checkpoint_state(self) -> dict:
        """What carries over to the next episode: the potential (UPSA revises it, MRL learns it)."""
        return {"potential": self.potential}

    def restore_state(self, state: dict) -> None:
        """Back to a :meth:`checkpoint_state`, in place: whoever holds the potential sees the restored one."""
        vars(self.potential).update(vars(state["potential"]))


# -- shaping another library's learner: episode statistics and the discount --------------------------

def _has_wrapper(env: gym.Env, kind: type) -> bool:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, kind):
            return True
        env = env.env
    return False


def with_episode_statistics(env: gym.Env) -> gym.Env:
    """``env`` with its episode statistics recorded, to go *inside* a shaping wrapper, so that what a
    learning library logs as the episode return is the task's, unshaped.

    stable-baselines3 wraps an env in its ``Monitor`` only where none is in the wrapper chain already
    (``stable_baselines3.common.env_util.is_wrapped``), and a ``Monitor`` (or Gymnasium's
    ``RecordEpisodeStatistics``) put outside the shaping records the shaped return: ``ep_rew_mean`` would
    then be the shaped return. So: a ``Monitor`` when stable-baselines3 is importable and ``env`` has none
    (SB3 finds it under the shaping and adds no other), else ``RecordEpisodeStatistics`` when ``env`` has
    none; ``env`` as it is when it already records them. Either puts ``info["episode"]`` (``r``, ``l``,
    ``t``) at each episode's end, which the shaping wrapper passes on unchanged. Use it as
    ``PotentialShaping(with_episode_statistics(env), potential, gamma=...)``; do not wrap the shaped env
    in another recorder (an outer one would overwrite ``info["episode"]`` with the shaped return)."""
    try:
        from stable_baselines3.common.monitor import Monitor
    except ImportError:
        pass
    else:
        return env if _has_wrapper(env, Monitor) else Monitor(env)
    return env if _has_wrapper(env, gym.wrappers.RecordEpisodeStatistics) else gym.wrappers.RecordEpisodeStatistics(env)


DISCOUNT_TOLERANCE = 1e-9
"""Ours: γs this close are one (a γ written out and the same γ computed differ in the last bits)."""


def check_discount(learner_gamma: float, potential_gamma: float, *, allow: bool = False) -> None:
    """Refuse a learner whose discount is not the shaping's: F = γΦ(s') − Φ(s) keeps the optimal policy
    only for a learner that discounts by the same γ (Ng, Harada & Russell 1999, Theorem 1); with another
    γ' the shaped return differs from the true one by more than a constant per start state, so the
    shaped optimum may be another policy. ``allow``: only warn (``UserWarning``), for a deliberate choice."""
    if math.isclose(learner_gamma, potential_gamma, rel_tol=0.0, abs_tol=DISCOUNT_TOLERANCE):
        return
    message = (f"the learner discounts by γ = {learner_gamma:g} but the shaping by γ = {potential_gamma:g}: "
               "potential-based shaping keeps the optimal policy only under the learner's own γ; give the "
               f"learner gamma={potential_gamma:g} (or shape with the learner's γ)")
    if not allow:
        raise AbshapeError(message + ", or allow the difference knowingly")
    warnings.warn(message, UserWarning, stacklevel=2)
