"""Configurations of each UPSA stage, and presets that follow thesis Table 4.1.

Every value that Table 4.1 or §4.6 gives is cited; every other value is marked *ours*, with the reason.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from abshape_cli.abstraction.amdp import REWARD_MODES
from abshape_cli.agents.dqn import DQNConfig
from abshape_cli.envs import CAR_RACING, env_spec
from abshape_cli.errors import AbshapeError, check
from abshape_cli.envs.flag_collection import MAPS, env_id, load_layout
from abshape_cli.agents.qlambda import QLambdaConfig
from abshape_cli.abstraction.rollouts import RolloutConfig
from abshape_cli.abstraction.vae import VAEConfig
from abshape_cli.shaping.wrapper import SHAPE_ON
from abshape_cli.abstraction.value_iteration import UNSEEN_RULES


@dataclass(frozen=True)
class ExploreConfig:
    env: str
    partitions: tuple[int, ...]
    """Abstract-state bins per dimension (Table 4.1, "Abs. Size")."""
    explore_partitions: tuple[int, ...]
    """Exploration-state bins per dimension, coarser (Table 4.1, "Exp. Size"; §4.2.2)."""
    episodes: int
    """Exploration episodes (Table 4.1, "Exp. Episodes")."""
    action_repeat: int
    """Ground steps per exploratory action (Table 4.1, "Action Rep.", read as the exploration phase's
    repeat: SPEC §2 found that without it exploration never reaches Mountain Car's goal)."""
    epsilon: float = 0.1
    """Ours: ε of the least-count exploration policy; the value of SPEC §2's first measurement."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "partitions", tuple(self.partitions))
        object.__setattr__(self, "explore_partitions", tuple(self.explore_partitions))
        spec = env_spec(self.env)
        for name, bins in (("--partitions", self.partitions), ("--explore-partitions", self.explore_partitions)):
            if len(bins) != len(spec.names):
                raise AbshapeError(
                    f"{name} has {len(bins)} bin counts but {self.env} has {len(spec.names)} dimensions "
                    f"({', '.join(spec.names)}); give one count per dimension, e.g. {name} "
                    + ",".join(["10"] * len(spec.names)))
            check(all(b >= 1 for b in bins), f"{name} counts >= 1", bins)
        check(self.episodes >= 1, "exploration episodes >= 1", self.episodes)
        check(self.action_repeat >= 1, "exploration action repeat >= 1", self.action_repeat)
        check(0.0 <= self.epsilon <= 1.0, "0 <= exploration epsilon <= 1", self.epsilon)


@dataclass(frozen=True)
class AMDPConfig:
    reward_mode: str
    """``mean-return`` (Mountain Car, §4.6.4) or ``step-penalty`` (−1 per abstract transition)."""
    goal: str
    """Goal predicate on abstract-state centres (§4.6.1–4.6.3)."""

    def __post_init__(self) -> None:
        check(self.reward_mode in REWARD_MODES, f"reward mode in {REWARD_MODES}", self.reward_mode)


@dataclass(frozen=True)
class SolveConfig:
    gamma: float
    """Discount of the AMDP: the ground agent's γ (Table 4.1), so that F = γΦ(s') − Φ(s) is PBRS."""
    tol: float = 1e-6
    """Ours: stop when no value rises by more than this; far below any shaping term's size."""
    unseen: str = "worst"
    """Value of abstract states exploration never saw: ``zero`` (thesis §4.3) or ``worst``.
    Ours: ``worst``, from SPEC §2's evidence (0 acts as a false goal under negative rewards)."""

    def __post_init__(self) -> None:
        check(0.0 < self.gamma <= 1.0, "0 < gamma <= 1", self.gamma)
        check(self.tol > 0, "tol > 0", self.tol)
        check(self.unseen in UNSEEN_RULES, f"unseen rule in {UNSEEN_RULES}", self.unseen)


@dataclass(frozen=True)
class ShapingConfig:
    omega: float = 1.0
    """Scale ω of F (Table 4.1: 1 in every domain)."""
    shape_on: str = "every-step"
    """Ours: shape every transition (standard PBRS); ``abstract-change`` is the thesis's wording (§4.3)."""
    revise: bool = True
    """Ours: add the learner's new abstract transitions to the AMDP and re-solve after each episode
    (§4.3's re-solve, generalised as in §6.4.1) — so states first met in training get real values."""
    action_repeat: int = 1
    """Ours: ground steps per learner action in training; 1, since Table 4.1's repeat is read as the
    exploration phase's (SPEC §2)."""

    def __post_init__(self) -> None:
        check(self.shape_on in SHAPE_ON, f"shape_on in {SHAPE_ON}", self.shape_on)
        check(self.action_repeat >= 1, "training action repeat >= 1", self.action_repeat)


@dataclass(frozen=True)
class MRLConfig:
    alpha: float = 0.1
    """Ours: step size α_v of MRL's TD update over coarse tiles (the papers' values could not be
    recovered, domains.md §4). The tiles are the preset's abstract partition ("Abs. Size"): MRL's
    "second partition, the same way that we do" (thesis §4.4)."""

    def __post_init__(self) -> None:
        check(0.0 < self.alpha <= 1.0, "0 < MRL alpha <= 1", self.alpha)


@dataclass(frozen=True)
class Preset:
    explore: ExploreConfig
    amdp: AMDPConfig
    solve: SolveConfig
    shaping: ShapingConfig
    dqn: DQNConfig
    mrl: MRLConfig = MRLConfig()


PRESETS: dict[str, Preset] = {
    # Thesis Table 4.1, Mountain Car column; goal from §4.6.1; mean-return reward from §4.6.4.
    "MountainCar-v0": Preset(
        explore=ExploreConfig(env="MountainCar-v0", partitions=(50, 50), explore_partitions=(5, 5),
                              episodes=500, action_repeat=64),
        amdp=AMDPConfig(reward_mode="mean-return", goal="position > 0.5"),
        solve=SolveConfig(gamma=0.995),
        shaping=ShapingConfig(omega=1.0),
        dqn=DQNConfig(episodes=500, learning_rate=1e-3, gamma=0.995, tau=1e-2, epsilon_start=0.1,
                      epsilon_end=0.01),
    ),
    # Thesis Table 4.1, Puddle World column; goal from §4.6.2; step-penalty reward from §4.6.4.
    "abshape/PuddleWorld-v0": Preset(
        explore=ExploreConfig(env="abshape/PuddleWorld-v0", partitions=(50, 50), explore_partitions=(5, 5),
                              episodes=1000, action_repeat=64),
        amdp=AMDPConfig(reward_mode="step-penalty", goal="x > 0.9 and y > 0.9"),
        solve=SolveConfig(gamma=0.99),
        shaping=ShapingConfig(omega=1.0),
        dqn=DQNConfig(episodes=1000, learning_rate=5e-4, gamma=0.99, tau=1e-2, epsilon_start=0.2,
                      epsilon_end=0.05),
    ),
    # Thesis Table 4.1, Catcher column; goal from §4.6.3; step-penalty reward from §4.6.4.
    "abshape/Catcher-v0": Preset(
        explore=ExploreConfig(env="abshape/Catcher-v0", partitions=(20, 10, 20, 10),
                              explore_partitions=(10, 5, 10, 5), episodes=500, action_repeat=16),
        amdp=AMDPConfig(reward_mode="step-penalty",
                        goal="abs(paddle_x - fruit_x) < 10 and abs(paddle_velocity) < 3"),
        solve=SolveConfig(gamma=0.95),
        shaping=ShapingConfig(omega=1.0),
        dqn=DQNConfig(episodes=1000, learning_rate=1e-5, gamma=0.95, tau=1e-2, epsilon_start=0.1,
                      epsilon_end=0.01),
    ),
}


ABSTRACTIONS = ("none", "tiling", "rooms")


@dataclass(frozen=True)
class KnowledgeAMDPConfig:
    """Chapter 3's AMDP from domain knowledge (§3.2) over a Flag Collection map."""

    env: str
    layout: str
    """The map's text (stored whole, so a run records the exact map it learned on)."""
    abstraction: str = "none"
    """``none`` (no shaping), ``tiling`` (k×k tiles, §3.2) or ``rooms`` (hand-labelled, §3.4)."""
    tile: int | None = None
    """k of a ``tiling``."""

    def __post_init__(self) -> None:
        check(self.abstraction in ABSTRACTIONS, f"abstraction in {ABSTRACTIONS}", self.abstraction)
        if self.abstraction == "tiling":
            check(self.tile is not None and self.tile >= 1, "a tiling's tile size k >= 1", self.tile)
        elif self.tile is not None:
            raise AbshapeError(f"--tiling {self.tile} and --abstraction {self.abstraction} contradict each other; "
                               "give one of them")


@dataclass(frozen=True)
class FlagPreset:
    """Everything a Chapter 3 run needs: the map, its abstraction, value iteration, shaping and Q(λ)."""

    amdp: KnowledgeAMDPConfig
    solve: SolveConfig
    qlambda: QLambdaConfig
    omega: float = 20.0
    """Shaping scale ω (§3.4)."""

    @property
    def env(self) -> str:
        return self.amdp.env


FLAG_ENVS = {env_id(name): name for name in MAPS} | {"abshape/FlagCollection-v0": None}
FLAG_SOLVE = SolveConfig(gamma=0.99)
"""§3.4: γ = 0.99, the ground learner's (so that F is PBRS)."""


def flag_preset(env: str, *, map_file: str | None = None, abstraction: str | None = None,
                tile: int | None = None) -> FlagPreset:
    """The §3.4 settings on a shipped map (``env``) or on a map file of the user's own."""
    name = FLAG_ENVS[env]
    if (name is None) == (map_file is None):
        raise AbshapeError("give --map FILE with --env abshape/FlagCollection-v0 (and only with it)")
    layout = load_layout(map_file or name)
    kind = abstraction or ("tiling" if tile is not None else "none")
    return FlagPreset(amdp=KnowledgeAMDPConfig(env=env, layout=layout.text, abstraction=kind, tile=tile),
                      solve=FLAG_SOLVE, qlambda=QLambdaConfig())


def is_flag_env(env: str) -> bool:
    return env in FLAG_ENVS


def solve_preset(env: str) -> SolveConfig:
    return FLAG_SOLVE if is_flag_env(env) else preset(env).solve


def preset(env: str) -> Preset | FlagPreset | LPSAPreset:
    """The thesis's settings for ``env``: Table 4.1 (UPSA domains), §3.4 (Flag Collection maps) or
    Table 5.2 (CarRacing: the small profile)."""
    if is_flag_env(env):
        return flag_preset(env)
    if env == CAR_RACING:
        return lpsa_preset("small")
    env_spec(env)
    return PRESETS[env]


def replace(config, **changes):
    """``dataclasses.replace`` that ignores ``None`` (an option the user did not give)."""
    return dataclasses.replace(config, **{k: v for k, v in changes.items() if v is not None})


# -- Chapter 5: LPSA on CarRacing ---------------------------------------------------------------------

@dataclass(frozen=True)
class LPSAPreset:
    """A Chapter 5 run: the VAE's data and training, the abstract agent, the ground agent, ω."""

    rollouts: RolloutConfig
    vae: VAEConfig
    abstract: DQNConfig
    """The abstract agent on stacked latents (Table 5.2, right column)."""
    ground: DQNConfig
    """The ground agent on grey frame stacks (Table 5.2, left column), plain (``dqn``) or shaped (``lpsa``)."""
    omega: float = 2.5e-3
    """Shaping scale ω (Table 5.2)."""
    vae_id: str | None = None
    """The stored VAE the abstract and LPSA agents use (``abshape train --vae ID``)."""
    device: str = "auto"
    """Where the CNN ground agent (``dqn``, ``lpsa``) learns: ``auto`` (a GPU when there is one), ``cpu``
    or ``cuda``; resolved before a run is recorded. The abstract agent's MLP stays on the CPU."""

    @property
    def env(self) -> str:
        return self.rollouts.env


def _table_5_2(**ours) -> DQNConfig:
    """Table 5.2's DQN settings (both agents): α 4e−4, γ 0.95, τ 1e−2, ε 0.1 → 0.01, batch 128,
    8 000 episodes, 10 000 warm-up steps; the rest ours."""
    return replace(DQNConfig(episodes=8000, learning_rate=4e-4, gamma=0.95, tau=1e-2, epsilon_start=0.1,
                             epsilon_end=0.01, batch_size=128, learning_starts=10_000), **ours)


LPSA_PROFILES: dict[str, LPSAPreset] = {
    # Table 5.2 and §5.10 at full scale: for a GPU machine (days on a CPU).
    "paper": LPSAPreset(
        rollouts=RolloutConfig(CAR_RACING), vae=VAEConfig(),
        # ours: 2×256 for the abstract agent (Fig 5.8 is lost); 100 000 transitions of replay each
        # (the ground agent's frames take 0.92 GB, see frame_replay.py)
        abstract=_table_5_2(hidden=(256, 256), buffer_size=100_000),
        ground=_table_5_2(buffer_size=100_000)),
    # ours: every stage of the pipeline on a 2-core CPU in under 30 minutes; it shows the stages work
    # and what the shaping does early on, not the thesis's scores.
    "small": LPSAPreset(
        rollouts=RolloutConfig(CAR_RACING, episodes=20), vae=VAEConfig(batches=300, snapshots=(50, 150, 300)),
        abstract=_table_5_2(episodes=150, hidden=(256, 256), buffer_size=20_000, learning_starts=1_000),
        ground=_table_5_2(episodes=60, buffer_size=20_000, learning_starts=1_000, train_frequency=2)),
}


def lpsa_preset(profile: str = "small") -> LPSAPreset:
    if profile not in LPSA_PROFILES:
        raise AbshapeError(f"unknown profile '{profile}'; choose one of: {', '.join(LPSA_PROFILES)}")
    return LPSA_PROFILES[profile]
