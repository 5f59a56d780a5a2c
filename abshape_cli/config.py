"""Every typed configuration of abshape, torch-free: the agents', the stages' and the presets' shape.

Each field's docstring says where its default comes from: a thesis table or section, or *ours* with the
reason. The values per domain are in :mod:`abshape_cli.presets`. :func:`apply_settings` changes any
field from the command line (``--set dqn.learning_rate=3e-4``) or a TOML file, typed and validated.
"""

from __future__ import annotations

import contextvars
import dataclasses
import keyword
import math
import numbers
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, cast, get_args, get_origin, get_type_hints

from abshape_cli.errors import AbshapeError, ConfigError, check

REWARD_MODES = ("step-penalty", "mean-return")
"""An abstract transition's reward: −1 (Puddle World, Catcher) or the mean ground reward seen over it
(Mountain Car), thesis §4.6.4."""
TERMINATIONS = ("states", "end-state")
"""Where a goal-free AMDP's task ends: in the abstract states where exploration episodes terminated, fixed
at V = 0, or in one added END state that every terminating step leads to (ours,
:func:`abshape_cli.abstraction.amdp.end_state_amdp`)."""
UNSEEN_RULES = ("worst", "zero", "nearest", "best")
"""The value of an abstract state exploration never saw: the worst seen value (ours), 0 (§4.3), the value of
its nearest valued neighbour in the partition's grid (ours), or the best value of any (ours)."""
POTENTIAL_SCALES = ("value", "auto")
"""Φ's scale: Φ = V, the AMDP's values as they are (the thesis), or ``auto``, V converted into the ground
reward's units (ours, docs/upsa.md)."""
BOUND_RULES = ("declared", "observed", "auto")
"""The partition's bounds: the observation space's box (unbounded sides observed), the range random
episodes observe, or per dimension the observed range where the box is missing or much wider (ours,
:mod:`abshape_cli.abstraction.bounds`)."""
POTENTIAL_OFFSETS = ("none", "terminal")
"""Φ's offset: none (the thesis), or the shift that makes Φ 0 on average where the task terminates, the
value PBRS gives terminal states (ours, :func:`abshape_cli.shaping.amdp_potential.potential_offset`)."""
POTENTIAL_CLIPS = ("none", "returns")
"""Φ's range: as solved (the thesis), or clipped to the range of the exploration's episode returns (ours,
:func:`abshape_cli.shaping.amdp_potential.potential_clip`)."""
EXPLORE_STOPS = ("episodes", "coverage")
"""When exploration ends: after ``explore.episodes`` (Table 4.1), or once coverage is enough (ours)."""
REPLAY_UPDATES = ("before", "spread", "none")
"""When a learner makes the updates due at the exploration's replayed steps (:attr:`DQNConfig.replay_updates`)."""
SB3_REPLAY_UPDATES = ("before", "none")
"""The same for stable-baselines3's learner (:attr:`SB3Config.replay_updates`)."""
SHAPE_ON = ("every-step", "abstract-change")
"""When F is paid: on every transition (standard PBRS) or only on a change of abstract state (§4.3)."""
ABSTRACTIONS = ("none", "tiling", "rooms")
"""Chapter 3's abstractions: no shaping, k×k tiles (§3.2) or the map's hand-labelled rooms (§3.4)."""

# -- limits: values that pass the range checks but could never run (they would not fit in memory, or in
# the store's 64-bit integers) are refused here, before anything is computed or written.
MAX_SEED = 2 ** 32 - 1
"""The largest seed: numpy's legacy seeding and gymnasium's spaces take 32-bit seeds."""
MAX_SEEDS = 1000
"""Seeds one command trains at most (ours: a 1 000-seed sweep is already days of compute)."""
MAX_GRID_POINTS = 1000
"""Combinations of ``sweep --grid`` values at most, as seeds are capped: a larger grid is almost surely a
mistyped value list, and planning it alone would take minutes."""
MAX_EPISODES = 10 ** 7
"""Episodes (or VAE batches) one stage runs at most: each keeps a row of metrics per episode in memory and
in the store (10 million rows ≈ 0.5 GiB); at Mountain Car's speed it is already years of computing."""
MAX_ABSTRACT_STATES = 2 ** 22
"""States of a partition at most (the product of its bin counts): the AMDP, value iteration, MRL's tiles and
the exploration's counts keep arrays over every state (see :func:`partition_bytes`). Ours: 4 194 304, a
hundred times the thesis's largest (Catcher's 20×10×20×10 = 40 000), a few hundred MiB."""


def check_count(value: int, what: str, *, low: int = 1, high: int = MAX_EPISODES) -> None:
    """Refuse a count outside ``low … high`` with one line that names it and the limit."""
    if not low <= value <= high:
        raise AbshapeError(f"{what} must be between {low:,} and {high:,}, got {value:,}")


def partition_bytes(bins: tuple[int, ...]) -> int:
    """The memory a partition's per-state arrays take, about: the centres (8 B per dimension, twice while
    built), the AMDP's and value iteration's masks and values, and the exploration's Python counts."""
    return math.prod(bins) * (16 * len(bins) + 96)


def _size(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} PiB"


def check_partition(option: str, bins: tuple[int, ...]) -> None:
    """A partition small enough to hold in memory, refused before any array is allocated."""
    n = math.prod(bins)
    if n > MAX_ABSTRACT_STATES:
        raise AbshapeError(f"{option} {','.join(map(str, bins))} makes {n:,} abstract states, whose arrays would "
                           f"need about {_size(partition_bytes(bins))}; at most {MAX_ABSTRACT_STATES:,} states "
                           f"({_size(partition_bytes((MAX_ABSTRACT_STATES,) + (1,) * (len(bins) - 1)))})")


# -- declared types and ranges: every field of every configuration, checked in one place -------------
#
# Each configuration class is decorated with :func:`configuration`, which names its section (``dqn``) and
# gives every field a :class:`Rule`. A configuration built in any way (``--set``, ``--config``, an option, a
# sweep grid, the Python API) is checked against its field types and this table before its own
# cross-field checks run: a wrong type or a value out of range is a :class:`ConfigError`, "Expect
# dqn.hidden widths between 1 and …, actually: (0,)". A field without a rule is a programming error,
# caught the moment the module is imported.

MAX_MEMORY = 8 * 2 ** 30
"""The memory one stage may plan to allocate for its networks, buffers and batches (ours: 8 GiB, what a
laptop or a shared node gives one process; the thesis's largest configurations need a few hundred MiB).
A configuration whose estimate (:func:`dqn_bytes`, :func:`vae_bytes`) is larger is refused before
anything is allocated."""
MAX_COUNT = 2 ** 63 - 1
"""A size whose limit is the memory it takes (:func:`check_memory`), not a count of its own: the store's
64-bit integers."""
MAX_STEPS = 10 ** 9
"""Environment steps, buffer rows and similar counts at most (ours: a billion, beyond any run here)."""

_SECTION: contextvars.ContextVar[str | None] = contextvars.ContextVar("abshape_section", default=None)
"""The key prefix a setting is being applied under (``ground`` for LPSA's ``ground.hidden``), so that a
refusal names the key the user typed; a configuration built directly names its class's section."""


@dataclass(frozen=True)
class Rule:
    """One field's range: ``ok(value)`` and the words "Expect {key} …" say for a value outside it."""

    ok: Callable[[Any], bool]
    expect: str
    """With ``{key}``: ``"{key} >= 1"``."""
    say: Callable[[str, Any], str] | None = None
    """The refusal, where not "Expect <expect>, actually: <value>" (a count's limits: ``(key, value) -> text``)."""

    def refusal(self, key: str, value) -> str:
        return self.say(key, value) if self.say else f"Expect {self.expect.format(key=key)}, actually: {value!r}"


def count(low: int = 1, high: int = MAX_EPISODES) -> Rule:
    """An integer ``low … high`` (``high`` :data:`MAX_COUNT`: limited by memory only, as "at least")."""
    if high == MAX_COUNT:
        return Rule(lambda v: low <= v <= high, f"{{key}} >= {low}",
                    lambda key, v: f"{key} must be at least {low}, got {v:,}")
    return Rule(lambda v: low <= v <= high, f"{{key}} between {low:,} and {high:,}",
                lambda key, v: f"{key} must be between {low:,} and {high:,}, got {v:,}")


def real(low: float | None = None, high: float | None = None, *, low_open: bool = False,
         high_open: bool = False) -> Rule:
    """A finite number in the interval the bounds say (``low_open``: ``low`` itself excluded)."""
    def ok(v) -> bool:
        return (math.isfinite(v) and (low is None or (v > low if low_open else v >= low))
                and (high is None or (v < high if high_open else v <= high)))

    if low is None and high is None:
        words = "{key} a finite number"
    elif high is None:
        words = f"{{key}} {'>' if low_open else '>='} {low:g} (a finite number)"
    elif low is None:
        words = f"{{key}} {'<' if high_open else '<='} {high:g}"
    else:
        words = f"{low:g} {'<' if low_open else '<='} {{key}} {'<' if high_open else '<='} {high:g}"
    return Rule(ok, words)


def choice(options: tuple[str, ...]) -> Rule:
    return Rule(lambda v: v in options, f"{{key}} one of {', '.join(options)}")


def optional(rule: Rule) -> Rule:
    """``None`` or a value ``rule`` accepts."""
    return Rule(lambda v: v is None or rule.ok(v), rule.expect + " (or none)")


def each(rule: Rule, *, nonempty: bool = False) -> Rule:
    """A tuple whose every item ``rule`` accepts."""
    return Rule(lambda v: (bool(v) or not nonempty) and all(rule.ok(item) for item in v),
                ("a non-empty list of " if nonempty else "") + rule.expect.replace("{key}", "{key} items"))


TEXT = Rule(lambda v: bool(v.strip()) and "\x00" not in v, "{key} a non-empty text")
ANY_TEXT = Rule(lambda v: "\x00" not in v, "{key} a text without NUL characters")
FLAG = Rule(lambda v: True, "{key} true or false")
SECTION = Rule(lambda v: True, "{key} a configuration section")
WIDTHS = each(count(1, MAX_COUNT))
PROBABILITY = real(0.0, 1.0)
DISCOUNT = real(0.0, 1.0, low_open=True)
STEP_SIZE = real(0.0, 1.0, low_open=True)
POSITIVE = real(0.0, low_open=True)
OMEGA = Rule(lambda v: math.isfinite(v) and v >= 0, "{key} >= 0", lambda key, v: _omega_refusal(v))
DEVICES = Rule(lambda v: v in ("auto", "cpu", "cuda") or (v.startswith("cuda:") and v[5:].isdigit()),
               "{key} one of auto, cpu, cuda (or cuda:N)")


def identifiers(v: tuple[str, ...]) -> bool:
    """Names a goal expression can use: Python identifiers, no keyword (``and``, ``not``), each once."""
    return all(n.isidentifier() and not keyword.iskeyword(n) for n in v) and len(set(v)) == len(v)


NAMES = Rule(identifiers, "{key} distinct identifiers that are no Python keyword (and, or, not, …), e.g. x,velocity")


def configuration(section: str, **rules: Rule):
    """Declare a configuration class's section and every field's rule; its ``__post_init__`` then checks
    the types and the rules first. It goes below ``@dataclass``, which makes ``__init__`` call the
    ``__post_init__`` it finds."""
    def decorate(cls):
        if dataclasses.is_dataclass(cls):
            raise TypeError(f"{cls.__name__}: put @configuration below @dataclass, so that __init__ checks the rules")
        names = set(cls.__dict__.get("__annotations__", {}))
        if names != set(rules):
            raise TypeError(f"{cls.__name__}: every field needs a rule; missing {sorted(names - set(rules))}, "
                            f"unknown {sorted(set(rules) - names)}")
        cls.SECTION, cls.RULES = section, rules
        own = cls.__dict__.get("__post_init__")

        def __post_init__(self) -> None:
            validate(self)
            if own is not None:
                own(self)

        cls.__post_init__ = __post_init__
        return cls

    return decorate


def field_key(config, name: str) -> str:
    """The key a field's refusal names: ``dqn.hidden`` (``ground.hidden`` when set under ``ground``)."""
    prefix = _SECTION.get()
    prefix = type(config).SECTION if prefix is None else prefix
    return f"{prefix}.{name}" if prefix else name


_HINTS: dict[type, dict] = {}


def _hints(cls: type) -> dict:
    """A configuration class's field types, resolved once (every preset builds many instances)."""
    if cls not in _HINTS:
        _HINTS[cls] = get_type_hints(cls)
    return _HINTS[cls]


def validate(config) -> None:
    """Every field of ``config`` of its declared type (lists become tuples, numpy scalars plain numbers) and
    in its declared range."""
    hints = _hints(type(config))
    for f in dataclasses.fields(config):
        key = field_key(config, f.name)
        value = _typed(getattr(config, f.name), hints[f.name], key)
        object.__setattr__(config, f.name, value)
        rule = type(config).RULES[f.name]
        if not rule.ok(value):
            raise ConfigError(rule.refusal(key, value))


def _typed(value, hint, key: str):
    """``value`` as ``hint`` (a configuration's field type) says, or a :class:`ConfigError` naming ``key``."""
    origin, args = get_origin(hint), get_args(hint)
    if origin in (types.UnionType, typing.Union):
        if value is None and type(None) in args:
            return None
        for arg in (a for a in args if a is not type(None)):
            try:
                return _typed(value, arg, key)
            except ConfigError:
                continue
    elif origin is tuple:
        if isinstance(value, (list, tuple)):
            return tuple(_typed(item, args[0], key) for item in value)
        raise ConfigError(f"Expect {key} a list of {_type_name(args[0])}s, e.g. {key}=(1, 2) in Python or "
                          f"{key.rpartition('.')[2]} = [1, 2] in TOML, actually: {value!r}")
    elif dataclasses.is_dataclass(hint):
        if isinstance(value, cast(type, hint)):
            return value
    elif hint is bool:
        if isinstance(value, bool) or type(value).__name__ == "bool_":  # numpy's bool as well
            return bool(value)
    elif hint is int:
        if isinstance(value, numbers.Integral) and not isinstance(value, bool) and type(value).__name__ != "bool_":
            return int(value)
    elif hint is float:
        if isinstance(value, numbers.Real) and not isinstance(value, (bool, numbers.Integral)):
            return float(value)
        if isinstance(value, numbers.Integral) and not isinstance(value, bool) and type(value).__name__ != "bool_":
            return value if isinstance(value, int) else int(value)  # 20 stays 20: stored ids do not change
    elif hint is str:
        if isinstance(value, str):
            return value
    shown = "none or " + " or ".join(_type_name(a) for a in args if a is not type(None)) if origin else _type_name(hint)
    raise ConfigError(f"Expect {key} of type {shown}, actually: {value!r} ({type(value).__name__})")


def _network_bytes(widths: tuple[int, ...], inputs: int = 1, outputs: int = 1) -> int:
    """An MLP's parameters, four times over (weights, gradients, Adam's two moments) and its target copy,
    in float32."""
    sizes = (inputs, *widths, outputs)
    return 5 * 4 * sum((a + 1) * b for a, b in zip(sizes, sizes[1:]))


def dqn_bytes(widths: tuple[int, ...], buffer_size: int, batch_size: int, dimensions: int = 1) -> int:
    """About the memory a DQN of ``widths`` on ``dimensions`` observations takes: its networks (with a target
    copy and Adam's state), its replay buffer (two observations, an action, a reward and a flag per row)
    and a batch's activations forward and backward."""
    return (_network_bytes(widths, dimensions) + buffer_size * (8 * dimensions + 24)
            + 3 * 4 * batch_size * (dimensions + sum(widths)))


VAE_FRAME_FLOATS = 250_000
"""Activations one 64×64×3 frame makes in the VAE, forward, rounded up (ours: 116 000 outputs of its
layers, about doubled by the ReLUs), each kept for the backward pass."""


def vae_bytes(latent: int, batch_size: int) -> int:
    """About the memory the VAE takes: its convolutions (4.3 M parameters), its three latent layers (3 072
    per latent dimension), Adam's state and gradients (×4), and a batch's activations forward and back."""
    return 16 * (4_300_000 + 3 * 1025 * latent) + 2 * 4 * batch_size * (VAE_FRAME_FLOATS + 4 * latent)


def check_memory(what: str, needed: int) -> None:
    """Refuse an estimate beyond :data:`MAX_MEMORY` with the figure."""
    if needed > MAX_MEMORY:
        raise AbshapeError(f"{what} needs about {_size(needed)} of memory; at most {_size(MAX_MEMORY)} (ours, what "
                           "one process may plan on): choose smaller values")


@dataclass(frozen=True)
@configuration("dqn", episodes=count(), learning_rate=POSITIVE, gamma=DISCOUNT, tau=STEP_SIZE,
               epsilon_start=PROBABILITY, epsilon_end=PROBABILITY, hidden=WIDTHS, batch_size=count(1, MAX_STEPS),
               buffer_size=count(1, MAX_COUNT), learning_starts=count(0, MAX_STEPS),
               train_frequency=count(1, MAX_STEPS), max_grad_norm=optional(POSITIVE), eval_every=count(0),
               eval_episodes=count(1), replay_exploration=FLAG, replay_updates=choice(REPLAY_UPDATES),
               exploration_in_budget=FLAG)
class DQNConfig:
    episodes: int = 500
    """Training episodes (Table 4.1)."""
    learning_rate: float = 1e-3
    """Adam step size α (Table 4.1)."""
    gamma: float = 0.995
    """Discount γ (Table 4.1); also the γ of the shaping term."""
    tau: float = 1e-2
    """Soft target update rate τ (Table 4.1): target ← τ·online + (1 − τ)·target after each update."""
    epsilon_start: float = 0.1
    """ε at the first episode (Table 4.1)."""
    epsilon_end: float = 0.01
    """ε at the last episode (Table 4.1); linear in between (§4.3)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths. Ours: Figure 4.3 is lost; two layers of 64 are the usual choice for
    low-dimensional control (SB3's default MLP) and keep an update well under a millisecond."""
    batch_size: int = 64
    """Ours: a common DQN batch size for small control tasks."""
    buffer_size: int = 50_000
    """Ours: half of a 500-episode Mountain Car run, so old exploratory data ages out."""
    learning_starts: int = 1_000
    """Ours: environment steps before the first update, enough for a first batch of varied data."""
    train_frequency: int = 1
    """Ours: one gradient step per environment step, as the thesis's per-step soft update suggests."""
    max_grad_norm: float | None = None
    """Gradient-norm clip, off by default. Ours: the Huber loss already bounds each sample's gradient,
    and the clip costs a fifth of an update on a network this small."""
    eval_every: int = 10
    """Greedy evaluation after every this many training episodes (0: none), on a separate, separately
    seeded, unshaped copy of the task (the trainer's ``eval_env``). Ours: the thesis evaluates on the
    training episodes only; a shaped learner's ε-greedy returns mix exploration into the score, and the
    greedy policy is what a paper compares (SB3's EvalCallback convention). Every 10 episodes gives 50
    points over a 500-episode run; on the control tasks the greedy episodes cost a few per cent of a run
    (no updates). The training run is the same with it on or off, bit for bit."""
    eval_episodes: int = 5
    """Greedy episodes per evaluation, their mean returns recorded. Ours: SB3's EvalCallback default."""
    replay_exploration: bool = False
    """Ours: a method that explores before it trains (UPSA) starts its learner's replay with the
    exploration's ground steps, each reward shaped by the potential solved from them, and makes the
    updates due at those steps (when: :attr:`replay_updates`), so that the steps the exploration spent are
    learnt from as the unshaped learner's first steps are. No effect on a method that does not explore.
    Off by default; on under the automatic rules, with :attr:`exploration_in_budget` (alone, on seeds 0–9
    it failed two more CartPole seeds than without it:
    docs/results-automatic.md#the-learner-replaying-the-exploration-on-the-six-tasks)."""
    replay_updates: str = "before"
    """When the updates due at the replayed steps are made: ``before`` the first episode, at once;
    ``spread``, one after each of the learner's own first steps (beside its own) until all are made (a run
    shorter than that makes fewer), so that no update is made on the exploration's data alone; or
    ``none``: never (the replayed steps fill the replay and count towards ``learning_starts``, and the
    learner makes only its own steps' updates). Ours, ``before`` by default."""
    exploration_in_budget: bool = False
    """Ours: a method that explores counts the exploration's episodes (its budget, ``explore.episodes``) as
    its learner's first ones. The learner trains the rest of :attr:`episodes`, its ε schedule going on from
    the episode the exploration ends at, so that the shaped and the unshaped learner spend one budget of
    episodes and act with one ε at the same episode (a budget no longer than the exploration leaves the
    learner one episode); with :attr:`replay_exploration` it also learns from the exploration's steps.
    On, with the replay, under the automatic rules (docs/results-automatic.md). Why: ε is annealed over
    the episodes, so the ε-greedy returns follow the episode index; a learner whose schedule starts after
    the exploration is a schedule behind at every step, whatever it learnt from the exploration's steps
    (Acrobot: a DQN given 15 random episodes in its replay before its own was as far behind as one that
    never saw them). No effect on a method that does not explore."""

    def __post_init__(self) -> None:  # each field's range is its rule's; here what joins fields
        check(self.batch_size <= self.buffer_size, "batch_size <= buffer_size", (self.batch_size, self.buffer_size))
        key = field_key(self, "hidden").rpartition(".")[0] or "dqn"
        check_memory(f"{key}.hidden={','.join(map(str, self.hidden))} with {key}.buffer_size={self.buffer_size:,}",
                     dqn_bytes(self.hidden, self.buffer_size, self.batch_size))


@dataclass(frozen=True)
@configuration("sb3", n_timesteps=count(1, MAX_STEPS), learning_rate=POSITIVE, batch_size=count(1, MAX_STEPS),
               buffer_size=count(1, MAX_COUNT), learning_starts=count(0, MAX_STEPS), gamma=DISCOUNT,
               target_update_interval=count(1, MAX_STEPS), train_freq=count(1, MAX_STEPS),
               gradient_steps=Rule(lambda v: v == -1 or 1 <= v <= MAX_STEPS, "{key} -1 (as many as steps) or >= 1"),
               exploration_fraction=real(0.0, 1.0, low_open=True), exploration_initial_eps=PROBABILITY,
               exploration_final_eps=PROBABILITY, net_arch=WIDTHS, eval_every=count(0), eval_episodes=count(1),
               replay_exploration=FLAG, replay_updates=choice(SB3_REPLAY_UPDATES), exploration_in_budget=FLAG)
class SB3Config:
    """stable-baselines3's DQN as the learner (``--method sb3dqn``, ``sb3upsa``): a strong baseline of another
    library, shaped through :func:`abshape_cli.api.shaped`. Field for field SB3's ``DQN`` arguments; the
    values per task are rl-baselines3-zoo's tuned ones where the zoo has the task (:data:`abshape_cli.presets.ZOO`)."""

    n_timesteps: int = 100_000
    """Environment steps of training (the zoo's ``n_timesteps``)."""
    learning_rate: float = 6.3e-4
    batch_size: int = 128
    buffer_size: int = 50_000
    learning_starts: int = 0
    gamma: float = 0.99
    """SB3's discount; a shaped run's potential must be solved with the same γ (PBRS keeps the optimal
    policy only then)."""
    target_update_interval: int = 250
    train_freq: int = 4
    gradient_steps: int = -1
    """Gradient steps per rollout (-1: as many as environment steps, SB3's convention)."""
    exploration_fraction: float = 0.12
    """The share of :attr:`n_timesteps` over which ε falls linearly from the initial to the final ε."""
    exploration_initial_eps: float = 1.0
    exploration_final_eps: float = 0.1
    net_arch: tuple[int, ...] = (256, 256)
    eval_every: int = 10
    """Greedy evaluation after every this many training episodes (0: none), as the DQN's ``eval_every``."""
    eval_episodes: int = 5
    replay_exploration: bool = False
    """Ours: as :attr:`DQNConfig.replay_exploration`: a method that explores (``sb3upsa``) puts the
    exploration's ground steps, each reward shaped by the potential solved from them, into SB3's replay
    buffer before the learner's first step. On under the automatic rules."""
    replay_updates: str = "none"
    """Ours: the gradient steps due at the replayed steps (:func:`abshape_cli.pipeline.training.sb3_replay_schedule`).
    ``none`` (the default): SB3 makes none (it trains on its own steps' schedule), as ``dqn.replay_updates =
    none``; at its first step the shaped learner then holds the unshaped one's number of transitions but
    none of its updates. ``before``: they are made before the learner's first step, with the target
    network synced where SB3 would have synced it, as ``dqn.replay_updates = before``."""
    exploration_in_budget: bool = False
    """Ours: as :attr:`DQNConfig.exploration_in_budget`, over steps, since SB3's budget and ε schedule are
    over steps: a method that explores counts the exploration's environment steps among
    :attr:`n_timesteps`; the learner trains the rest, its ε schedule and ``learning_starts`` going on from
    the step the exploration ends at (:func:`abshape_cli.pipeline.training.sb3_learner_config`), so that the
    shaped and the unshaped learner spend one budget of steps and act with one ε at the same step. On under
    the automatic rules."""

    def __post_init__(self) -> None:  # each field's range is its rule's; here what joins fields
        check(self.batch_size <= self.buffer_size, "sb3.batch_size <= sb3.buffer_size",
              (self.batch_size, self.buffer_size))
        if self.replay_updates != "none" and not self.replay_exploration:
            raise AbshapeError(f"sb3.replay_updates={self.replay_updates} makes the updates of replayed exploration "
                               "steps; add --set sb3.replay_exploration=true, or drop it")
        check_memory(f"sb3.net_arch={','.join(map(str, self.net_arch))} with sb3.buffer_size={self.buffer_size:,}",
                     dqn_bytes(self.net_arch, self.buffer_size, self.batch_size))


@dataclass(frozen=True)
@configuration("qlambda", episodes=count(), alpha=STEP_SIZE, lam=PROBABILITY, gamma=DISCOUNT,
               epsilon_start=PROBABILITY, epsilon_end=PROBABILITY)
class QLambdaConfig:
    episodes: int = 1000
    """Episodes per run. The thesis tunes them per map and does not print them (§3.4; 10 000 on Standard
    in Fig 3.4). Ours: 1 000 on every map — unshaped and ω = 1 runs have settled by then on our maps, and
    10 seeds × every abstraction fit in an hour on 2 cores."""
    alpha: float = 0.1
    """Step size α (§3.4)."""
    lam: float = 0.9
    """Trace decay λ (§3.4)."""
    gamma: float = 0.99
    """Discount γ (§3.4); also the γ of the shaping term."""
    epsilon_start: float = 0.5
    """ε at the first episode (§3.4)."""
    epsilon_end: float = 0.05
    """ε at the last episode (§3.4); linear in between, over the run."""


@dataclass(frozen=True)
@configuration("rollouts", env=TEXT, episodes=count(), steps=count(), refresh=count())
class RolloutConfig:
    env: str
    episodes: int = 100
    """Ours: 100 rollouts × 100 steps = 10 000 frames, enough for 5 000 batches of 128 to see each
    frame ~64 times (the thesis does not give the data size)."""
    steps: int = 100
    """Agent steps per rollout (×3 frames: World Models' 300)."""
    refresh: int = 7
    """Agent steps between policy draws (≈ 20 frames, World Models' action_refresh_rate)."""

    def __post_init__(self) -> None:
        check_count(self.episodes * self.steps, "rollout episodes × steps")


@dataclass(frozen=True)
@configuration("vae", latent=count(1, MAX_COUNT), batch_size=count(1, MAX_COUNT), batches=count(),
               learning_rate=POSITIVE, snapshots=each(count()))
class VAEConfig:
    latent: int = 128
    """Latent dimensions (§5.10)."""
    batch_size: int = 128
    """Frames per update (§5.10)."""
    batches: int = 5000
    """Updates (§5.10: 5 000)."""
    learning_rate: float = 1e-4
    """Ours: World Models' Adam step size (the thesis does not give one)."""
    snapshots: tuple[int, ...] = (50, 500, 5000)
    """Batches after which reconstructions are kept (Figs 5.6–5.7)."""

    def __post_init__(self) -> None:
        check_memory(f"the VAE with --latent {self.latent:,} and --batch-size {self.batch_size:,}",
                     vae_bytes(self.latent, self.batch_size))


@dataclass(frozen=True)
@configuration("mdn", hidden=count(1, MAX_COUNT), mixtures=count(1, 1000), sequence_length=count(1, MAX_STEPS),
               batch_size=count(1, MAX_STEPS), learning_rate=POSITIVE, grad_clip=POSITIVE, steps=count())
class MDNRNNConfig:
    """World Models' M, the MDN-RNN (:mod:`abshape_cli.abstraction.mdn_rnn`): architecture and training."""

    hidden: int = 256
    """LSTM units (World Models: ``rnn_size`` 256)."""
    mixtures: int = 5
    """Gaussians per latent dimension (World Models: ``num_mixture`` 5)."""
    sequence_length: int = 32
    """Transitions per training window. Ours: World Models trains on whole episodes (999 transitions);
    our rollouts are 100 agent steps, so a window of 32 (ctallec's ``SEQ_LEN``) gives ~70 distinct
    windows per rollout; shorter episodes are used whole, the rest of the window masked."""
    batch_size: int = 100
    """Windows per update (World Models: 100)."""
    learning_rate: float = 1e-3
    """Adam step size (World Models: 10⁻³, no decay in its CarRacing run)."""
    grad_clip: float = 1.0
    """Each gradient element clipped to ±this (World Models: ``clip_by_value`` at 1.0)."""
    steps: int = 500
    """Updates. Ours: World Models' 4 000 steps of 100 × 999 transitions are ~40 passes over its 10 M
    frames; our paper-profile rollouts hold ~10 000 transitions, which 500 steps of 100 × 32 pass over
    ~160 times; the loss curve (an artifact) shows whether that is enough."""


@dataclass(frozen=True)
@configuration("controller", generations=count(), population=count(2, MAX_STEPS),
               episodes_per_member=count(), sigma0=POSITIVE, mean_episodes=count(0), diagonal=FLAG,
               max_steps=optional(count(1, MAX_STEPS)), episode_timeout_s=optional(POSITIVE))
class ControllerConfig:
    """World Models' C, the linear controller, and its CMA-ES run (:mod:`abshape_cli.agents.world_models`)."""

    generations: int = 1000
    """CMA-ES generations. Ours: the thesis gives a budget of ~24 h, not a count. A generation of 64
    members × 4 episodes + the mean's 4 is 260 full episodes (~87 000 agent steps), ~800 CPU-seconds at
    the ~110 agent steps/s one worker process makes here; 1 000 generations are ~22 h on 10 workers."""
    population: int = 64
    """Members per generation (World Models: 64; the thesis does not say)."""
    episodes_per_member: int = 4
    """Episodes averaged into a member's fitness (thesis §5.13.1; World Models: 16)."""
    sigma0: float = 0.1
    """CMA-ES's initial step size around x₀ = 0 (World Models: ``sigma_init`` 0.1)."""
    mean_episodes: int = 4
    """Episodes of the CMA mean scored each generation, on the members' tracks (ours; 0: none). World
    Models scores its mean every 25 generations; here it is the curve of what CMA-ES has learnt."""
    diagonal: bool = False
    """sep-CMA (a diagonal covariance) instead of the full one. Ours: full, as World Models, since C
    has ~1 000 parameters; the diagonal is for much larger controllers."""
    max_steps: int | None = None
    """Agent steps per episode; ``None``: CarRacing's own 1 000-frame limit (334 agent steps at action
    repeat 3), without the early stop (§5.13.1). A number caps the episodes (the small profile)."""
    episode_timeout_s: float | None = 300.0
    """Ours: an episode still running after this many seconds scores as failed. A full episode takes a
    few seconds on one core; only a stalled rollout reaches 300 s."""

    def __post_init__(self) -> None:
        check_count(self.generations * (self.population * self.episodes_per_member + self.mean_episodes),
                    "CMA-ES episodes (generations × (population × episodes per member + mean episodes))")


@dataclass(frozen=True)
@configuration("explore", env=TEXT, partitions=each(count(1, MAX_ABSTRACT_STATES)),
               explore_partitions=each(count(1, MAX_ABSTRACT_STATES)), episodes=count(),
               action_repeat=count(1, 10 ** 6), names=NAMES, low=each(optional(real())), high=each(optional(real())),
               epsilon=PROBABILITY, range_episodes=count(), bounds=choice(BOUND_RULES),
               bounds_quantile=real(0.0, 0.5, high_open=True), bounds_margin=real(0.0), bounds_ratio=real(1.0),
               abstract_states=count(0, MAX_ABSTRACT_STATES), explore_states=count(0, MAX_ABSTRACT_STATES),
               stop=choice(EXPLORE_STOPS), goal_visits=count(), patience=count(), min_growth=PROBABILITY,
               episode_share=PROBABILITY)
class ExploreConfig:
    env: str
    partitions: tuple[int, ...]
    """Abstract-state bins per dimension (Table 4.1, "Abs. Size"); empty where no preset gives them (then
    ``abstract_states`` chooses them, :attr:`abstract_bins`)."""
    explore_partitions: tuple[int, ...]
    """Exploration-state bins per dimension, coarser (Table 4.1, "Exp. Size"; §4.2.2); empty: chosen by
    ``explore_states``."""
    episodes: int
    """Exploration episodes (Table 4.1, "Exp. Episodes")."""
    action_repeat: int
    """Ground steps per exploratory action (Table 4.1, "Action Rep.", read as the exploration phase's
    repeat: without it exploration never reaches Mountain Car's goal; docs/readings.md)."""
    names: tuple[str, ...]
    """State dimension names, for goal expressions (``x0, x1, …`` where the environment has none)."""
    low: tuple[float | None, ...]
    """Partition bounds per dimension; values outside fall into the edge bins (§4.2.1). ``None`` where
    the observation space is unbounded: the bound is then the range the exploration observed."""
    high: tuple[float | None, ...]
    epsilon: float = 0.1
    """Ours: ε of the least-count exploration policy; the value of the first measurement on Mountain Car
    (docs/readings.md)."""
    range_episodes: int = 10
    """Ours: random-action episodes that measure the observed range: enough to see the states a start-up
    policy reaches. Under ``bounds`` observed or auto they are the exploration's first episodes (at most
    ``episodes`` of them); under ``declared`` they run before exploring, one step per action, and only
    where a bound is ``None``."""
    bounds: str = "declared"
    """The partition's bounds (:mod:`abshape_cli.abstraction.bounds`): ``declared`` (the observation space's
    box, unbounded sides from ``range_episodes`` random episodes: the thesis's domains, whose boxes are
    their state spaces), ``observed`` (every dimension from the visited states) or ``auto`` (ours, the
    default of a task without a preset: the observed range where the box is missing or more than
    ``bounds_ratio`` times wider)."""
    bounds_quantile: float = 0.01
    """Ours (``bounds`` observed or auto): the observed range runs from the q to the 1 − q quantile of the
    visited values, so that one excursion in a thousand steps does not stretch every bin."""
    bounds_margin: float = 0.1
    """Ours (``bounds`` observed or auto): the observed range is widened by this fraction of its width on
    each side, for the states a learner reaches beyond random play."""
    bounds_ratio: float = 2.5
    """Ours (``bounds = auto``): a declared width more than this many times the observed one is replaced by
    the observed range, since then at most 40 % of that dimension's bins hold what the task visits. Under
    10 random episodes (seed 100) the ratio is 3–6 on LunarLander-v3's velocities and angle and 3.2–3.7 on
    Acrobot-v1's velocities (observed), 1.5–2 on Mountain Car's, Puddle World's, Catcher's and CartPole's
    declared bounds (kept)."""
    abstract_states: int = 0
    """Ours: the budget of abstract states that chooses ``partitions`` where they are empty
    (:func:`abshape_cli.abstraction.partition.auto_bins`: ⌊budget^(1/d)⌋ bins per dimension, at least 2);
    0: no automatic partition, the user gives it. A task without a preset takes 2 500, the size of the
    thesis's two-dimensional domains (Table 4.1: 50×50), which their exploration budgets covered."""
    explore_states: int = 0
    """Ours: the budget of exploration states that chooses ``explore_partitions`` where they are empty; 0:
    none. A task without a preset takes 25, the thesis's two-dimensional exploration partition (5×5)."""
    stop: str = "episodes"
    """``episodes``: explore ``episodes`` episodes (Table 4.1; the default, the thesis's). ``coverage``
    (ours, docs/upsa.md): stop once the goal abstract states have been entered ``goal_visits`` times and
    the last ``patience`` episodes grew the abstract states seen by less than ``min_growth``; ``episodes``
    is then the cap."""
    goal_visits: int = 20
    """Ours (``stop = coverage``): entries into goal abstract states before exploration may stop — enough
    that the AMDP holds several ways into the goal, not the one the first lucky episode found."""
    patience: int = 50
    """Ours (``stop = coverage``): the window of episodes over which coverage growth is judged; a tenth of
    Table 4.1's smallest exploration budget."""
    min_growth: float = 0.01
    """Ours (``stop = coverage``): growth of the abstract states seen, over ``patience`` episodes, below
    which coverage counts as stopped (1 %)."""
    episode_share: float = 0.0
    """Ours: where above 0, the exploration is sized by the learner's budget: ``episodes`` becomes
    ⌈share × the learner's training episodes⌉, at least ``range_episodes`` (:class:`ControlPreset` resolves
    it, so a changed ``dqn.episodes`` resizes it and the stored configuration holds the number). 0: the
    ``episodes`` given (Table 4.1). The automatic rules take 0.05 (docs/upsa.md): every exploration step is
    a step of the comparison, spent at a random policy's returns, so a twentieth of the budget costs at most
    about a twentieth of the area under the learning curve, and a goal-free AMDP goes on learning where the
    task ends from the learner's own episodes (:class:`~abshape_cli.shaping.amdp_potential.AMDPPotential`)."""

    def __post_init__(self) -> None:  # each field's range is its rule's; here what joins fields
        d = len(self.low)
        if len(self.names) != d:
            raise AbshapeError(f"--names (explore.names) gives {len(self.names)} names but {self.env} has {d} "
                               f"dimensions; give one name per dimension, e.g. --names "
                               + ",".join(f"x{i}" for i in range(d)))
        check(len(self.high) == d, f"explore.high with {d} bounds (one per dimension, as explore.low)", self.high)
        for name, lo, hi in zip(self.names, self.low, self.high):
            if lo is not None and hi is not None and not lo < hi:
                raise AbshapeError(f"explore.low must be below explore.high on every dimension; on {name} they are "
                                   f"{lo:g} and {hi:g}")
        for option, bins in (("--partitions", self.partitions), ("--explore-partitions", self.explore_partitions)):
            if bins and len(bins) != d:
                raise AbshapeError(
                    f"{option} has {len(bins)} bin counts but {self.env} has {d} dimensions "
                    f"({', '.join(self.names)}); give one count per dimension, e.g. {option} " + ",".join(["10"] * d))
            check_partition(option, bins)

    @property
    def abstract_bins(self) -> tuple[int, ...]:
        """The abstract partition's bins: ``partitions``, or where empty those ``abstract_states`` chooses
        (empty when it is 0)."""
        from abshape_cli.abstraction.partition import auto_bins  # numpy: not loaded for a configuration alone

        return self.partitions or (auto_bins(len(self.names), self.abstract_states) if self.abstract_states else ())

    @property
    def exploration_bins(self) -> tuple[int, ...]:
        """The exploration partition's bins: ``explore_partitions``, or those ``explore_states`` chooses, never
        finer than the abstract partition's on any dimension (empty when neither is known)."""
        if self.explore_partitions:
            return self.explore_partitions
        from abshape_cli.abstraction.partition import auto_bins

        if not self.explore_states or not self.abstract_bins:
            return ()
        return tuple(min(e, a) for e, a in zip(auto_bins(len(self.names), self.explore_states), self.abstract_bins))

    def require_partitions(self, *, exploration: bool = True,
                           options: tuple[str, str] = ("--partitions", "--explore-partitions")) -> None:
        """UPSA needs both partitions, MRL the abstract one (``exploration=False``); a task without a
        preset has none until the user gives them or a budget (``abstract_states``, ``explore_states``)
        chooses them. ``options`` name them as the caller takes them (the API: ``partitions=``)."""
        needed = ((options[0], self.abstract_bins),) + (((options[1], self.exploration_bins),)
                                                        if exploration else ())
        for option, bins in needed:
            if not bins:
                example = (f"{option}({', '.join(['6'] * len(self.names))})" if option.endswith("=") else
                           f"{option} " + ",".join(["6"] * len(self.names)))
                raise AbshapeError(f"{self.env} has no preset partition: give {option} with one bin count per "
                                   f"dimension ({', '.join(self.names)}), e.g. {example}")

    @property
    def bounded(self) -> bool:
        return None not in self.low and None not in self.high


@dataclass(frozen=True)
@configuration("amdp", reward_mode=choice(REWARD_MODES), goal=ANY_TEXT, termination=choice(TERMINATIONS),
               terminal_share=PROBABILITY)
class AMDPConfig:
    reward_mode: str
    """``mean-return`` (Mountain Car, §4.6.4) or ``step-penalty`` (−1 per abstract transition)."""
    goal: str
    """Goal predicate on abstract-state centres (§4.6.1–4.6.3). Empty: a goal-free AMDP (ours,
    :func:`abshape_cli.abstraction.amdp.terminal_states`), whose terminal abstract states are those in which
    exploration episodes terminated, with ``mean-return`` rewards, so that V is the task's own return."""
    termination: str = "states"
    """A goal-free AMDP's ends (ours). ``states``: the abstract states in which exploration episodes
    terminated, V = 0 there. ``end-state``: termination is an abstract action into one END state
    (:func:`abshape_cli.abstraction.amdp.end_state_amdp`), worth the reward of the step that ended the
    episode, and no abstract state is fixed; it removes the trap that V = 0 makes of a place where episodes
    happen to end when the task's returns are negative (docs/upsa.md#the-goal-free-amdps-terminal-trap).
    Default ``states``, the rule the stored results were made with."""
    terminal_share: float = 0.0
    """Ours, ``termination = states`` only: an abstract state is terminal where, of the entries into it (an
    episode starting there or an abstract transition arriving), at least this share ended in an episode
    terminating there. 0 (the default): any state where one exploration episode terminated. A share keeps
    a state where episodes end only now and then (Catcher's paddle against a wall when the last life is
    lost) from being fixed at V = 0, the top of V where the task's returns are negative."""

    @property
    def goal_free(self) -> bool:
        """True without a goal expression: the AMDP's terminal states are where the task terminated."""
        return not self.goal.strip()

    def require_goal(self, env: str) -> None:
        """A goal-free AMDP needs the ground rewards: under a step penalty its terminal states, where the task
        ends, would be the best states even where ending is failure (CartPole, Catcher)."""
        if self.goal_free and self.reward_mode != "mean-return":
            raise AbshapeError(f"{env}: an AMDP without a goal needs --set amdp.reward_mode=mean-return (its "
                               "terminal states are where the task ended, good or bad); or give --goal, a "
                               "condition on the state's dimensions (e.g. --goal \"x0 > 0.5\")")
        if not self.goal_free and self.termination != "states":
            raise AbshapeError(f"{env}: amdp.termination={self.termination} is a rule of an AMDP without a goal; "
                               "drop --goal, or use --set amdp.termination=states")
        if self.terminal_share and (not self.goal_free or self.termination != "states"):
            raise AbshapeError(f"{env}: amdp.terminal_share is a rule of an AMDP without a goal whose terminal "
                               "states are where episodes ended (amdp.termination=states); drop --goal or "
                               "--set amdp.terminal_share=0")


@dataclass(frozen=True)
@configuration("solve", gamma=DISCOUNT, tol=POSITIVE, unseen=choice(UNSEEN_RULES))
class SolveConfig:
    gamma: float
    """Discount of the AMDP: the ground agent's γ (Table 4.1), so that F = γΦ(s') − Φ(s) is PBRS."""
    tol: float = 1e-6
    """Ours: stop when no value rises by more than this; far below any shaping term's size."""
    unseen: str = "worst"
    """Value of abstract states exploration never saw: ``zero`` (thesis §4.3), ``worst`` or ``nearest``
    (the mean value of the nearest valued states in the partition's grid; uniform partitions only).
    Ours: ``worst``, from the evidence in docs/readings.md (0 acts as a false goal under negative rewards)."""


def check_omega(omega: float) -> None:
    """ω scales F = ω(γΦ(s') − Φ(s)): finite, and not negative (a negative ω would pay the learner for moving
    away from the goal; ω = 0 is the unshaped learner)."""
    if not (math.isfinite(omega) and omega >= 0):
        raise AbshapeError(_omega_refusal(omega))


def _omega_refusal(omega: float) -> str:
    if not math.isfinite(omega):
        return f"ω (--omega) must be a finite number, got {omega}"
    return f"ω (--omega) must be at least 0, got {omega}; ω = 0 turns the shaping off"


@dataclass(frozen=True)
@configuration("shaping", omega=OMEGA, scale=choice(POTENTIAL_SCALES), offset=choice(POTENTIAL_OFFSETS),
               clip=choice(POTENTIAL_CLIPS), shape_on=choice(SHAPE_ON), revise=FLAG, action_repeat=count(1, 10 ** 6),
               interpolate=FLAG, loudness=real(0.0), relabel=FLAG)
class ShapingConfig:
    omega: float = 1.0
    """Scale ω of F (Table 4.1: 1 in every domain)."""
    scale: str = "value"
    """Φ's units. ``value``: Φ = V (the thesis). ``auto`` (ours, docs/upsa.md): Φ = c·V with c the ground
    reward one unit of the AMDP's reward stands for — 1 for a ``mean-return`` AMDP, the mean |ground
    reward| over an observed abstract transition for a ``step-penalty`` one — so that Φ, the learner's
    effective initial Q (Wiewiora 2003), is on the scale of the ground returns. Default ``value``: the
    presets are the thesis's settings."""
    offset: str = "none"
    """Φ's offset. ``none``: Φ = c·V (the thesis). ``terminal`` (ours, the default of a task without a
    preset; :func:`abshape_cli.shaping.amdp_potential.potential_offset`): Φ = c·(V − V̄_end), with V̄_end the
    mean of V over the abstract states in which exploration episodes terminated, so that Φ is about 0 where
    the task ends, as PBRS's Φ(terminal) = 0 is; otherwise termination pays −Φ, a bonus for ending where V < 0
    (a failure such as Catcher's last life under a step penalty)."""
    clip: str = "none"
    """Φ's range. ``none``: as solved (the thesis). ``returns`` (ours, the default of a task without a preset;
    :func:`abshape_cli.shaping.amdp_potential.potential_clip`): clipped to the range of the exploration's
    episode returns (and 0), since Φ is the learner's effective initial Q and no Q is beyond the returns
    the task pays; it cuts the values of positive cycles that the AMDP's best-successor choice finds in
    mean ground rewards (LunarLander-v3's own shaping: V up to 2 500 where an episode returns −200)."""
    shape_on: str = "every-step"
    """Ours: shape every transition (standard PBRS); ``abstract-change`` is the thesis's wording (§4.3)."""
    revise: bool = True
    """Ours: add the learner's new abstract transitions to the AMDP and re-solve after each episode
    (§4.3's re-solve, generalised as in §6.4.1) — so states first met in training get real values."""
    action_repeat: int = 1
    """Ours: ground steps per learner action in training; 1, since Table 4.1's repeat is read as the
    exploration phase's (docs/readings.md)."""
    interpolate: bool = False
    """Ours: Φ at a ground state interpolated multilinearly between the values of the abstract states whose
    centres surround it, instead of its own abstract state's value (a constant over each abstract state,
    with a jump at its boundary); uniform partitions only. Off by default and in every preset
    (docs/upsa.md#an-interpolated-potential has the evidence for it)."""
    loudness: float = 0.0
    """Ours: the largest ratio of the potential's step differences γΦ(s') − Φ(s) to the task's rewards, each
    measured as its root mean square over the exploration's ground steps; a louder Φ is scaled down to it
    (:func:`abshape_cli.shaping.amdp_potential.loudness_factor`). 0: no cap (the default and the thesis
    presets'); the automatic rules cap it at :data:`abshape_cli.presets.AUTO_LOUDNESS`
    (docs/upsa.md#a-cap-on-the-potentials-loudness has the evidence)."""
    relabel: bool = False
    """Ours: abshape's DQN keeps the task's reward in its replay and adds F = ω(γΦ(s') − Φ(s)) under the
    *current* potential each time it samples a transition, instead of the F paid when the step was taken; so
    every revision of Φ reaches the transitions stored before it, and one batch never mixes potentials.
    Every-step shaping only. Off by default and in every preset."""

    def __post_init__(self) -> None:  # each field's range is its rule's; here what joins fields
        if self.relabel and self.shape_on != "every-step":
            raise AbshapeError(f"shaping.relabel shapes each sampled transition, which shaping.shape_on="
                               f"{self.shape_on} does not (it shapes where the abstract state changed, along an "
                               "episode): drop one of them")


@dataclass(frozen=True)
@configuration("mrl", alpha=STEP_SIZE)
class MRLConfig:
    alpha: float = 0.1
    """Ours: step size α_v of MRL's TD update over coarse tiles (the papers' values could not be
    recovered, docs/sources.md). The tiles are the preset's abstract partition ("Abs. Size"): MRL's
    "second partition, the same way that we do" (thesis §4.4)."""


@dataclass(frozen=True)
@configuration("amdp", env=TEXT, layout=TEXT, abstraction=choice(ABSTRACTIONS),
               tile=optional(count(1, 10 ** 6)))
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
        if self.abstraction == "tiling":
            check(self.tile is not None, "a tiling's tile size k >= 1", self.tile)
        elif self.tile is not None:
            raise AbshapeError(f"--tiling {self.tile} and --abstraction {self.abstraction} contradict each other; "
                               "give one of them")


# -- what one run of each environment family needs -------------------------------------------------

@dataclass(frozen=True)
@configuration("", explore=SECTION, amdp=SECTION, solve=SECTION, shaping=SECTION, dqn=SECTION, mrl=SECTION,
               sb3=SECTION)
class ControlPreset:
    """A run on a control task (Chapter 4's domains, or any Gymnasium task with a Box observation):
    UPSA's stages, the shaping, the DQN and MRL."""

    explore: ExploreConfig
    amdp: AMDPConfig
    solve: SolveConfig
    shaping: ShapingConfig
    dqn: DQNConfig
    mrl: MRLConfig = MRLConfig()
    sb3: SB3Config = SB3Config()
    """stable-baselines3's DQN, the strong baseline (``sb3dqn``, ``sb3upsa``)."""

    def __post_init__(self) -> None:
        explore = self.explore
        if explore.episode_share > 0:  # the exploration sized by the learner's budget (ExploreConfig)
            episodes = max(explore.range_episodes, math.ceil(round(explore.episode_share * self.dqn.episodes, 9)))
            object.__setattr__(self, "explore", dataclasses.replace(explore, episodes=episodes))
        dqn, dimensions = self.dqn, len(self.explore.names)
        if dqn.replay_exploration and self.shaping.action_repeat != 1:
            raise AbshapeError(f"dqn.replay_exploration=true replays the exploration's ground steps one by one, but "
                               f"the learner holds each action for shaping.action_repeat={self.shaping.action_repeat} "
                               "steps: give --set dqn.replay_exploration=false or --set shaping.action_repeat=1")
        check_memory(f"dqn.hidden={','.join(map(str, dqn.hidden))} with dqn.buffer_size={dqn.buffer_size:,} on "
                     f"{dimensions} dimensions", dqn_bytes(dqn.hidden, dqn.buffer_size, dqn.batch_size, dimensions))

    @property
    def env(self) -> str:
        return self.explore.env


@dataclass(frozen=True)
@configuration("", amdp=SECTION, solve=SECTION, qlambda=SECTION, omega=OMEGA)
class FlagPreset:
    """A Chapter 3 run: the map and its abstraction, value iteration, shaping and Q(λ)."""

    amdp: KnowledgeAMDPConfig
    solve: SolveConfig
    qlambda: QLambdaConfig
    omega: float = 20.0
    """Shaping scale ω (§3.4)."""

    @property
    def env(self) -> str:
        return self.amdp.env


@dataclass(frozen=True)
@configuration("", rollouts=SECTION, vae=SECTION, abstract=SECTION, ground=SECTION, omega=OMEGA,
               mdn=SECTION, controller=SECTION, device=DEVICES)
class LPSAPreset:
    """A Chapter 5 run: the VAE's data and training, the abstract agent, the ground agent, ω, and World
    Models' M and C."""

    rollouts: RolloutConfig
    vae: VAEConfig
    abstract: DQNConfig
    """The abstract agent on stacked latents (Table 5.2, right column)."""
    ground: DQNConfig
    """The ground agent on grey frame stacks (Table 5.2, left column), plain (``dqn``) or shaped (``lpsa``)."""
    omega: float = 2.5e-3
    """Shaping scale ω (Table 5.2)."""
    mdn: MDNRNNConfig = MDNRNNConfig()
    """World Models' M, on the rollouts' latents under the VAE (``worldmodels``)."""
    controller: ControllerConfig = ControllerConfig()
    """World Models' C and its CMA-ES run (``worldmodels``; ``--episodes`` does not apply, it counts
    generations: ``--generations``)."""
    device: str = "auto"
    """Where the CNN ground agent (``dqn``, ``lpsa``) learns: ``auto`` (a GPU when there is one), ``cpu``
    or ``cuda``; resolved before a run is recorded. The abstract agent's MLP stays on the CPU."""

    @property
    def env(self) -> str:
        return self.rollouts.env


AnyPreset = ControlPreset | FlagPreset | LPSAPreset


# -- changing configurations ----------------------------------------------------------------------

def override(config, **changes):
    """``dataclasses.replace`` that ignores ``None`` (an option the user did not give)."""
    return dataclasses.replace(config, **{k: v for k, v in changes.items() if v is not None})


FIXED = ("env", "layout")
"""Fields that say *what* is run, not how: chosen by ``--env`` / ``--map``, never by ``--set``."""


def setting_keys(config) -> list[str]:
    """Every key :func:`apply_settings` accepts for ``config``: ``dqn.learning_rate``, ``omega``, …"""
    keys = []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            keys += [f"{f.name}.{key}" for key in setting_keys(value)]
        elif f.name not in FIXED:
            keys.append(f.name)
    return keys


def apply_settings(config, settings: Mapping[str, Any]):
    """``config`` with each ``"section.field": value`` changed; values may be text (``"128,128"``,
    ``"3e-4"``, ``"none"``) or already typed (from TOML). A bad key or value is a one-line error. The
    settings are applied together: a section is checked once, with all of its changes (``explore.low`` and
    ``explore.high`` moved at once)."""
    changes: dict[str, Any] = {}
    for key, value in settings.items():
        _collect(config, key.split("."), value, key, config, changes)
    return _replace(config, changes, "")


def parse_settings(pairs: list[str], option: str = "--set") -> dict[str, str]:
    """``["dqn.hidden=128,128", …]`` → ``{"dqn.hidden": "128,128", …}``."""
    settings = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise AbshapeError(f"{option} '{pair}' is malformed; write KEY=VALUE, e.g. {option} dqn.learning_rate=3e-4")
        settings[key.strip()] = value.strip()
    return settings


def flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A TOML document's nested tables → dotted keys (``[dqn] hidden = [128, 128]`` → ``dqn.hidden``)."""
    flat: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, Mapping):
            flat |= flatten(value, f"{prefix}{key}.")
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _collect(config, path: list[str], value, key: str, root, changes: dict[str, Any]) -> None:
    """Check ``key`` and coerce ``value`` into ``changes``, nested by section."""
    fields = {f.name: f for f in dataclasses.fields(config)}
    name = path[0]
    if name not in fields or name in FIXED or (len(path) > 1) != dataclasses.is_dataclass(getattr(config, name, None)):
        raise AbshapeError(f"unknown setting '{key}'; valid keys: {', '.join(setting_keys(root))}")
    if len(path) > 1:
        _collect(getattr(config, name), path[1:], value, key, root, changes.setdefault(name, {}))
    else:
        changes[name] = _coerce(value, get_type_hints(type(config))[name], key)


def _replace(config, changes: dict[str, Any], prefix: str):
    """``config`` with ``changes`` (nested by section), each section built (and so checked) once."""
    values = {name: _replace(getattr(config, name), change, f"{prefix}{name}.") if isinstance(change, dict)
              else change for name, change in changes.items()}
    if not values:
        return config
    token = _SECTION.set(prefix.rstrip("."))  # a refusal names the key as typed: ground.hidden
    try:
        return dataclasses.replace(config, **values)
    finally:
        _SECTION.reset(token)


def _coerce(value, hint, key: str):
    """``value`` as the type ``hint`` says (bool, int, float, str, tuples of them, ``X | None``)."""
    origin, args = get_origin(hint), get_args(hint)
    bad = AbshapeError(f"setting '{key}' expects {_type_name(hint)}, got '{value}'")
    if origin in (types.UnionType, typing.Union):
        if value is None or (isinstance(value, str) and value.lower() == "none"):
            if type(None) in args:
                return None
            raise bad
        for arg in (a for a in args if a is not type(None)):
            try:
                return _coerce(value, arg, key)
            except AbshapeError:
                continue
        raise bad
    if origin is tuple:
        items = value.split(",") if isinstance(value, str) else value
        if isinstance(items, (int, float)) and not isinstance(items, bool):
            items = [items]  # TOML's hidden = 128: one item, as --set dqn.hidden=128
        if not isinstance(items, (list, tuple)) or (isinstance(value, str) and not value.strip()):
            raise AbshapeError(f"setting '{key}' expects {_type_name(hint)}, got '{value}'; in TOML a list, e.g. "
                               f"{key.rpartition('.')[2]} = [128, 128]")
        try:
            return tuple(_coerce(item.strip() if isinstance(item, str) else item, args[0], key) for item in items)
        except AbshapeError:
            raise bad from None
    if hint is bool:
        if isinstance(value, bool):
            return value
        text = str(value).lower()
        if text in ("true", "yes", "1", "on"):
            return True
        if text in ("false", "no", "0", "off"):
            return False
        raise bad
    try:
        if hint is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        if hint is int and not isinstance(value, bool) and float(value) == int(float(value)):
            return int(float(value))
        if hint is float and not isinstance(value, bool):
            number = float(value)
            if not math.isfinite(number):
                raise AbshapeError(f"setting '{key}' expects a finite float, got '{value}'")
            return number
        if hint is str and isinstance(value, str):
            return value
    except (TypeError, ValueError, OverflowError):
        pass
    raise bad


def _type_name(hint) -> str:
    origin, args = get_origin(hint), get_args(hint)
    if origin is tuple:
        return f"comma-separated {_type_name(args[0])}s"
    if origin in (types.UnionType, typing.Union):
        return " or ".join("none" if a is type(None) else _type_name(a) for a in args)
    return getattr(hint, "__name__", str(hint))


def parse_seeds(seed: int | None, seeds: str | None) -> list[int]:
    """``--seed 3`` → [3]; ``--seeds 0-9`` → [0..9]; ``--seeds 1,4,7`` → [1, 4, 7]. Seeds are 0 …
    :data:`MAX_SEED`, at most :data:`MAX_SEEDS` of them."""
    if seeds is None:
        chosen = 0 if seed is None else seed
        if not 0 <= chosen <= MAX_SEED:
            raise AbshapeError(f"--seed must be between 0 and {MAX_SEED:,} (2^32 − 1), got {chosen}")
        return [chosen]
    try:
        ranges: list[tuple[int, int]] = []
        for part in seeds.split(","):
            first, _, last = part.partition("-")
            ranges.append((int(first), int(last or first)))
    except ValueError:
        raise AbshapeError(f"seeds '{seeds}' are malformed; write e.g. --seeds 0-9 or --seeds 1,4,7") from None
    if any(last < first for first, last in ranges):
        raise AbshapeError(f"seeds '{seeds}' have a range that ends before it starts; write e.g. --seeds 0-9")
    if min(first for first, _ in ranges) < 0 or max(last for _, last in ranges) > MAX_SEED:
        raise AbshapeError(f"seeds '{seeds}' must be integers between 0 and {MAX_SEED:,} (2^32 − 1), e.g. --seeds 0-9")
    count = sum(last - first + 1 for first, last in ranges)
    if count > MAX_SEEDS:
        raise AbshapeError(f"seeds '{seeds}' are {count:,} seeds; one command trains at most {MAX_SEEDS:,} "
                           "(split them over several commands)")
    return sorted({s for first, last in ranges for s in range(first, last + 1)})
