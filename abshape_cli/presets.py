"""The thesis's settings per domain: Table 4.1 (UPSA's domains), §3.4 (Flag Collection), Table 5.2
(CarRacing); and, for any other Gymnasium task, defaults of ours.

Every value the thesis gives is cited; every other value is marked *ours*, with the reason. The shapes of
these configurations are in :mod:`abshape_cli.config`. :func:`preset` is the one entry point: the
environment's family decides which table it reads.
"""

from __future__ import annotations

from typing import cast

from abshape_cli.config import (
    AMDPConfig,
    AnyPreset,
    ControllerConfig,
    ControlPreset,
    DQNConfig,
    ExploreConfig,
    FlagPreset,
    KnowledgeAMDPConfig,
    LPSAPreset,
    MDNRNNConfig,
    QLambdaConfig,
    RolloutConfig,
    SB3Config,
    ShapingConfig,
    SolveConfig,
    VAEConfig,
    override,
)
from abshape_cli.envs import CAR_RACING, MAPS, EnvSpec, env_family, env_id, env_spec
from abshape_cli.errors import AbshapeError


def _explore(spec: EnvSpec, partitions: tuple[int, ...], explore_partitions: tuple[int, ...], episodes: int,
             action_repeat: int) -> ExploreConfig:
    return ExploreConfig(env=spec.env_id, partitions=partitions, explore_partitions=explore_partitions,
                         episodes=episodes, action_repeat=action_repeat, names=spec.names, low=spec.low,
                         high=spec.high)


def _thesis_presets() -> dict[str, ControlPreset]:
    mountain_car, puddle_world, catcher = (env_spec(e) for e in
                                           ("MountainCar-v0", "abshape/PuddleWorld-v0", "abshape/Catcher-v0"))
    return {
        # Thesis Table 4.1, Mountain Car column; goal from §4.6.1; mean-return reward from §4.6.4.
        mountain_car.env_id: ControlPreset(
            explore=_explore(mountain_car, (50, 50), (5, 5), episodes=500, action_repeat=64),
            amdp=AMDPConfig(reward_mode="mean-return", goal="position > 0.5"),
            solve=SolveConfig(gamma=0.995),
            shaping=ShapingConfig(omega=1.0),
            dqn=DQNConfig(episodes=500, learning_rate=1e-3, gamma=0.995, tau=1e-2, epsilon_start=0.1,
                          epsilon_end=0.01),
        ),
        # Thesis Table 4.1, Puddle World column; goal from §4.6.2; step-penalty reward from §4.6.4.
        puddle_world.env_id: ControlPreset(
            explore=_explore(puddle_world, (50, 50), (5, 5), episodes=1000, action_repeat=64),
            amdp=AMDPConfig(reward_mode="step-penalty", goal="x > 0.9 and y > 0.9"),
            solve=SolveConfig(gamma=0.99),
            shaping=ShapingConfig(omega=1.0),
            # hidden, buffer_size: ours, chosen as §4.6.4 chose its shared values ("to optimise the
            # performance of the baseline DQN agent"): benchmarks/results/dqn_search.py on design seeds 100-104.
            # Our first defaults (2×64, replay 50 000) left every design seed at a wall (docs/results-ch4.md).
            dqn=DQNConfig(episodes=1000, learning_rate=5e-4, gamma=0.99, tau=1e-2, epsilon_start=0.2,
                          epsilon_end=0.05, hidden=(256, 256), buffer_size=250_000),
        ),
        # Thesis Table 4.1, Catcher column; goal from §4.6.3; step-penalty reward from §4.6.4.
        catcher.env_id: ControlPreset(
            explore=_explore(catcher, (20, 10, 20, 10), (10, 5, 10, 5), episodes=500, action_repeat=16),
            amdp=AMDPConfig(reward_mode="step-penalty",
                            goal="abs(paddle_x - fruit_x) < 10 and abs(paddle_velocity) < 3"),
            solve=SolveConfig(gamma=0.95),
            shaping=ShapingConfig(omega=1.0),
            dqn=DQNConfig(episodes=1000, learning_rate=1e-5, gamma=0.95, tau=1e-2, epsilon_start=0.1,
                          epsilon_end=0.01),
        ),
    }


ZOO: dict[str, SB3Config] = {
    # rl-baselines3-zoo's tuned DQN hyper-parameters (hyperparams/dqn.yml), field for field
    "CartPole-v1": SB3Config(n_timesteps=50_000, learning_rate=2.3e-3, batch_size=64, buffer_size=100_000,
                             learning_starts=1_000, gamma=0.99, target_update_interval=10, train_freq=256,
                             gradient_steps=128, exploration_fraction=0.16, exploration_final_eps=0.04),
    "MountainCar-v0": SB3Config(n_timesteps=120_000, learning_rate=4e-3, batch_size=128, buffer_size=10_000,
                                learning_starts=1_000, gamma=0.98, target_update_interval=600, train_freq=16,
                                gradient_steps=8, exploration_fraction=0.2, exploration_final_eps=0.07),
    "Acrobot-v1": SB3Config(n_timesteps=100_000, learning_rate=6.3e-4, batch_size=128, buffer_size=50_000,
                            learning_starts=0, gamma=0.99, target_update_interval=250, train_freq=4,
                            gradient_steps=-1, exploration_fraction=0.12, exploration_final_eps=0.1),
    # the zoo's LunarLander values (tuned on v2; v3 changed no dynamics the DQN sees)
    "LunarLander-v3": SB3Config(n_timesteps=100_000, learning_rate=6.3e-4, batch_size=128, buffer_size=50_000,
                                learning_starts=0, gamma=0.99, target_update_interval=250, train_freq=4,
                                gradient_steps=-1, exploration_fraction=0.12, exploration_final_eps=0.1),
}
"""The SB3 learner's settings where rl-baselines3-zoo has the task; elsewhere :class:`SB3Config`'s defaults,
ours: the zoo's Acrobot and LunarLander values (its settings for small classic-control tasks)."""


def _with_zoo(chosen: ControlPreset) -> ControlPreset:
    return override(chosen, sb3=ZOO.get(chosen.env, chosen.sb3))


PRESETS = {env: _with_zoo(chosen) for env, chosen in _thesis_presets().items()}


AUTO_ABSTRACT_STATES = 2500
"""Ours: the abstract-state budget of a task without a preset: the thesis's two-dimensional domains' 50×50
(Table 4.1), which their exploration budgets covered; ⌊2500^(1/d)⌋ bins per dimension, at least 2."""
AUTO_EXPLORE_STATES = 25
"""Ours: the exploration-state budget of a task without a preset: the thesis's two-dimensional 5×5."""
AUTO_EPISODE_SHARE = 0.05
"""Ours: the exploration's share of the learner's training episodes under the automatic rules
(:attr:`ExploreConfig.episode_share`): a twentieth, so that exploring costs about 5 % of a run's steps."""


AUTO_LOUDNESS = 2.5
"""Ours: the cap on the potential's loudness under the automatic rules (:attr:`ShapingConfig.loudness`): a Φ
whose step differences are more than 2.5 times as loud as the task's rewards is scaled down to 2.5 times.
Chosen on design seeds from the gap between CartPole's potentials (4.4 to 10.6 times) and every other
task's (at most 1.9), so that it quiets the loud ones and leaves the rest as they are."""


def automatic(chosen: ControlPreset) -> ControlPreset:
    """``chosen`` with every hand-set part of UPSA replaced by a rule (ours): partitions from the state-space
    budgets (:func:`abshape_cli.abstraction.partition.auto_bins`), bounds from the states the task visits
    where its box is missing or much wider (``explore.bounds = auto``), no goal (the AMDP's terminal states
    are where exploration episodes terminated, its rewards the task's own: ``mean-return``), and Φ in the
    ground reward's units, offset to 0 where the task ends, clipped to the episode returns exploration
    saw and no louder than :data:`AUTO_LOUDNESS` times the rewards (``shaping.scale = auto``, ``offset =
    terminal``, ``clip = returns``, ``loudness``), and the exploration a
    twentieth of the learner's training episodes (``explore.episode_share``), the AMDP learning where the
    task ends from the learner's episodes after it; the exploration's episodes count as the DQN's first
    ones and its steps start the DQN's replay (``dqn.exploration_in_budget``, ``dqn.replay_exploration``;
    for SB3's DQN, whose budget is of steps, the exploration's steps: ``sb3.*``; the unshaped learners,
    which do not explore, are unchanged by them). Everything else (γ, the DQN's
    hyper-parameters) stays ``chosen``'s."""
    return override(
        chosen,
        dqn=override(chosen.dqn, replay_exploration=True, exploration_in_budget=True),
        sb3=override(chosen.sb3, replay_exploration=True, exploration_in_budget=True),
        explore=override(chosen.explore, partitions=(), explore_partitions=(), bounds="auto",
                         abstract_states=AUTO_ABSTRACT_STATES, explore_states=AUTO_EXPLORE_STATES,
                         episode_share=AUTO_EPISODE_SHARE),
        amdp=AMDPConfig(reward_mode="mean-return", goal=""),
        shaping=override(chosen.shaping, scale="auto", offset="terminal", clip="returns", loudness=AUTO_LOUDNESS),
    )


def task_preset(env: str | EnvSpec, names: tuple[str, ...] | None = None) -> ControlPreset:
    """A Gymnasium task the thesis never used (an id, or the spec of an environment object): every value
    ours, chosen before any run on such a task. Nothing is left to the user: the partitions, their bounds,
    the AMDP's terminal states and Φ's scale and offset come from the rules of :func:`automatic`; the rest
    are the usual small-control defaults. ``--partitions``, ``--goal`` and the settings still override."""
    spec = env_spec(env, names) if isinstance(env, str) else env
    return automatic(_with_zoo(ControlPreset(
        # ours: 200 exploration episodes, each action held for 4 steps — Mountain Car showed that
        # least-count exploration without a repeat dithers in place (docs/readings.md)
        explore=_explore(spec, (), (), episodes=200, action_repeat=4),
        amdp=AMDPConfig(reward_mode="mean-return", goal=""),
        solve=SolveConfig(gamma=0.99),
        shaping=ShapingConfig(omega=1.0),
        # ours: γ 0.99 and α 1e-3 (SB3's and CleanRL's defaults for classic control), ε 1 → 0.05 since a
        # task without a preset gives no reason to start greedy; 300 episodes
        dqn=DQNConfig(episodes=300, learning_rate=1e-3, gamma=0.99, tau=1e-2, epsilon_start=1.0,
                      epsilon_end=0.05),
    )))


def automatic_preset(env: str, names: tuple[str, ...] | None = None) -> ControlPreset:
    """The rules of :func:`automatic` on any control task, the thesis's domains included (their budgets of
    episodes, γ and DQN kept from Table 4.1): what UPSA does there with nothing hand-set."""
    chosen = PRESETS.get(env)
    if chosen is None:
        return task_preset(env, names)
    return automatic(chosen if names is None else override(chosen, explore=override(chosen.explore, names=names)))


# -- Chapter 3: Flag Collection -----------------------------------------------------------------------

FLAG_ENVS = {env_id(name): name for name in MAPS} | {"abshape/FlagCollection-v0": None}
FLAG_SOLVE = SolveConfig(gamma=0.99)
"""§3.4: γ = 0.99, the ground learner's (so that F is PBRS)."""


def flag_preset(env: str, *, map_file: str | None = None, abstraction: str | None = None,
                tile: int | None = None, layout: str | None = None) -> FlagPreset:
    """The §3.4 settings on a shipped map (``env``) or on a map file of the user's own (``map_file``, or
    its text as a stored stage keeps it, ``layout``)."""
    from abshape_cli.envs.layout import load_layout  # numpy: only once a map is read, not for --help

    name = FLAG_ENVS[env]
    if layout is None:
        if (name is None) == (map_file is None):
            raise AbshapeError("give --map FILE with --env abshape/FlagCollection-v0 (and only with it)")
        layout = load_layout(cast(str, map_file if map_file is not None else name)).text  # one of them: checked above
    kind = abstraction or ("tiling" if tile is not None else "none")
    return FlagPreset(amdp=KnowledgeAMDPConfig(env=env, layout=layout, abstraction=kind, tile=tile),
                      solve=FLAG_SOLVE, qlambda=QLambdaConfig())


# -- Chapter 5: LPSA on CarRacing ---------------------------------------------------------------------

def _table_5_2(**ours) -> DQNConfig:
    """Table 5.2's DQN settings (both agents): α 4e−4, γ 0.95, τ 1e−2, ε 0.1 → 0.01, batch 128,
    8 000 episodes, 10 000 warm-up steps; the rest ours. Ours: no evaluation episodes — five greedy
    CarRacing episodes every ten would add up to half of a run's environment time, and Fig 5.10 is drawn
    against training episodes."""
    return override(DQNConfig(episodes=8000, learning_rate=4e-4, gamma=0.95, tau=1e-2, epsilon_start=0.1,
                              epsilon_end=0.01, batch_size=128, learning_starts=10_000, eval_every=0), **ours)


LPSA_PROFILES: dict[str, LPSAPreset] = {
    # Table 5.2 and §5.10 at full scale: for a GPU machine (days on a CPU).
    "paper": LPSAPreset(
        rollouts=RolloutConfig(CAR_RACING), vae=VAEConfig(),
        # ours: 2×256 for the abstract agent (Fig 5.8 is lost); 100 000 transitions of replay each
        # (the ground agent's frames take 0.92 GB, see agents/frame_replay.py)
        abstract=_table_5_2(hidden=(256, 256), buffer_size=100_000),
        ground=_table_5_2(buffer_size=100_000),
        # World Models (§5.5.1, §5.13.1): M as World Models trains it and C by CMA-ES at World Models'
        # population 64 (the thesis is silent), 4 episodes per member (§5.13.1), full episodes without the
        # early stop; 1 000 generations are the thesis's ~24 h on ~10 worker processes (config.py)
        mdn=MDNRNNConfig(), controller=ControllerConfig()),
    # ours: every stage of the pipeline on a 2-core CPU in under 30 minutes; it shows the stages work
    # and what the shaping does early on, not the thesis's scores.
    "small": LPSAPreset(
        rollouts=RolloutConfig(CAR_RACING, episodes=20), vae=VAEConfig(batches=300, snapshots=(50, 150, 300)),
        abstract=_table_5_2(episodes=150, hidden=(256, 256), buffer_size=20_000, learning_starts=1_000),
        ground=_table_5_2(episodes=60, buffer_size=20_000, learning_starts=1_000, train_frequency=2),
        # ours: World Models' whole pipeline (rollouts, VAE, M, C) in ~30 minutes on 2 cores: M on batches
        # of 32 windows for 300 updates (~1 min); C for 30 generations of 16 members × 2 episodes, plus 2 of
        # the CMA mean, each episode cut at 100 agent steps, the rollouts' length (~1 000 episodes, ~15 min
        # on 2 workers). It shows every stage working and the fitness rising, not a driving car.
        mdn=MDNRNNConfig(batch_size=32, steps=300),
        controller=ControllerConfig(generations=30, population=16, episodes_per_member=2, mean_episodes=2,
                                    max_steps=100)),
}


def lpsa_preset(profile: str = "small") -> LPSAPreset:
    if profile not in LPSA_PROFILES:
        raise AbshapeError(f"unknown profile '{profile}'; choose one of: {', '.join(LPSA_PROFILES)}")
    return LPSA_PROFILES[profile]


# -- one entry point ----------------------------------------------------------------------------------

def preset(env: str, *, names: tuple[str, ...] | None = None, map_file: str | None = None,
           abstraction: str | None = None, tile: int | None = None, layout: str | None = None,
           profile: str = "small") -> AnyPreset:
    """The settings for ``env``: its family's table (Table 4.1, §3.4 or Table 5.2), or for a task the
    thesis never used, :func:`task_preset`. The keyword arguments are the family's own choices (a
    control task's dimension names; a Flag Collection map file and abstraction; a CarRacing profile)."""
    family = env_family(env)
    if family == "flag":
        return flag_preset(env, map_file=map_file, abstraction=abstraction, tile=tile, layout=layout)
    if family == "car":
        return lpsa_preset(profile)
    if env in PRESETS:
        chosen = PRESETS[env]
        return chosen if names is None else override(chosen, explore=override(chosen.explore, names=names))
    return task_preset(env, names)
