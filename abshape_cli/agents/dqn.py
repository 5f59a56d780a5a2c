"""Deep Q-Network (Mnih et al. 2015; thesis §2.4, the ground learner of Chapters 4 and 5).

An MLP Q-network (or, with ``frames=True``, Chapter 5's convolutional one on frame stacks, replayed from
a buffer that keeps each frame once), uniform replay, soft (Polyak) target updates with rate τ, an ε-greedy
policy with ε annealed linearly over the episodes (thesis §4.3), the Huber loss, and bootstrapping masked on
termination only. Learning rate, γ, τ and the ε schedule come from thesis Table 4.1 through the
presets; the network width, batch, replay size, warm-up and update frequency are ours (see
:class:`DQNConfig`). One torch thread per process: a network this small gains nothing from more.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, NamedTuple, cast

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from abshape_cli.agents.checkpoint import Checkpoint, env_state, generator_state, restore_env
from abshape_cli.agents.frame_replay import FrameReplay
from abshape_cli.agents.ground_network import ground_greedy_action, ground_network, ground_q_values
from abshape_cli.agents.replay import Batch, ReplayBuffer, SampledShaping, shaped_batch
from abshape_cli.config import DQNConfig
from abshape_cli.errors import check


class Episodes(NamedTuple):
    """Per-episode metrics of a training run (one entry per episode)."""

    episode_return: np.ndarray
    """Unshaped ground return (from RecordEpisodeStatistics, inside any shaping wrapper)."""
    learner_return: np.ndarray
    """Return as the learner saw it (shaped, if a shaping wrapper is on)."""
    length: np.ndarray
    time: np.ndarray
    """Seconds since training began, at the episode's end."""
    epsilon: np.ndarray
    td_loss: np.ndarray
    """Mean Huber loss of the episode's updates (nan before learning starts)."""
    eval_return: np.ndarray
    """Mean unshaped return of the greedy evaluation run right after this training episode
    (:func:`evaluate`, every ``cfg.eval_every`` episodes); nan after the episodes where none ran."""


class Evaluations(NamedTuple):
    """A run's greedy evaluations, in order."""

    episode: np.ndarray
    """Training episodes done when each evaluation ran (1-based: 10 is "after the 10th episode")."""
    mean_return: np.ndarray
    """The mean unshaped return of its ``eval_episodes`` greedy episodes."""


class DQNResult(NamedTuple):
    q_network: dict
    """The online network's state_dict."""
    episodes: Episodes

    @property
    def evaluations(self) -> Evaluations:
        """The evaluations of :attr:`Episodes.eval_return`, without the episodes where none ran."""
        ran = np.flatnonzero(np.isfinite(self.episodes.eval_return))
        return Evaluations(ran + 1, self.episodes.eval_return[ran])


EVAL_STREAM = 0x6576616C
"""Ours: the evaluation env's seeds are drawn from ``SeedSequence([seed, EVAL_STREAM, episode])``, a
stream no training generator draws from (those are ``default_rng(seed)`` and ``env.reset(seed=seed)``)."""


def eval_seed(seed: int, episode: int) -> int:
    """The seed the evaluation after ``episode`` training episodes resets its env with: a function of the
    run's seed and the episode alone, so an evaluation needs no state of its own (a resumed run, a batched
    seed and a one-by-one run evaluate on the same episodes)."""
    return int(np.random.SeedSequence([seed, EVAL_STREAM, episode]).generate_state(1)[0])


def evaluation_due(episodes_done: int, cfg: DQNConfig) -> bool:
    """Whether an evaluation runs once ``episodes_done`` training episodes have ended."""
    return cfg.eval_every > 0 and episodes_done % cfg.eval_every == 0


def evaluate(act: Callable[[Any], int], env: gym.Env, episodes: int, seed: int) -> np.ndarray:
    """The returns of ``episodes`` greedy episodes on ``env`` (unshaped: the task's own rewards), the first
    reset with ``seed`` and the others continuing its generator. ``act``: the trainer's greedy action
    (argmax Q, ties to the first action, as the agent breaks them). Touches nothing of the training run:
    no generator of the learner, replay or training env, no weights."""
    returns = np.zeros(episodes)
    for k in range(episodes):
        obs, _ = env.reset(seed=seed if k == 0 else None)
        done = False
        while not done:
            obs, reward, terminated, truncated, info = env.step(act(obs))
            check("shaping" not in info, "an unshaped evaluation env (the task as made, no shaping wrapper)",
                  "an env whose step adds a shaping term")
            returns[k] += float(reward)
            done = terminated or truncated
    return returns


def q_network(n_inputs: int, n_actions: int, hidden: tuple[int, ...]) -> nn.Sequential:
    sizes = (n_inputs, *hidden)
    layers: list[nn.Module] = []
    for a, b in zip(sizes, sizes[1:]):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers, nn.Linear(sizes[-1], n_actions))


class QLearner(NamedTuple):
    """The online and target Q-networks and the optimiser, with their parameter lists kept once
    (``Module.parameters()`` walks the module tree, a tenth of an update's time if called per step)."""

    online: nn.Module
    target: nn.Module
    optimizer: torch.optim.Optimizer
    online_params: list[torch.Tensor]
    target_params: list[torch.Tensor]
    forward: Callable[[list[torch.Tensor], torch.Tensor], torch.Tensor]
    """The network's forward pass on a parameter list (:func:`q_values` or ``ground_q_values``)."""


def q_learner(n_inputs: int, n_actions: int, cfg: DQNConfig, *, frames: bool = False,
              device: str = "cpu") -> QLearner:
    """An MLP learner on ``n_inputs`` numbers, or with ``frames`` the convolutional one on frame stacks,
    its networks on ``device``."""
    def build():
        return (ground_network(n_actions) if frames else q_network(n_inputs, n_actions, cfg.hidden)).to(device)

    online, target = build(), build()
    target.load_state_dict(online.state_dict())
    # fused Adam: one kernel for all parameters, half the time of the foreach version on the CPU
    optimizer = torch.optim.Adam(online.parameters(), lr=cfg.learning_rate, fused=True)
    return QLearner(online, target, optimizer, list(online.parameters()), list(target.parameters()),
                    ground_q_values if frames else q_values)


def greedy_action(weights: list[np.ndarray], obs: np.ndarray) -> int:
    """argmax_a Q(obs, a) by the network's forward pass in numpy, on arrays that share the torch
    parameters' memory (so they follow every optimiser step). For one observation this is ~6x faster
    than a torch call, and it runs on every environment step. ``weights``: W1, b1, W2, b2, … as in
    :func:`q_network` (Linear layers with ReLU between them)."""
    return int(np.argmax(q_row(weights, obs)))


def q_row(weights: list[np.ndarray], obs: np.ndarray) -> np.ndarray:
    """Q(obs, ·) by the MLP's forward pass in numpy (see :func:`greedy_action`)."""
    h = np.asarray(obs, dtype=np.float32).ravel()
    for i in range(0, len(weights) - 2, 2):
        h = np.maximum(weights[i] @ h + weights[i + 1], 0.0)
    return weights[-2] @ h + weights[-1]


def q_values(params: list[torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
    """The forward pass of :func:`q_network` on its parameter list. Same result as calling the module,
    without nn.Module's per-call hooks: a tenth of an update's time on a network this small."""
    for i in range(0, len(params) - 2, 2):
        obs = torch.relu(nn.functional.linear(obs, params[i], params[i + 1]))
    return nn.functional.linear(obs, params[-2], params[-1])


def update(batch: Batch, learner: QLearner, cfg: DQNConfig) -> float:
    """One gradient step on the Huber TD error; returns the loss."""
    device = learner.online_params[0].device
    obs, action, reward, next_obs, terminated = (torch.from_numpy(x).to(device) for x in batch)
    with torch.no_grad():
        # TD target y = r + γ·(1 − terminated)·max_a' Q_target(s', a')  (Mnih et al. 2015, eq. 2);
        # a truncated transition is not terminated, so it bootstraps
        next_q = learner.forward(learner.target_params, next_obs).max(dim=1).values
        td_target = reward + cfg.gamma * (1.0 - terminated) * next_q
    # Q(s, a) of the actions taken
    q_taken = learner.forward(learner.online_params, obs).gather(1, action.unsqueeze(1)).squeeze(1)
    loss = nn.functional.smooth_l1_loss(q_taken, td_target)
    for p in learner.online_params:  # = optimizer.zero_grad(set_to_none=True), without its profiler hooks
        p.grad = None
    loss.backward()
    if cfg.max_grad_norm is not None:
        nn.utils.clip_grad_norm_(learner.online_params, cfg.max_grad_norm, foreach=True)
    learner.optimizer.step()
    # soft target update θ' ← θ' + τ(θ − θ')
    with torch.no_grad():
        torch._foreach_lerp_(learner.target_params, learner.online_params, cfg.tau)
    return loss.item()


def epsilon_at(episode: int, cfg: DQNConfig) -> float:
    """ε annealed linearly over the episodes (thesis §4.3)."""
    fraction = episode / max(cfg.episodes - 1, 1)
    return cfg.epsilon_start + fraction * (cfg.epsilon_end - cfg.epsilon_start)


def update_due(steps: int, cfg: DQNConfig) -> bool:
    """Whether a gradient step follows the environment step that brought the count to ``steps``."""
    return steps >= cfg.learning_starts and steps % cfg.train_frequency == 0


def updates_due(steps: int, cfg: DQNConfig, replayed: int = 0, owed: int = 0) -> int:
    """Gradient steps after the environment step that brought the count to ``steps``: the learner's own
    (:func:`update_due`), and one more while spread updates of ``replayed`` steps taken before training
    are ``owed`` (:func:`replay_updates_owed`)."""
    return int(update_due(steps, cfg)) + int(steps - replayed <= owed)


def replay_updates_owed(replayed: int, cfg: DQNConfig) -> int:
    """The updates due at ``replayed`` steps taken before training that are spread over the learner's own
    first steps (one extra after each) rather than made at once: all of them under ``replay_updates =
    "spread"``, none under ``"before"`` (made at once) and ``"none"`` (never made)."""
    return sum(update_due(k, cfg) for k in range(1, replayed + 1)) if cfg.replay_updates == "spread" else 0


def learner_state(learner: QLearner) -> dict:
    """The learner's part of a checkpoint: both networks, and Adam's step count and moments per parameter
    (the layout :mod:`~abshape_cli.agents.batched_dqn` saves a seed in, so either trainer resumes either's)."""
    state = [learner.optimizer.state.get(p, {}) for p in learner.online_params]
    step = int(state[0]["step"].item()) if state[0] else 0
    return {"online": [p.detach().cpu().clone() for p in learner.online_params],
            "target": [p.detach().cpu().clone() for p in learner.target_params],
            "adam_step": step,
            "exp_avg": [s["exp_avg"].cpu().clone() if s else torch.zeros_like(p.cpu())
                        for s, p in zip(state, learner.online_params)],
            "exp_avg_sq": [s["exp_avg_sq"].cpu().clone() if s else torch.zeros_like(p.cpu())
                           for s, p in zip(state, learner.online_params)]}


def load_learner_state(learner: QLearner, state: dict) -> None:
    with torch.no_grad():
        for params, saved in ((learner.online_params, state["online"]), (learner.target_params, state["target"])):
            for p, value in zip(params, saved):
                p.copy_(value)
    if state["adam_step"]:
        for p, m, v in zip(learner.online_params, state["exp_avg"], state["exp_avg_sq"]):
            # fused Adam keeps its step as a float32 tensor beside the parameter
            learner.optimizer.state[p] = {"step": torch.tensor(float(state["adam_step"]), device=p.device),
                                          "exp_avg": m.to(p.device).clone(), "exp_avg_sq": v.to(p.device).clone()}


def train_dqn(env: gym.Env, cfg: DQNConfig, *, seed: int, on_episode: Callable[[int], None] | None = None,
              frames: bool = False, device: str = "cpu", checkpoint: Checkpoint | None = None,
              eval_env: gym.Env | None = None, replayed: Batch | None = None,
              sampled_shaping: SampledShaping | None = None) -> DQNResult:
    """Train for ``cfg.episodes`` episodes on ``env`` (shaped or not) and return weights and metrics.
    ``frames``: ``env`` gives stacks of uint8 frames (Chapter 5's ground agent): the convolutional
    network, and a replay that stores each frame once. ``device``: where that network learns (the replay
    stays in host memory; each batch goes over as uint8). The MLP agents stay on the CPU: they act on
    one observation per step, and a GPU round trip costs more than their whole forward pass.
    ``checkpoint``: continue from its state, and save new ones at episode ends as it asks
    (:mod:`~abshape_cli.agents.checkpoint`); the run's metrics are the uninterrupted run's.
    ``eval_env``: the task made as ``env`` was but without shaping; with it, every ``cfg.eval_every``
    episodes :func:`evaluate` plays ``cfg.eval_episodes`` greedy episodes there (``Episodes.eval_return``).
    The training run is the same with or without it, bit for bit, and ``time`` leaves the evaluations out.
    ``replayed``: transitions taken before training (UPSA's exploration, shaped as ``env`` shapes), which the
    replay starts with as if the learner had taken them: each counts as an environment step, and the
    updates due at those steps are made before the first episode (a resumed run has them in its replay),
    with ``cfg.replay_updates = "spread"`` one of them after each of the learner's own first steps, or with
    ``"none"`` not at all. ``sampled_shaping``: a term added to the rewards of every batch the learner samples
    (an ``env`` that returns unshaped rewards and shapes at sampling time, ``PotentialShaping(relabel=True)``)."""
    check(frames or device == "cpu", "device 'cpu' for the MLP agents", device)
    check(not (frames and replayed is not None), "no replayed transitions for the frame-stack agent", "some")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    n_actions = int(cast(gym.spaces.Discrete, env.action_space).n)
    obs_shape = cast(gym.spaces.Box, env.observation_space).shape
    learner = q_learner(int(np.prod(obs_shape)), n_actions, cfg, frames=frames, device=device)
    buffer: FrameReplay | ReplayBuffer
    if frames:
        buffer = FrameReplay(cfg.buffer_size, obs_shape[1:], rng, stack=obs_shape[0])

        def act(obs):
            return ground_greedy_action(learner.online_params, obs)
    else:
        buffer = ReplayBuffer(cfg.buffer_size, obs_shape, rng)
        weights = [p.detach().numpy() for p in learner.online_params]

        def act(obs):
            return greedy_action(weights, obs)

    metrics = new_metrics(cfg)
    start, steps, elapsed = 0, 0, 0.0
    obs, _ = env.reset(seed=seed)
    saved = checkpoint.state if checkpoint else None
    if saved is not None:  # continue where the checkpoint was taken: the end of episode saved["episode"]
        start, steps, elapsed = saved["episode"], saved["steps"], saved["seconds"]
        load_learner_state(learner, saved["learner"])
        buffer.load_state(saved["replay"])
        rng.bit_generator.state = saved["rng"]
        load_metrics(metrics, saved["metrics"], start)
        restore_env(env, saved["env"])
    t0 = time.perf_counter() - elapsed
    n_replayed = saved.get("replayed", 0) if saved is not None else 0 if replayed is None else len(replayed.action)
    owed = replay_updates_owed(n_replayed, cfg)
    if replayed is not None and saved is None:
        for obs_t, action, reward, next_obs, terminated in zip(*replayed):
            buffer.add(obs_t, int(action), float(reward), next_obs, bool(terminated))
            steps += 1
            if cfg.replay_updates == "before" and update_due(steps, cfg):
                update(shaped_batch(buffer.sample(cfg.batch_size), sampled_shaping), learner, cfg)
    for episode in range(start, cfg.episodes):
        if episode:
            obs, _ = env.reset()
        buffer.start_episode(obs)
        epsilon = epsilon_at(episode, cfg)
        losses: list[float]
        info: dict[str, Any]
        learner_return, losses, done, info = 0.0, [], False, {}
        while not done:
            if rng.random() < epsilon:
                action = int(rng.integers(n_actions))
            else:
                action = act(obs)
            next_obs, reward, terminated, truncated, info = env.step(action)
            reward = float(reward)
            buffer.add(obs, action, reward, next_obs, terminated)
            obs, done = next_obs, terminated or truncated
            learner_return += reward
            steps += 1
            for _ in range(updates_due(steps, cfg, n_replayed, owed)):
                losses.append(update(shaped_batch(buffer.sample(cfg.batch_size), sampled_shaping), learner, cfg))
        stats = info.get("episode", {"r": learner_return, "l": 0})
        row = (float(stats["r"]), learner_return, int(stats["l"]), time.perf_counter() - t0, epsilon,
               float(np.mean(losses)) if losses else float("nan"))
        for key, value in zip(Episodes._fields, row):
            metrics[key][episode] = value
        if eval_env is not None and evaluation_due(episode + 1, cfg):
            began = time.perf_counter()
            metrics["eval_return"][episode] = evaluate(act, eval_env, cfg.eval_episodes,
                                                       eval_seed(seed, episode + 1)).mean()
            t0 += time.perf_counter() - began  # the clock counts training only
        if checkpoint and episode + 1 < cfg.episodes and checkpoint.due():
            checkpoint.save(training_state(episode + 1, cfg.episodes, steps, time.perf_counter() - t0,
                                           learner_state(learner), buffer.state(), rng, metrics, env,
                                           replayed=n_replayed))
        if on_episode:
            on_episode(episode + 1)
    state = {key: value.cpu() for key, value in learner.online.state_dict().items()}
    return DQNResult(q_network=state, episodes=Episodes(**metrics))


def new_metrics(cfg: DQNConfig) -> dict[str, np.ndarray]:
    """A run's per-episode metrics before its first episode: zeros, and nan for the evaluations."""
    metrics = {key: np.zeros(cfg.episodes) for key in Episodes._fields}
    metrics["eval_return"][:] = np.nan
    return metrics


def load_metrics(metrics: dict[str, np.ndarray], saved: dict[str, np.ndarray], episodes: int) -> None:
    """A checkpoint's metrics of its first ``episodes`` episodes into ``metrics`` (a metric the checkpoint
    lacks stays as :func:`new_metrics` made it)."""
    for key in Episodes._fields:
        if key in saved:
            metrics[key][:episodes] = saved[key]


def training_state(episode: int, episodes: int, steps: int, seconds: float, learner: dict, replay: dict,
                   rng: np.random.Generator, metrics: dict[str, np.ndarray], env: gym.Env, *,
                   replayed: int = 0) -> dict:
    """A seed's checkpoint after ``episode`` of its ``episodes`` (both trainers write this layout); ``steps``
    counts the ``replayed`` steps taken before training."""
    return {"episode": episode, "episodes": episodes, "steps": steps, "seconds": seconds, "replayed": replayed,
            "learner": learner, "replay": replay, "rng": generator_state(rng), "env": env_state(env),
            "metrics": {key: values[:episode].copy() for key, values in metrics.items()}}
