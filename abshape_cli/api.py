"""abshape's Python API: automatic shaping for a researcher's own environment and agent, in three lines.

    >>> import gymnasium as gym
    >>> import abshape_cli as abshape
    >>> potential = abshape.upsa_potential("MountainCar-v0", goal="position > 0.5", partitions=(10, 10),
    ...                                    explore_partitions=(5, 5), explore_episodes=30, action_repeat=16,
    ...                                    store=None)
    >>> env = abshape.shaped(gym.make("MountainCar-v0"), potential)   # any agent trains on env
    >>> _ = env.reset(seed=0); _, reward, *_ , info = env.step(2)
    >>> info["raw_reward"], potential.gamma            # γ from the preset (Table 4.1)
    (-1.0, 0.995)

A potential carries its own γ, reward mode and rules (:class:`~abshape_cli.shaping.AMDPPotential`), so
:func:`shaped` needs nothing repeated by hand. The explore → AMDP → solve stages are the CLI's own
(:mod:`abshape_cli.pipeline.upstream`), checked as the CLI checks them: with a registered environment id
and a store (the default, ``./abshape-runs`` or ``ABSHAPE_STORE``) they are run or reused under the same
ids; with ``store=None``, an environment object, or an abstraction function of your own, the same
computations run in memory and nothing is stored.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from abshape_cli.abstraction.partition import StateAbstraction, UniformPartition
from abshape_cli.config import (
    MAX_ABSTRACT_STATES,
    SHAPE_ON,
    ControlPreset,
    ExploreConfig,
    MRLConfig,
    apply_settings,
    check_count,
    check_omega,
    check_partition,
    override,
)
from abshape_cli.envs import EnvSpec, env_family, env_spec
from abshape_cli.errors import AbshapeError, check
from abshape_cli.pipeline.records import Upstream
from abshape_cli.presets import automatic_preset, preset, task_preset
from abshape_cli.shaping import AMDPPotential, MRLPotential, Potential, PotentialShaping
from abshape_cli.shaping.wrapper import check_discount, with_episode_statistics

STORE_DEFAULT = "default"
"""``store=STORE_DEFAULT``: the CLI's store (``./abshape-runs`` or ``$ABSHAPE_STORE``)."""


@dataclass(frozen=True)
class FunctionAbstraction:
    """An abstraction of your own: ``abstract_state(obs) -> int`` in ``range(n_states)``."""

    abstract_state: Callable[[np.ndarray], int]
    n_states: int

    def __post_init__(self) -> None:
        if not callable(self.abstract_state):
            raise TypeError(f"abstract_state must be a function of an observation, got {self.abstract_state!r}")
        if isinstance(self.n_states, bool) or not isinstance(self.n_states, (int, np.integer)) or self.n_states < 1:
            raise ValueError(f"Expect n_states an integer >= 1, actually: {self.n_states!r}")
        check_count(int(self.n_states), "n_states", high=MAX_ABSTRACT_STATES)

    def index(self, obs) -> int:
        z = self.abstract_state(obs)
        if isinstance(z, bool) or not isinstance(z, (int, np.integer)) or not 0 <= z < self.n_states:
            raise AbshapeError(f"abstract_state(obs) must return an integer in 0 … {self.n_states - 1} "
                               f"(n_states={self.n_states}), returned {z!r} for the observation {obs!r}")
        return int(z)

    def to_dict(self) -> dict:
        """What a stage would store of it: a function cannot be stored, only its size."""
        return {"type": "function", "n_states": self.n_states}


def upsa_potential(env: str | gym.Env, *, goal: str | Callable[[int], bool] | None = None,
                   partitions: tuple[int, ...] | None = None, explore_partitions: tuple[int, ...] | None = None,
                   names: tuple[str, ...] | None = None, explore_episodes: int | None = None,
                   action_repeat: int | None = None, gamma: float | None = None, reward_mode: str | None = None,
                   seed: int = 0, settings: dict | None = None, automatic: bool = False,
                   abstract_state: Callable[[np.ndarray], int] | None = None, n_states: int | None = None,
                   store: str | Path | None = STORE_DEFAULT, revise: bool = True) -> AMDPPotential:
    """UPSA's potential for ``env`` (thesis Chapter 4): explore, build the AMDP, solve it.

    ``env`` is a registered id (its preset, Table 4.1 for the thesis's domains, gives every value not
    given here) or an environment object (an id's defaults are then used where it has a spec). A task
    without a thesis preset needs nothing more: its partition, bounds, terminal states and Φ's scale
    come from UPSA's automatic rules (docs/upsa.md), which ``automatic=True`` applies to the thesis's
    domains too. ``goal`` replaces them with a goal expression on abstract-state centres
    (``"position > 0.5"``), or, with ``abstract_state``, a predicate on abstract-state indices.
    ``settings`` are ``--set``-style keys (``{"solve.tol": 1e-8}``).
    """
    if not isinstance(env, (str, gym.Env)):
        raise TypeError(f"upsa_potential() needs an environment id or a Gymnasium environment, got {env!r}")
    if goal is not None and not isinstance(goal, str) and not callable(goal):
        raise TypeError(f"goal must be a goal expression (text) or, with abstract_state=, a predicate on abstract "
                        f"states, got {goal!r}")
    if settings is not None and not isinstance(settings, dict):
        raise TypeError(f"settings must be a dict of --set-style keys, e.g. {{'solve.tol': 1e-8}}, got {settings!r}")
    cfg = _preset(env, names, automatic)
    goal_text = goal if isinstance(goal, str) else None
    cfg = override(cfg, explore=override(cfg.explore, partitions=partitions, explore_partitions=explore_partitions,
                                         episodes=explore_episodes, action_repeat=action_repeat,
                                         episode_share=None if explore_episodes is None else 0.0),
                   amdp=override(cfg.amdp, goal=goal_text, reward_mode=reward_mode),
                   solve=override(cfg.solve, gamma=gamma), shaping=override(cfg.shaping, revise=revise))
    cfg = apply_settings(cfg, settings or {})
    if abstract_state is None:  # the API's keywords, not the CLI's options
        cfg.explore.require_partitions(options=("partitions=", "explore_partitions="))
    if isinstance(env, str) and store is not None and abstract_state is None and not callable(goal):
        return _stored(env, cfg, seed, store)
    return _in_memory(env, cfg, seed, goal, abstract_state, n_states)


def load_potential(solve_id: str, *, store: str | Path | None = STORE_DEFAULT, revise: bool = True) -> AMDPPotential:
    """The potential of a finished solve stage (``abshape solve`` or ``train --method upsa`` made it),
    with the γ, reward mode and unseen rule it was solved under. Reading never creates a store."""
    from abshape_cli.pipeline.loaders import load_abstraction
    from abshape_cli.pipeline.training import abstraction_potential
    from abshape_cli.store import existing_store

    if not isinstance(solve_id, str) or not solve_id.strip():
        raise TypeError(f"load_potential() needs a solve stage's id (text, e.g. 'a1b2c3d4'), got {solve_id!r}")
    if not isinstance(revise, bool):
        raise TypeError(f"revise must be True or False, got {revise!r}")
    a = load_abstraction(existing_store(None if store in (None, STORE_DEFAULT) else store, read_only=True), solve_id)
    return abstraction_potential(a, revise=revise)


def load_agent(train_id: str, *, store: str | Path | None = STORE_DEFAULT):
    """A finished training stage (``abshape train``; an id or a unique prefix) as a greedy agent:
    ``agent.policy(obs)`` its action, ``agent.make_env(render_mode=None)`` the environment it acts on, built as
    it was trained (the control task with its action repeat, the Flag Collection map it learnt, CarRacing's
    grey frame stacks, the abstract agent's VAE latents, World Models' raw frames), unshaped, and
    ``agent.reset()`` at each episode's start (World Models' memory). Every method of the method table.
    Reading never creates a store."""
    from abshape_cli.pipeline.agents import agent_from_store
    from abshape_cli.store import existing_store

    return agent_from_store(existing_store(None if store in (None, STORE_DEFAULT) else store, read_only=True),
                            train_id)


def mrl_potential(env: str | gym.Env, *, partitions: tuple[int, ...], gamma: float = 0.99, alpha: float = 0.1,
                  low: tuple[float, ...] | None = None, high: tuple[float, ...] | None = None) -> MRLPotential:
    """MultiGrid RL's potential (thesis §2.6.4, §4.4): V over uniform tiles, learned online by TD as the
    shaped learner moves. Bounds default to the observation space's."""
    if not isinstance(env, (str, gym.Env)):
        raise TypeError(f"mrl_potential() needs an environment id or a Gymnasium environment, got {env!r}")
    for name, value in (("partitions", partitions), ("low", low), ("high", high)):
        if value is not None and not isinstance(value, (list, tuple)):
            raise TypeError(f"{name} must be a tuple with one value per dimension, e.g. {name}=(10, 10), got {value!r}")
    space = _spec_of(env)
    low = tuple(low) if low is not None else space.low
    high = tuple(high) if high is not None else space.high
    if None in low or None in high:
        raise AbshapeError("MRL's tiles need bounds on every dimension; give low= and high=")
    if all(isinstance(b, int) for b in partitions):
        check_partition("partitions=", tuple(partitions))
    # the tiles as an exploration's partition: its types, ranges and memory checked as the CLI's are
    tiles = ExploreConfig(space.env_id, tuple(partitions), (), 1, 1, space.names, low, high)
    check(0.0 < _number(gamma, "gamma") <= 1.0, "0 < gamma <= 1", gamma)
    alpha = MRLConfig(alpha=alpha).alpha
    return MRLPotential(UniformPartition(low, high, tiles.partitions, space.names), gamma=float(gamma), alpha=alpha)


def shaped(env: gym.Env, potential: Potential, *, omega: float = 1.0, gamma: float | None = None,
           shape_on: str = "every-step", allow_discount: bool = False,
           episode_statistics: bool = True) -> PotentialShaping:
    """``env`` whose reward is r + ω(γΦ(s') − Φ(s)); the raw reward stays in ``info["raw_reward"]``.

    ``gamma`` is the learner's discount: PBRS keeps the optimal policy only when it is the potential's,
    so another one is refused (``allow_discount``: only warned about); left out, the potential's own is
    used. With ``episode_statistics`` the episode statistics are recorded *inside* the shaping
    (:func:`~abshape_cli.shaping.wrapper.with_episode_statistics`), so that what a library logs as the
    episode return (SB3's ``ep_rew_mean``, Gymnasium's ``RecordEpisodeStatistics``) is the task's own."""
    if not isinstance(env, gym.Env):
        raise TypeError(f"shaped() needs a Gymnasium environment, got {type(env).__name__}")
    if not all(callable(getattr(potential, name, None)) for name in ("abstract_state", "value")):
        raise TypeError(f"shaped() needs a potential (upsa_potential, load_potential, mrl_potential or one with "
                        f"abstract_state(obs) and value(z)), got {type(potential).__name__}")
    check_omega(_number(omega, "omega"))
    own = getattr(potential, "gamma", None)
    if gamma is None and own is None:
        raise AbshapeError("this potential has no γ of its own; give shaped(..., gamma=...)")
    discount = _number(gamma if gamma is not None else own, "gamma")
    check(0.0 < discount <= 1.0, "0 < gamma <= 1", discount)
    if gamma is not None and own is not None:
        check_discount(discount, own, allow=allow_discount)
    check(shape_on in SHAPE_ON, f"shape_on in {SHAPE_ON}", shape_on)
    _check_observations(env, potential)
    if getattr(potential, "partition", None) is not None and not isinstance(env.observation_space, gym.spaces.Box):
        raise AbshapeError(f"this potential cuts a Box observation into abstract states, but the environment's "
                           f"observations are {env.observation_space}: give the environment the potential was made "
                           "for (or flatten its observations, gymnasium.wrappers.FlattenObservation)")
    inner = with_episode_statistics(env) if episode_statistics else env
    return PotentialShaping(inner, potential, gamma=discount, omega=float(omega), shape_on=shape_on)


def _number(value, name: str) -> float:
    """A real number (not text, not a bool), finite."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a number, got {value!r}")
    if not np.isfinite(value):
        raise ValueError(f"Expect a finite {name}, actually: {value}")
    return float(value)


def _check_observations(env: gym.Env, potential: Potential) -> None:
    """The environment's observations must be the ones the potential's partition cuts: as many dimensions."""
    partition = getattr(potential, "partition", None)
    names = getattr(partition, "names", None)
    space = env.observation_space
    if names and isinstance(space, gym.spaces.Box) and space.shape != (len(names),):
        raise AbshapeError(f"this potential's abstract states cut {len(names)} dimensions ({', '.join(names)}) "
                           f"but the environment's observations have shape {space.shape}: give the environment "
                           "the potential was made for")


def lpsa_shaped(env: gym.Env, abstract_agent_id: str, *, omega: float = 2.5e-3,
                store: str | Path | None = STORE_DEFAULT) -> gym.Env:
    """CarRacing shaped by LPSA (thesis §5.12): V(z) = max_a Q_abstract(z, a) over the VAE's latents of
    the last 4 frames, from a finished abstract-agent training stage and its VAE. A wrapper, not a
    potential: the latent stack is state the wrapper keeps."""
    from abshape_cli.pipeline.loaders import load
    from abshape_cli.shaping.latent import LatentEncoder, LatentShaping
    from abshape_cli.store import existing_store

    run_store = existing_store(None if store in (None, STORE_DEFAULT) else store, read_only=True)
    agent_id, upstream = load(run_store, abstract_agent_id, "train")
    vae_id = run_store.get(agent_id)["parents"][0]
    _, upstream = load(run_store, vae_id, "vae", upstream)
    vae, agent = upstream.need("vae"), upstream.need("abstract_agent")
    gamma = run_store.get(agent_id)["config"]["abstract"]["gamma"]
    return LatentShaping(env, LatentEncoder(vae.weights, vae.latent), [w.numpy() for w in agent.weights.values()],
                         gamma=gamma, omega=omega)


# -- helpers ------------------------------------------------------------------------------------------

def _preset(env: str | gym.Env, names: tuple[str, ...] | None, automatic: bool) -> ControlPreset:
    if isinstance(env, str):
        automatic = automatic and env_family(env) == "control"
        chosen = automatic_preset(env, names) if automatic else preset(env, names=names)
        if not isinstance(chosen, ControlPreset):
            raise AbshapeError(f"{env} is not a control task; UPSA's potential needs a Box observation")
        return chosen
    spec = _spec_of(env)
    return task_preset(EnvSpec(spec.env_id, names or spec.names, spec.low, spec.high))


def _spec_of(env: str | gym.Env):
    if isinstance(env, str):
        return env_spec(env)
    space = env.observation_space
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise AbshapeError(f"UPSA needs a flat Box observation, got {space}")
    if not isinstance(env.action_space, gym.spaces.Discrete):
        raise AbshapeError(f"UPSA explores and shapes over discrete actions, got {env.action_space}")

    def bound(v):
        return float(v) if np.isfinite(v) else None

    return EnvSpec(env.spec.id if env.spec else "custom", tuple(f"x{i}" for i in range(space.shape[0])),
                   tuple(bound(v) for v in space.low), tuple(bound(v) for v in space.high))


def _stored(env: str, cfg: ControlPreset, seed: int, store: str | Path) -> AMDPPotential:
    """Run or reuse the CLI's explore → amdp → solve stages, checked before the store is opened (and so
    created); the potential from what they stored."""
    from abshape_cli.pipeline.loaders import load
    from abshape_cli.pipeline.stages import check_upstream_stage, run_stage
    from abshape_cli.pipeline.training import upsa_potential as potential_of
    from abshape_cli.store import open_store

    check_upstream_stage("explore", cfg)
    check_upstream_stage("amdp", cfg)
    run_store = open_store(None if store == STORE_DEFAULT else store)
    explored = run_stage(run_store, "explore", cfg, seed)
    built = run_stage(run_store, "amdp", cfg, parent=explored["id"])
    solved = run_stage(run_store, "solve", cfg, parent=built["id"])
    return potential_of(cfg, load(run_store, solved["id"], "solve")[1])


def _in_memory(env: str | gym.Env, cfg: ControlPreset, seed: int, goal: str | Callable[[int], bool] | None,
               abstract_state: Callable[[np.ndarray], int] | None, n_states: int | None) -> AMDPPotential:
    """The same three stages, their checks included, computed in memory: on an environment object, or with
    an abstraction of your own (``abstract_state`` over ``n_states``, ``goal`` a predicate on them)."""
    from abshape_cli.pipeline.training import upsa_potential
    from abshape_cli.pipeline.upstream import check_amdp, check_explore, compute_amdp, compute_explore, compute_solve

    made = gym.make(env) if isinstance(env, str) else env
    abstraction: tuple[StateAbstraction, StateAbstraction] | None = None
    goals = None
    if abstract_state is not None:
        if n_states is None:
            raise AbshapeError("an abstract_state function needs n_states (its values are 0 .. n_states - 1)")
        if not callable(goal):
            raise AbshapeError("with an abstract_state function, give goal as a predicate on abstract states")
        if cfg.solve.unseen == "nearest":
            raise AbshapeError("unseen='nearest' needs a uniform partition's grid; with abstract_state= use worst "
                               "or zero")
        function = FunctionAbstraction(abstract_state, n_states)
        abstraction, goals = (function, function), np.array([bool(goal(z)) for z in range(n_states)])
    else:
        if callable(goal):
            raise AbshapeError("a goal predicate on abstract states needs abstract_state=; on a partition give "
                               "a goal expression, e.g. goal=\"x0 > 0.5\"")
        check_explore(cfg, Upstream())
        check_amdp(cfg, Upstream())
    _, upstream = compute_explore(cfg, seed, Upstream(), None, "in-memory", env=made, abstraction=abstraction)
    if goals is None:
        check_amdp(cfg, upstream)  # the goal on the partition the exploration's bounds made
    _, upstream = compute_amdp(cfg, seed, upstream, None, "in-memory", goal=goals)
    _, upstream = compute_solve(cfg, seed, upstream, None, "in-memory")
    return upsa_potential(cfg, upstream)
