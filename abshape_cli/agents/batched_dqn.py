"""Seed-batched MLP DQN: S independent seeds of :func:`~abshape_cli.agents.dqn.train_dqn` in one process.

Why: a 2x64 Q-network on a CPU spends most of an update in framework overhead (op dispatch, autograd,
the optimiser's Python), not in arithmetic. Stacking S seeds' weights into [S, …] tensors, one batched
matmul per layer (``torch.baddbmm``/``torch.bmm``), pays that overhead once for all S; the backward pass
is written out (per layer: two matmuls, a bias sum, a ReLU mask) into preallocated stacks, so no autograd
graph is built. One update, one torch thread, batch 64: 0.45-0.6 ms for ``train_dqn``'s, 0.8-1.0 ms here
for 10 seeds and 2.0-2.4 ms for 30. Training Mountain Car (20 000 steps per seed, updates from step
1 000; ``benchmarks/speed/batched_dqn_speed.py``, a shared 2-core Xeon): 1 410 env steps/s for 10 single-seed
runs one after another, 6 100 for 10 seeds batched (4.3x), 7 600 for 30 (5.4x); SB3's DQN 610.

The algorithm is ``train_dqn``'s, seed by seed: its own environment (wrapped by the caller: each may shape
with its own potential), replay, ε schedule by episode, warm-up and update frequency, Huber loss, bootstrap
masked on termination only (a truncation bootstraps), gradient-norm clip, soft target update after each
update, and Adam: the fused kernel ``torch.optim.Adam(fused=True)`` runs, on per-seed views of the stacks
with per-seed step counts (:class:`BatchedLearner` also updates any subset of seeds, each at its own
count). Each env steps on its own; all seeds still playing step in lockstep, each updating when its own step
count says so (the same for all, unless some resumed from checkpoints taken at different points); a seed
that has played its episodes leaves the stacks, the others go on.

Bit for bit: a batched seed *is* the ``train_dqn`` run with that seed. Same initial weights (q_network
after ``torch.manual_seed(seed)``), the same ``default_rng(seed)`` drawn in the same order for ε and
replay, ``env.reset(seed=seed)``, and every float operation the same kernel on the same numbers: MKL
rounds each slice of a ``bmm`` as ``mm`` rounds the matrix; elementwise ops and the reductions over the
batch do not depend on the seed dimension; fused Adam does (a vectorised element and a scalar-tail one
round differently), so it runs on whole stacks only where every seed's slice starts on a 64-element
boundary, on per-seed views elsewhere. Torch 2.13 / MKL 2024.2 / AVX-512: every weight and every
per-episode metric but ``time`` equal ``train_dqn``'s — on Mountain Car at the default settings, 3 seeds
over 100 episodes (``test_batched_dqn.py``, slow) and 30 seeds over 800 updates; seed 0 does not change
with its batch mates. That rests on those kernels, not on a guarantee: the fast tests check it on every
run. ``time`` is what a seed cost: its own environment steps, and its share of the batched updates. MLP
only, on the CPU.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch

from abshape_cli.agents.checkpoint import Checkpoint, restore_env
from abshape_cli.agents.dqn import (
    DQNResult,
    Episodes,
    epsilon_at,
    eval_seed,
    evaluate,
    evaluation_due,
    greedy_action,
    load_metrics,
    new_metrics,
    q_network,
    replay_updates_owed,
    training_state,
    update_due,
    updates_due,
)
from abshape_cli.agents.replay import Batch, SampledShaping, shaped_batch
from abshape_cli.config import DQNConfig
from abshape_cli.errors import check

BETAS = (0.9, 0.999)
EPS = 1e-8
"""torch.optim.Adam's defaults, which :func:`~abshape_cli.agents.dqn.q_learner` uses."""
_NONE = 0  # aten's code for reduction='none'


class BatchedLearner:
    """S MLP Q-learners stacked: online and target weights [S, out, in], biases [S, out], Adam moments
    alike, and each seed's own Adam step count (``counts``; as a float32 tensor too, which the fused kernel
    reads). ``keys``: the state_dict names of :func:`q_network`'s parameters, in order."""

    def __init__(self, params: list[torch.Tensor], target: list[torch.Tensor], exp_avg: list[torch.Tensor],
                 exp_avg_sq: list[torch.Tensor], counts: list[int], keys: list[str]):
        self.params, self.target, self.exp_avg, self.exp_avg_sq = params, target, exp_avg, exp_avg_sq
        self.counts, self.keys = list(counts), keys
        self.step = torch.tensor(self.counts, dtype=torch.float32)
        self.grads = [torch.zeros_like(p) for p in params]
        self.seeds = params[0].shape[0]
        self._stacks = (params, self.grads, exp_avg, exp_avg_sq)
        # per-seed views of every stack, made once: the optimiser can work on these, seed by seed
        self._views = [[[t[s] for t in stack] for s in range(self.seeds)] for stack in self._stacks]
        self._target_views = [[t[s] for t in target] for s in range(self.seeds)]
        self._step_views = [self.step[s] for s in range(self.seeds)]
        self._lists: dict[tuple[int, ...] | None, tuple[list[torch.Tensor], ...]] = {}
        self._scratch: dict[int, dict[str, Any]] = {}

    @classmethod
    def from_networks(cls, networks: list[list[torch.Tensor]], keys: list[str]) -> BatchedLearner:
        """Stack S seeds' parameter lists (W1, b1, W2, b2, …); targets start as copies, Adam at zero."""
        return cls.from_states([{"online": net, "target": net, "adam_step": 0,
                                 "exp_avg": [torch.zeros_like(p) for p in net],
                                 "exp_avg_sq": [torch.zeros_like(p) for p in net]} for net in networks], keys)

    @classmethod
    def from_states(cls, states: list[dict], keys: list[str]) -> BatchedLearner:
        """Stack S seeds' learner states (:func:`~abshape_cli.agents.dqn.learner_state`'s layout)."""
        def stack(name: str) -> list[torch.Tensor]:
            return [torch.stack([state[name][i].detach() for state in states]).contiguous() for i in range(len(keys))]
        return cls(stack("online"), stack("target"), stack("exp_avg"), stack("exp_avg_sq"),
                   [state["adam_step"] for state in states], keys)

    def seed_state(self, s: int) -> dict:
        """Seed ``s``'s learner state, as :func:`~abshape_cli.agents.dqn.learner_state` gives a single one's."""
        return {"online": [p[s].clone() for p in self.params], "target": [p[s].clone() for p in self.target],
                "adam_step": self.counts[s], "exp_avg": [m[s].clone() for m in self.exp_avg],
                "exp_avg_sq": [v[s].clone() for v in self.exp_avg_sq]}

    def select(self, keep: list[int]) -> BatchedLearner:
        """The learner of the seeds at positions ``keep`` only (copies; values unchanged)."""
        index = torch.tensor(keep)
        pick = [[t.index_select(0, index).contiguous() for t in stack]
                for stack in (self.params, self.target, self.exp_avg, self.exp_avg_sq)]
        params, target, exp_avg, exp_avg_sq = pick
        return BatchedLearner(params, target, exp_avg, exp_avg_sq, [self.counts[s] for s in keep], self.keys)

    def state_dict(self, s: int) -> dict[str, torch.Tensor]:
        """Seed ``s``'s online network as :func:`q_network`'s state_dict (what ``train_dqn`` returns)."""
        return {key: p[s].clone() for key, p in zip(self.keys, self.params)}

    def numpy_weights(self, s: int) -> list[np.ndarray]:
        """Seed ``s``'s online weights as numpy arrays sharing the stacks' memory (for greedy_action)."""
        return [p[s].numpy() for p in self.params]

    def _adam_lists(self, seeds: tuple[int, ...] | None) -> tuple[list[torch.Tensor], ...]:
        """(params, grads, m, v, steps) for ``_fused_adam_``: per-seed views of ``seeds``, or with None (every
        seed, all at the same step count) the whole stacks of the parameters whose per-seed size is a
        multiple of 64 elements and per-seed views of the rest. The fused kernel rounds a vectorised element
        and a scalar-tail element differently, so a stack may stand in for its seeds only where each seed's
        slice lies on vector boundaries, as the seed's own tensor does (checked bitwise by the tests)."""
        if seeds not in self._lists:
            if seeds is None:
                whole = [i for i, p in enumerate(self.params) if p[0].numel() % 64 == 0]
                rest = [i for i in range(len(self.params)) if i not in whole]
                lists = [[stack[i] for i in whole] + [per_seed[s][i] for s in range(self.seeds) for i in rest]
                         for stack, per_seed in zip(self._stacks, self._views)]
                steps = [self._step_views[0]] * len(whole) + [self._step_views[s] for s in range(self.seeds)
                                                              for _ in rest]
            else:
                lists = [[t for s in seeds for t in per_seed[s]] for per_seed in self._views]
                steps = [self._step_views[s] for s in seeds for _ in self.params]
            self._lists[seeds] = (*lists, steps)
        return self._lists[seeds]

    def forward(self, params: list[torch.Tensor], obs: torch.Tensor,
                out: list[torch.Tensor] | None = None) -> list[torch.Tensor]:
        """The MLP on [S, B, in]: the ReLU outputs of each hidden layer, then Q [S, B, actions]; into
        ``out`` (such a list of tensors) when given."""
        layers: list[torch.Tensor] = []
        for k, i in enumerate(range(0, len(params), 2)):
            obs = torch.baddbmm(params[i + 1].unsqueeze(1), obs, params[i].transpose(1, 2),
                                out=out[k] if out else None)
            if i < len(params) - 2:
                obs.relu_()
            if out:
                out[k] = obs
            layers.append(obs)
        return out if out else layers

    def _buffers(self, batch: int) -> dict[str, Any]:
        """Every intermediate of an update, allocated once per batch size: a fresh [S, B, 64] tensor per
        op would cost more than the op (glibc maps and unmaps blocks this large on each allocation)."""
        if batch not in self._scratch:
            widths = [p.shape[1] for p in self.params[::2]]
            def stack(*shape: int) -> torch.Tensor:
                return torch.empty((self.seeds, batch, *shape))
            self._scratch[batch] = {"target": [stack(w) for w in widths], "online": [stack(w) for w in widths],
                                    "grad_h": [stack(w) for w in widths[:-1]], "grad_q": stack(widths[-1]),
                                    "grad_out": torch.full((self.seeds, batch), 1.0 / batch)}
        return self._scratch[batch]

    def update(self, obs: torch.Tensor, action: torch.Tensor, reward: torch.Tensor, next_obs: torch.Tensor,
               terminated: torch.Tensor, cfg: DQNConfig, seeds: tuple[int, ...] | None = None) -> torch.Tensor:
        """One gradient step per seed in ``seeds`` (all when None) on its own batch (row s of each
        [S, B, …] tensor); rows of other seeds are computed and discarded. Returns the S Huber losses.
        Same arithmetic as :func:`~abshape_cli.agents.dqn.update` on each seed."""
        buf = self._buffers(obs.shape[1])
        with torch.no_grad():
            # TD target y = r + γ·(1 − terminated)·max_a' Q_target(s', a'), as in dqn.update
            next_q = self.forward(self.target, next_obs, buf["target"])[-1].max(dim=2).values
            td_target = reward + cfg.gamma * (1.0 - terminated) * next_q
            acts = self.forward(self.params, obs, buf["online"])
            action = action.unsqueeze(2)
            q_taken = acts[-1].gather(2, action).squeeze(2)
            losses = torch.nn.functional.smooth_l1_loss(q_taken, td_target, reduction="none").mean(dim=1)
            # d mean-Huber / dQ(s, a) for each seed's own mean: grad_output 1 over a batch of B, as
            # backward() of the per-seed mean loss gives it
            grad_q_taken = torch.ops.aten.smooth_l1_loss_backward(buf["grad_out"], q_taken, td_target, _NONE, 1.0)
            grad = buf["grad_q"].zero_().scatter_add_(2, action, grad_q_taken.unsqueeze(2))
            inputs = [obs, *acts[:-1]]
            for layer in range(len(self.params) // 2 - 1, -1, -1):
                w, x = 2 * layer, inputs[layer]
                torch.bmm(grad.transpose(1, 2), x, out=self.grads[w])
                torch.sum(grad, dim=1, out=self.grads[w + 1])
                if layer:
                    grad_x = torch.bmm(grad, self.params[w], out=buf["grad_h"][layer - 1])
                    grad = torch.ops.aten.threshold_backward.grad_input(grad_x, x, 0, grad_input=grad_x)
            # None: every seed steps, all at the same count, so whole stacks may stand in for their seeds
            if seeds is not None and sorted(seeds) != list(range(self.seeds)):
                seeds = tuple(seeds)
            elif len(set(self.counts)) == 1:
                seeds = None
            else:
                seeds = tuple(range(self.seeds))
            if seeds == ():
                return losses
            for s in range(self.seeds) if seeds is None else seeds:
                if cfg.max_grad_norm is not None:
                    _clip(self._views[1][s], cfg.max_grad_norm)
                self.counts[s] += 1
            if seeds is None:
                self.step.add_(1)
            else:
                for s in seeds:
                    self.step[s] += 1
            params, grads, exp_avg, exp_avg_sq, steps = self._adam_lists(seeds)
            torch._fused_adam_(params, grads, exp_avg, exp_avg_sq, [], steps, lr=cfg.learning_rate,
                               beta1=BETAS[0], beta2=BETAS[1], weight_decay=0.0, eps=EPS, amsgrad=False,
                               maximize=False)
            # soft target update θ' ← θ' + τ(θ − θ'); lerp rounds alike in a stack and in a seed's own tensor
            if seeds is None:
                torch._foreach_lerp_(self.target, self.params, cfg.tau)
            else:
                torch._foreach_lerp_([t for s in seeds for t in self._target_views[s]],
                                     [t for s in seeds for t in self._views[0][s]], cfg.tau)
        return losses


def _greedy(weights: list[np.ndarray]) -> Callable[[np.ndarray], int]:
    return lambda obs: greedy_action(weights, obs)


def _clip(grads: list[torch.Tensor], max_norm: float) -> None:
    """``clip_grad_norm_(…, foreach=True)`` on one seed's gradients: the same norms, coefficient, scaling."""
    total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads, 2)), 2)
    torch._foreach_mul_(grads, torch.clamp(max_norm / (total + 1e-6), max=1.0))


def initial_network(n_inputs: int, n_actions: int, cfg: DQNConfig, seed: int) -> torch.nn.Sequential:
    """The online network ``train_dqn`` starts from with ``seed`` (``q_learner`` builds it first, right
    after ``torch.manual_seed(seed)``)."""
    torch.manual_seed(seed)
    return q_network(n_inputs, n_actions, cfg.hidden)


class _Replay:
    """S uniform replays in stacked arrays [S, capacity, …], each with its own size, position and
    generator; the same contents and the same draws as one :class:`~abshape_cli.agents.replay.ReplayBuffer`
    per seed, gathered for all seeds at once."""

    def __init__(self, seeds: int, capacity: int, obs_shape: tuple[int, ...], rngs: list[np.random.Generator]):
        self.capacity, self.rngs = capacity, rngs
        self.obs = np.zeros((seeds, capacity, *obs_shape), dtype=np.float32)
        self.next_obs = np.zeros((seeds, capacity, *obs_shape), dtype=np.float32)
        self.action = np.zeros((seeds, capacity), dtype=np.int64)
        self.reward = np.zeros((seeds, capacity), dtype=np.float32)
        self.terminated = np.zeros((seeds, capacity), dtype=np.float32)
        self.size = [0] * seeds
        self.position = [0] * seeds

    def add(self, s: int, obs, action: int, reward: float, next_obs, terminated: bool) -> None:
        i = self.position[s]
        self.obs[s, i], self.action[s, i], self.reward[s, i] = obs, action, reward
        self.next_obs[s, i], self.terminated[s, i] = next_obs, terminated
        self.position[s] = (i + 1) % self.capacity
        self.size[s] = min(self.size[s] + 1, self.capacity)

    def sample(self, seeds: list[int], batch_size: int,
               shaping: list[SampledShaping | None] | None = None) -> tuple[torch.Tensor, ...]:
        """One batch per seed in ``seeds`` (replay rows), stacked [len(seeds), B, …] as tensors; the rewards
        of seed s's batch shaped by ``shaping[s]`` where it has one (``train_dqn``'s ``sampled_shaping``)."""
        flat = np.concatenate([self.rngs[s].integers(self.size[s], size=batch_size) + s * self.capacity
                               for s in seeds])
        batch = Batch(*(a.reshape(-1, *a.shape[2:]).take(flat, axis=0).reshape(len(seeds), batch_size, *a.shape[2:])
                        for a in _fields(self)))
        for k, s in enumerate(seeds):
            if shaping is not None and shaping[s] is not None:
                batch.reward[k] = shaped_batch(Batch(*(a[k] for a in batch)), shaping[s]).reward
        return tuple(torch.from_numpy(a) for a in batch)

    def state(self, s: int) -> dict:
        """Seed ``s``'s replay as :meth:`ReplayBuffer.state` gives a single one's (views: encode them at once)."""
        return {"size": self.size[s], "position": self.position[s],
                **{key: a[s, :self.size[s]] for key, a in zip(Batch._fields, _fields(self))}}

    def load_state(self, s: int, state: dict) -> None:
        self.size[s], self.position[s] = state["size"], state["position"]
        for key, a in zip(Batch._fields, _fields(self)):
            a[s, :self.size[s]] = state[key]


def _fields(replay: _Replay) -> tuple[np.ndarray, ...]:
    return replay.obs, replay.action, replay.reward, replay.next_obs, replay.terminated


def train_dqn_batched(envs: list[gym.Env], cfg: DQNConfig, *, seeds: list[int],
                      on_episode: Callable[[int, int], None] | None = None,
                      checkpoints: list[Checkpoint | None] | None = None,
                      eval_envs: list[gym.Env | None] | None = None,
                      replayed: list[Batch | None] | None = None,
                      sampled_shaping: list[SampledShaping | None] | None = None) -> list[DQNResult]:
    """``train_dqn(envs[i], cfg, seed=seeds[i], checkpoint=checkpoints[i], replayed=replayed[i])`` for every
    i, in one process with one batched update per step for all seeds that update.
    ``on_episode(i, episodes_done)`` after each of seed i's episodes. Returns one :class:`DQNResult` per
    seed, in order; ``episodes.time`` is the seed's share of the wall clock: its own action choices and
    environment steps (with any shaping wrapper: seeds of several methods may share a batch), and an even
    share of each step's batched update, so a batched seed's time is what it cost, comparable with a
    single-seed run's.

    Each seed resumes from its own checkpoint (the layout ``train_dqn`` writes, so either trainer resumes
    either's) and saves its own at its episode ends; seeds resumed at different points have different
    step counts, and each updates when its own count says so. ``eval_envs[i]``: seed i's unshaped
    evaluation env (``train_dqn``'s ``eval_env``); its evaluations are ``train_dqn``'s, and the time
    they take is charged to no seed. ``replayed[i]``: seed i's transitions taken before training
    (``train_dqn``'s ``replayed``), replayed and updated on as it does, the time charged to seed i.
    ``sampled_shaping[i]``: the term seed i adds to the rewards it samples (``train_dqn``'s)."""
    check(len(envs) == len(seeds) and len(seeds) >= 1, "one env per seed, at least one",
          (len(envs), len(seeds)))
    n_seeds = len(seeds)
    checkpoints = checkpoints or [None] * n_seeds
    eval_envs = eval_envs or [None] * n_seeds
    replayed = replayed or [None] * n_seeds
    sampled_shaping = sampled_shaping or [None] * n_seeds
    check(len(eval_envs) == n_seeds == len(replayed) == len(sampled_shaping),
          "one evaluation env, replayed batch and sampled shaping (or None) per seed",
          (len(eval_envs), len(replayed), len(sampled_shaping)))
    obs_shape = cast(gym.spaces.Box, envs[0].observation_space).shape
    n_actions = int(cast(gym.spaces.Discrete, envs[0].action_space).n)
    for env in envs:
        check(cast(gym.spaces.Box, env.observation_space).shape == obs_shape
              and int(cast(gym.spaces.Discrete, env.action_space).n) == n_actions,
              "the same observation shape and action count for every seed",
              (env.observation_space.shape, env.action_space))
    n_inputs = int(np.prod(obs_shape))
    nets = [initial_network(n_inputs, n_actions, cfg, seed) for seed in seeds]
    keys = list(nets[0].state_dict())
    rngs = [np.random.default_rng(seed) for seed in seeds]
    replay = _Replay(n_seeds, cfg.buffer_size, obs_shape, rngs)
    metrics = [new_metrics(cfg) for _ in seeds]
    obs = [env.reset(seed=seed)[0] for env, seed in zip(envs, seeds)]
    episode, steps, seconds = [0] * n_seeds, [0] * n_seeds, [0.0] * n_seeds
    n_replayed = [0 if r is None else len(r.action) for r in replayed]
    fresh = [True] * n_seeds  # no checkpoint to resume: the seed replays its transitions first
    learner_states = []
    for s, (net, checkpoint) in enumerate(zip(nets, checkpoints)):
        saved = checkpoint.state if checkpoint else None
        if saved is None:
            params = list(net.parameters())
            learner_states.append({"online": params, "target": params, "adam_step": 0,
                                   "exp_avg": [torch.zeros_like(p) for p in params],
                                   "exp_avg_sq": [torch.zeros_like(p) for p in params]})
            continue
        episode[s], steps[s], seconds[s] = saved["episode"], saved["steps"], saved["seconds"]
        n_replayed[s], fresh[s] = saved.get("replayed", 0), False
        learner_states.append(saved["learner"])
        replay.load_state(s, saved["replay"])
        rngs[s].bit_generator.state = saved["rng"]
        load_metrics(metrics[s], saved["metrics"], episode[s])
        restore_env(envs[s], saved["env"])
        obs[s], _ = envs[s].reset()
    learner = BatchedLearner.from_states(learner_states, keys)
    results: dict[int, DQNResult] = {}  # by seed position, filled as each seed plays its last episode

    active = list(range(n_seeds))  # seeds still playing, in the order of the learner's stacks
    weights = [learner.numpy_weights(k) for k in range(n_seeds)]
    epsilon = [epsilon_at(episode[s], cfg) for s in range(n_seeds)]
    learner_return = [0.0] * n_seeds
    losses: list[list[float]] = [[] for _ in seeds]

    def batched_update(updating: list[int]) -> list[float]:
        """One gradient step for the seeds at ``updating`` (positions in ``active``); their losses by position."""
        sampled = replay.sample([active[k] for k in updating], cfg.batch_size, sampled_shaping)
        if len(updating) == len(active):
            batch, positions = sampled, None
        else:  # the other seeds' rows are computed on zeros and discarded
            batch = tuple(torch.zeros((len(active), *t.shape[1:]), dtype=t.dtype).index_copy_(
                0, torch.tensor(updating), t) for t in sampled)
            positions = tuple(updating)
        b_obs, b_action, b_reward, b_next_obs, b_terminated = batch
        return learner.update(b_obs, b_action, b_reward, b_next_obs, b_terminated, cfg, seeds=positions).tolist()

    last = time.perf_counter()  # each seed's share of the wall clock goes into seconds
    # transitions taken before training, as train_dqn replays them: step t of every seed that has one (no
    # seed has ended yet, so a seed's position in the stacks is its index)
    owed = [replay_updates_owed(n, cfg) for n in n_replayed]
    at_once = cfg.replay_updates == "before"  # else spread (owed) or none
    before = [r if fresh[s] else None for s, r in enumerate(replayed)]
    for t in range(max((len(r.action) for r in before if r is not None), default=0)):
        taking = [s for s, r in enumerate(before) if r is not None and t < len(r.action)]
        for s in taking:
            r = cast(Batch, before[s])
            replay.add(s, r.obs[t], int(r.action[t]), float(r.reward[t]), r.next_obs[t], bool(r.terminated[t]))
            steps[s] += 1
        updating = [s for s in taking if at_once and update_due(steps[s], cfg)]
        if updating:
            batched_update(updating)
        now = time.perf_counter()
        for s in active:  # shared as the main loop shares its batched updates
            seconds[s] += (now - last) / len(active)
        last = now
    while active:
        ended = []
        for k, s in enumerate(active):
            started = time.perf_counter()
            rng = rngs[s]
            if rng.random() < epsilon[s]:
                action = int(rng.integers(n_actions))
            else:
                action = greedy_action(weights[k], obs[s])
            next_obs, reward, terminated, truncated, info = envs[s].step(action)
            reward = float(reward)
            replay.add(s, obs[s], action, reward, next_obs, terminated)
            obs[s] = next_obs
            learner_return[s] += reward
            steps[s] += 1
            if terminated or truncated:
                ended.append((k, s, info))
            own = time.perf_counter() - started  # its action, environment step (and shaping) are its own
            seconds[s] += own
            last += own
        # train_dqn's updates on each seed's own step count (the same for all unless some resumed or
        # replayed): a first round for every seed due one, a second for those due two
        due = [updates_due(steps[s], cfg, n_replayed[s], owed[s]) for s in active]
        for round_ in (1, 2):
            updating = [k for k, n in enumerate(due) if n >= round_]
            if updating:
                seed_losses = batched_update(updating)
                for k in updating:
                    losses[active[k]].append(seed_losses[k])
        now = time.perf_counter()
        for s in active:  # the batched update (and the bookkeeping) is shared
            seconds[s] += (now - last) / len(active)
        last = now
        finished = []
        for k, s, info in ended:
            stats = info.get("episode", {"r": learner_return[s], "l": 0})
            row = (float(stats["r"]), learner_return[s], int(stats["l"]), seconds[s], epsilon[s],
                   float(np.mean(losses[s])) if losses[s] else float("nan"))
            for key, value in zip(Episodes._fields, row):
                metrics[s][key][episode[s]] = value
            episode[s] += 1
            eval_env = eval_envs[s]
            if eval_env is not None and evaluation_due(episode[s], cfg):
                began = time.perf_counter()
                act = _greedy(weights[k])
                metrics[s]["eval_return"][episode[s] - 1] = evaluate(act, eval_env, cfg.eval_episodes,
                                                                     eval_seed(seeds[s], episode[s])).mean()
                last += time.perf_counter() - began  # charged to no seed: the clocks count training only
            checkpoint = checkpoints[s]
            if checkpoint and episode[s] < cfg.episodes and checkpoint.due():
                checkpoint.save(training_state(episode[s], cfg.episodes, steps[s], seconds[s], learner.seed_state(k),
                                               replay.state(s), rngs[s], metrics[s], envs[s],
                                               replayed=n_replayed[s]))
            if on_episode:
                on_episode(s, episode[s])
            if episode[s] == cfg.episodes:
                results[s] = DQNResult(q_network=learner.state_dict(k),
                                       episodes=Episodes(**metrics[s]))
                finished.append(k)
            else:
                obs[s], _ = envs[s].reset()
                epsilon[s] = epsilon_at(episode[s], cfg)
                learner_return[s], losses[s] = 0.0, []
        if finished:  # the finished seeds leave the stacks; the others keep their values
            keep = [k for k in range(len(active)) if k not in finished]
            active = [active[k] for k in keep]
            if active:
                learner = learner.select(keep)
                weights = [learner.numpy_weights(k) for k in range(len(active))]
    return [results[s] for s in range(n_seeds)]
