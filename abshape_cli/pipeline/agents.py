"""A trained agent back from the run store, to evaluate and watch: its greedy policy and the observation
pipeline it was trained on, for every method of :data:`abshape_cli.methods.METHODS`.

:func:`agent_from_store` reads a finished training stage (its ``q_network.pt``, ``q_table.npz`` or
``controller.npz``, and the stages it needs beside it: the abstract agent's VAE, World Models' VAE and
MDN-RNN) into an :class:`Agent`; :func:`play` plays greedy episodes of it on an unshaped, separately
seeded environment, optionally rendering frames for a video; :func:`evaluate_stage` records them as an
``evaluate`` stage, the training stage its parent, each episode's return its metrics.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, cast

import gymnasium as gym
import numpy as np

from abshape_cli.agents.dqn import EVAL_STREAM, q_row
from abshape_cli.agents.ground_network import ground_greedy_action
from abshape_cli.config import ControlPreset
from abshape_cli.envs import env_family
from abshape_cli.envs.car_racing import ground_observations
from abshape_cli.envs.make import make_env
from abshape_cli.errors import AbshapeError
from abshape_cli.pipeline.artifacts import load_npz, torch_artifact
from abshape_cli.pipeline.loaders import load
from abshape_cli.store import done_stage, stored_preset
from registry import RunStore

EVALUATE = "evaluate"
"""The stored kind of an evaluation (:func:`evaluate_stage`): its parent the training stage."""


@dataclass
class Agent:
    """A trained agent: ``policy(obs)`` its greedy action on the observations ``make_env()`` gives (the
    pipeline it was trained on, unshaped), ``reset()`` called at each episode's start (World Models'
    memory starts again; Q(λ)'s tie-break generator is seeded by the first episode's seed)."""

    train_id: str
    method: str
    env_id: str
    seed: int
    """The training run's seed."""
    config: dict
    """The training stage's configuration."""
    act: Callable[[Any], int] = field(repr=False)
    build_env: Callable[[str | None], gym.Env] = field(repr=False)
    start: Callable[[int | None], None] = field(default=lambda seed: None, repr=False)

    def policy(self, obs) -> int:
        """The greedy action (argmax Q, ties to the first action; World Models: its controller's action)."""
        return int(self.act(obs))

    def __call__(self, obs) -> int:
        return self.policy(obs)

    def reset(self, seed: int | None = None) -> None:
        """Start an episode (``seed``: the one its environment was reset with, if any)."""
        self.start(seed)

    def make_env(self, render_mode: str | None = None) -> gym.Env:
        """The environment the agent acts on, as it was trained on it but unshaped: the control task (its
        action repeat), the Flag Collection map it learnt, CarRacing's grey frame stacks, the VAE's latent
        stacks (the abstract agent) or raw frames (World Models, without the early stop)."""
        return self.build_env(render_mode)


def default_seed(train_seed: int) -> int:
    """The evaluation's first reset seed when none is given: from ``SeedSequence([seed, EVAL_STREAM, 0])``,
    a stream the training and its own evaluations (episodes ≥ 1) never draw from."""
    return int(np.random.SeedSequence([train_seed, EVAL_STREAM, 0]).generate_state(1)[0])


def _mlp(state: dict) -> Callable[[Any], int]:
    """argmax of an MLP's Q row: our ``q_network`` (``0.weight``, ``0.bias``, …) or SB3's ``q_net``
    (``q_net.0.weight``, …), Linear layers with ReLU between them."""
    weights = [t.detach().cpu().numpy().astype(np.float32) for t in state.values()]
    if len(weights) < 2 or len(weights) % 2 or any(w.ndim != 2 - i % 2 for i, w in enumerate(weights)):
        raise AbshapeError(f"a Q-network of {', '.join(state)} is not an MLP of Linear layers")
    return lambda obs: int(np.argmax(q_row(weights, obs)))


def _control_agent(store: RunStore, stage: dict) -> tuple[Callable, Callable]:
    config = stage["config"]
    act = _mlp(torch_artifact(store, stage["id"], "q_network.pt"))
    if config["method"] in ("sb3dqn", "sb3upsa"):
        repeat = 1  # SB3 learns on the task as made
    else:
        shaping = config.get("shaping", {})
        preset = cast(ControlPreset, stored_preset(store, stage["id"], "train"))  # dqn: the task's own
        repeat = shaping.get("action_repeat") or preset.shaping.action_repeat
    return act, lambda render_mode: make_env(config["env"], action_repeat=int(repeat), render_mode=render_mode)


def _qlambda_agent(store: RunStore, stage: dict) -> tuple[Callable, Callable, Callable]:
    config = stage["config"]
    q = load_npz(store.read_artifact(stage["id"], "q_table.npz"), f"Q table {stage['id']}")["q"]

    def build(render_mode: str | None) -> gym.Env:
        return make_env(config["env"], layout=config["amdp"]["layout"], render_mode=render_mode)

    space = cast(gym.spaces.MultiDiscrete, build(None).observation_space)
    nvec = space.nvec.tolist()
    strides = np.array([int(np.prod(nvec[i + 1:])) for i in range(len(nvec))])
    if int(np.prod(nvec)) != q.shape[0]:
        raise AbshapeError(f"Q table of {stage['id']} has {q.shape[0]} states, its map {int(np.prod(nvec))}")
    rng = [np.random.default_rng(0)]

    def act(obs) -> int:
        row = q[int(np.asarray(obs) @ strides)]
        ties = np.flatnonzero(row == row.max())
        return int(ties[0] if len(ties) == 1 else rng[0].choice(ties))  # Q(λ)'s greedy: ties at random

    def start(seed: int | None) -> None:
        if seed is not None:
            rng[0] = np.random.default_rng(seed)

    return act, build, start


def _ground_agent(store: RunStore, stage: dict) -> tuple[Callable, Callable]:
    params = [t.float().cpu() for t in torch_artifact(store, stage["id"], "q_network.pt").values()]

    def act(obs) -> int:
        return ground_greedy_action(params, obs)

    return act, lambda render_mode: ground_observations(make_env(stage["config"]["env"], render_mode=render_mode))


def _abstract_agent(store: RunStore, stage: dict) -> tuple[Callable, Callable]:
    from abshape_cli.shaping.latent import LatentEncoder, LatentObservations

    act = _mlp(torch_artifact(store, stage["id"], "q_network.pt"))
    vae = load(store, stage["parents"][0], "vae")[1].need("vae")
    encoder = LatentEncoder(vae.weights, vae.latent)
    return act, lambda render_mode: LatentObservations(make_env(stage["config"]["env"], render_mode=render_mode),
                                                       encoder)


def _world_models_agent(store: RunStore, stage: dict) -> tuple[Callable, Callable, Callable]:
    from abshape_cli.abstraction.mdn_rnn import MDNRNN, hidden_state, initial_hidden
    from abshape_cli.agents.world_models import controller_action
    from abshape_cli.shaping.latent import LatentEncoder

    upstream = load(store, stage["parents"][0], "mdn-rnn")[1]
    vae, memory = upstream.need("vae"), upstream.need("mdn")
    encoder, mdn = LatentEncoder(vae.weights, vae.latent), MDNRNN.from_weights(memory.weights)
    params = load_npz(store.read_artifact(stage["id"], "controller.npz"), f"controller {stage['id']}")["best"]
    max_steps = stage["config"].get("controller", {}).get("max_steps")
    memory_state: dict[str, Any] = {}

    def start(seed: int | None) -> None:
        memory_state.update(h=initial_hidden(mdn), lstm=None)

    def act(obs) -> int:
        if not memory_state:
            start(None)
        z = encoder(obs)
        action = int(controller_action(params, z, memory_state["h"]))
        memory_state["h"], memory_state["lstm"] = hidden_state(mdn, z, action, memory_state["lstm"])
        return action

    def build(render_mode: str | None) -> gym.Env:
        env = make_env(stage["config"]["env"], early_stop=False, render_mode=render_mode)  # as C was trained
        return gym.wrappers.TimeLimit(env, int(max_steps)) if max_steps else env

    return act, build, start


_LOADERS: dict[tuple[str, str], Callable[[RunStore, dict], tuple]] = {
    **{("control", m): _control_agent for m in ("dqn", "upsa", "mrl", "sb3dqn", "sb3upsa")},
    ("flag", "qlambda"): _qlambda_agent,
    ("car", "dqn"): _ground_agent,
    ("car", "lpsa"): _ground_agent,
    ("car", "abstract"): _abstract_agent,
    ("car", "worldmodels"): _world_models_agent,
}
"""(environment family, method) → how its stored training becomes a policy and an environment."""


def agent_from_store(store: RunStore, train_id: str) -> Agent:
    """The finished training stage ``train_id`` (an id or a unique prefix) as an :class:`Agent`."""
    stage = done_stage(store, train_id, "train")
    config = stage["config"]
    key = (env_family(config["env"]), config["method"])
    if key not in _LOADERS:
        raise AbshapeError(f"training {stage['id'][:8]} is {config['method']} on {config['env']}, which has no "
                           "stored policy to load")
    act, build, *start = _LOADERS[key](store, stage)
    return Agent(stage["id"], config["method"], config["env"], int(stage["seed"] or config.get("seed", 0)), config,
                 act, build, *start)


class Played(NamedTuple):
    """Greedy episodes of an agent: each one's return (the task's own rewards) and agent steps."""

    returns: np.ndarray
    lengths: np.ndarray


def play(agent: Agent, episodes: int, seed: int, *, frame: Callable[[np.ndarray], None] | None = None,
         video_episodes: int = 1, on_episode: Callable[[int], None] | None = None,
         on_step: Callable[[Any, float, bool], None] | None = None) -> Played:
    """``episodes`` greedy episodes of ``agent`` on a fresh :meth:`Agent.make_env`, the first reset with
    ``seed``, the others continuing its generator. ``frame``: called with each rendered RGB frame of the
    first ``video_episodes`` episodes (the environment then renders ``rgb_array``; the episodes are the
    same). ``on_step(obs, reward, terminated)``: called with each episode's first observation (reward 0)
    and after each of its steps."""
    if frame is not None:  # pygame's renderers draw off screen: no display, no SDL warning on stderr
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    env = agent.make_env("rgb_array" if frame is not None else None)
    returns, lengths = np.zeros(episodes), np.zeros(episodes, dtype=int)
    try:
        for k in range(episodes):
            obs, _ = env.reset(seed=seed if k == 0 else None)
            agent.reset(seed if k == 0 else None)
            if on_step:
                on_step(obs, 0.0, False)
            film = frame if k < video_episodes else None
            if film is not None:
                film(np.asarray(env.render()))
            done = False
            while not done:
                obs, reward, terminated, truncated, _ = env.step(agent.policy(obs))
                returns[k] += float(reward)
                lengths[k] += 1
                done = bool(terminated or truncated)
                if on_step:
                    on_step(obs, float(reward), bool(terminated))
                if film is not None:
                    film(np.asarray(env.render()))
            if on_episode:
                on_episode(k + 1)
    finally:
        env.close()
    return Played(returns, lengths)


def evaluate_stage(store: RunStore, train_id: str, episodes: int, seed: int | None = None, *,
                   video: Path | None = None, video_episodes: int = 1,
                   report: Callable[[str, int, int], None] | None = None) -> dict:
    """Evaluate a finished training stage: ``episodes`` greedy episodes from ``seed`` (default
    :func:`default_seed` of the run's seed), stored as an ``evaluate`` stage (reused where the same
    evaluation is stored already; with ``video`` the episodes are played again for it, the same ones).
    Returns the stage's record with ``returns``, ``lengths`` and ``reused``."""
    from abshape_cli.report.video import open_video

    agent = agent_from_store(store, train_id)
    first = default_seed(agent.seed) if seed is None else seed
    config = {"method": agent.method, "env": agent.env_id, "seed": agent.seed, "episodes": episodes,
              "eval_seed": first}
    done = store.find_done(EVALUATE, config, [agent.train_id])
    label = f"evaluate {agent.method} seed {agent.seed}"

    def tick(k: int) -> None:
        if report:
            report(label, k, episodes)

    if done is not None and video is None:
        record = store.get(done)
        frame = _metrics(store, done)
        return {**record, "returns": frame["return"], "lengths": frame["length"], "reused": True}
    writer = open_video(video, fps=_fps(agent)) if video is not None else None  # a bad path: nothing stored yet
    sid = done or store.start(EVALUATE, config, [agent.train_id], seed=agent.seed)
    try:
        played = play(agent, episodes, first, frame=writer.append if writer else None,
                      video_episodes=video_episodes, on_episode=tick)
        if writer:
            writer.close()
    except BaseException as error:
        if done is None:
            store.fail(sid, f"{type(error).__name__}: {error}",
                       status="interrupted" if isinstance(error, KeyboardInterrupt) else "failed")
        raise
    if done is None:
        store.add_metrics(sid, [{"step": k, "key": key, "value": float(v)} for key, values in
                                (("return", played.returns), ("length", played.lengths)) for k, v in enumerate(values)])
        store.finish(sid, summary=summary(played))
    record = store.get(sid)
    return {**record, "returns": played.returns.tolist(), "lengths": played.lengths.tolist(),
            "reused": done is not None, **({"video": str(video)} if video is not None else {})}


def summary(played: Played) -> dict:
    r = played.returns
    return {"episodes": len(r), "mean_return": float(r.mean()), "std_return": float(r.std()),
            "min_return": float(r.min()), "max_return": float(r.max()), "env_steps": int(played.lengths.sum())}


def _metrics(store: RunStore, stage_id: str) -> dict[str, list[float]]:
    rows = sorted(store.metrics(stage_id), key=lambda r: r["step"])
    return {key: [r["value"] for r in rows if r["key"] == key] for key in ("return", "length")}


def _fps(agent: Agent) -> int:
    """Frames per second of a video of ``agent``: its task's ``render_fps``, over the frames each agent step
    holds (one frame is drawn per agent step)."""
    env = agent.make_env(None)
    try:
        repeat, layer = 1, env
        while True:
            repeat *= int(getattr(layer, "repeat", 1)) if type(layer).__name__ == "ActionRepeat" else 1
            if not isinstance(layer, gym.Wrapper):
                break
            layer = layer.env
        return max(1, round(float(env.metadata.get("render_fps") or 30) / repeat))
    finally:
        env.close()
