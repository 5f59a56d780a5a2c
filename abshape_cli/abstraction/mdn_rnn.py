"""M, World Models' MDN-RNN (Ha & Schmidhuber 2018, "World Models"; thesis §5.5.1, §5.13.1): an LSTM
over the VAE's latents and the actions taken, predicting the next latent as a mixture of Gaussians.

At step t the LSTM reads x_t = [z_t, onehot(a_t)] (z_t: the VAE latent of frame t; a_t: one of the
20 discrete actions, :data:`abshape_cli.envs.car_racing.ACTIONS`) and its output h_{t+1} goes through
one linear layer to, for every latent dimension i, K mixture logits, K means and K log standard
deviations: p(z_{t+1,i} | h_{t+1}) = Σ_k π_ik N(μ_ik, σ_ik²), each dimension its own K-component
mixture of diagonal Gaussians (hardmaru/WorldModelsExperiments, ``carracing/rnn/rnn.py``). The loss is the
negative log-likelihood of z_{t+1} averaged over latent dimensions, steps and sequences (hardmaru's
``reduce_mean``). Training is teacher-forced on windows of consecutive transitions of the stored random
rollouts, Adam, each gradient element clipped to ±``grad_clip`` (hardmaru's ``clip_by_value``).

Where each default comes from (:class:`MDNRNNConfig`): 256 LSTM units, 5 mixtures, batch 100, Adam
10⁻³ and the ±1 clip are World Models' (hardmaru's ``rnn_train.py``); the window of 32 transitions
and the number of steps are ours (World Models trains on whole 1 000-frame episodes; our rollouts are
100 agent steps, §5.10, and far fewer). Ours too: the action enters as a one-hot over the 20 discrete
actions (World Models feeds its 3 continuous controls), the latents are whatever the caller gives
(abshape's encoder Z_S gives the VAE's means; hardmaru samples z ~ N(μ, σ²)), and there is no
reward or done head (World Models' CarRacing model has none either).

The controller (:mod:`abshape_cli.agents.world_models`) reads h step by step through
:func:`hidden_state`. One torch thread per process is the caller's choice (the pipeline sets it).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from abshape_cli.abstraction.vae import ConvVAE, to_tensor
from abshape_cli.config import MDNRNNConfig
from abshape_cli.envs.car_racing import ACTIONS
from abshape_cli.errors import check

N_ACTIONS = len(ACTIONS)
LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)

LSTMState = tuple[torch.Tensor, torch.Tensor]
"""(h, c) of the LSTM, each (1, batch, hidden), as ``nn.LSTM`` takes and returns it."""


class Mixture(NamedTuple):
    """p(z_{t+1} | h_{t+1}): each (batch, steps, latent, mixtures)."""

    log_pi: torch.Tensor
    """Log mixture weights, normalised over the last axis."""
    mu: torch.Tensor
    log_sigma: torch.Tensor


class MDNRNN(nn.Module):
    """The LSTM and the mixture head; :meth:`from_weights` rebuilds one from a stored ``state_dict``."""

    def __init__(self, latent: int, n_actions: int = N_ACTIONS, hidden: int = 256, mixtures: int = 5):
        super().__init__()
        self.latent, self.n_actions, self.hidden, self.mixtures = latent, n_actions, hidden, mixtures
        self.lstm = nn.LSTM(latent + n_actions, hidden, batch_first=True)
        self.head = nn.Linear(hidden, 3 * mixtures * latent)

    @classmethod
    def from_weights(cls, weights: dict, n_actions: int = N_ACTIONS) -> MDNRNN:
        """The model a ``state_dict`` of :func:`train_mdn_rnn` describes (sizes read from its shapes)."""
        four_hidden, inputs = weights["lstm.weight_ih_l0"].shape
        latent = int(inputs) - n_actions
        mixtures = int(weights["head.weight"].shape[0]) // (3 * latent)
        model = cls(latent, n_actions, int(four_hidden) // 4, mixtures)
        model.load_state_dict(weights)
        model.eval()
        return model

    def forward(self, z: torch.Tensor, actions: torch.Tensor,
                state: LSTMState | None = None) -> tuple[Mixture, torch.Tensor, LSTMState]:
        """``z`` (batch, steps, latent) float, ``actions`` (batch, steps) int → the mixture of each next
        latent, the LSTM outputs h (batch, steps, hidden) and the final state."""
        x = torch.cat([z, nn.functional.one_hot(actions.long(), self.n_actions).to(z.dtype)], dim=-1)
        h, state = self.lstm(x, state)
        out = self.head(h).view(*h.shape[:-1], self.latent, 3, self.mixtures)
        log_pi = torch.log_softmax(out[..., 0, :], dim=-1)
        return Mixture(log_pi, out[..., 1, :], out[..., 2, :]), h, state


def nll(mixture: Mixture, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """−log p(target) per latent dimension, averaged over dimensions and (the ``mask``ed) steps.
    ``target`` (batch, steps, latent); ``mask`` (batch, steps), 1 where a step is real."""
    y = target.unsqueeze(-1)
    log_normal = -0.5 * ((y - mixture.mu) * torch.exp(-mixture.log_sigma)) ** 2 - mixture.log_sigma - LOG_SQRT_2PI
    per_dim = -torch.logsumexp(mixture.log_pi + log_normal, dim=-1)  # (batch, steps, latent)
    if mask is None:
        return per_dim.mean()
    return (per_dim.mean(dim=-1) * mask).sum() / mask.sum()


class MDNRNNResult(NamedTuple):
    weights: dict
    """The model's ``state_dict`` (CPU tensors); :meth:`MDNRNN.from_weights` rebuilds it."""
    loss: np.ndarray
    """NLL per latent dimension of each update's batch (nats)."""
    seconds: np.ndarray
    """Seconds since training began, after each update."""


class Windows:
    """Random windows of consecutive transitions (z_t, a_t) → z_{t+1} from per-episode arrays."""

    def __init__(self, latents: Sequence[np.ndarray], actions: Sequence[np.ndarray], length: int):
        check(len(latents) == len(actions), "as many action sequences as latent sequences",
              (len(latents), len(actions)))
        for z, a in zip(latents, actions):
            check(z.ndim == 2 and a.shape == (len(z),), "per episode latents [T, Z] and actions [T]",
                  (z.shape, a.shape))
        kept = [i for i, z in enumerate(latents) if len(z) >= 2]  # one transition at least
        check(bool(kept), "an episode of 2 steps or more", [len(z) for z in latents])
        self.z = torch.as_tensor(np.concatenate([latents[i] for i in kept]), dtype=torch.float32)
        self.a = torch.as_tensor(np.concatenate([actions[i] for i in kept]), dtype=torch.long)
        check(int(self.a.min()) >= 0 and int(self.a.max()) < N_ACTIONS, f"actions in 0..{N_ACTIONS - 1}",
              (int(self.a.min()), int(self.a.max())))
        lengths = np.array([len(latents[i]) for i in kept])
        self.offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        self.transitions = lengths - 1
        self.p = self.transitions / self.transitions.sum()  # each transition equally likely to be drawn
        self.length = length

    def sample(self, rng: np.random.Generator, n: int) -> tuple[torch.Tensor, ...]:
        """``n`` windows: z, a (inputs), z' (targets), mask; each (n, length[, latent])."""
        episode = rng.choice(len(self.p), size=n, p=self.p)
        steps = np.minimum(self.transitions[episode], self.length)
        start = self.offsets[episode] + rng.integers(0, self.transitions[episode] - steps + 1)
        j = np.arange(self.length)
        index = torch.as_tensor(start[:, None] + np.minimum(j, steps[:, None] - 1))
        mask = torch.as_tensor((j < steps[:, None]).astype(np.float32))
        return self.z[index], self.a[index], self.z[index + 1], mask


@torch.no_grad()
def encode_frames(vae: ConvVAE, frames: np.ndarray, batch: int = 256) -> np.ndarray:
    """The VAE's latent means of stored rollout frames ((n, 64, 64, 3) uint8, already
    :func:`~abshape_cli.envs.car_racing.vae_frame`'d) → (n, latent) float32: what
    :class:`~abshape_cli.shaping.latent.LatentEncoder` gives for the 96×96 frames they came from."""
    vae.eval()
    out = [vae.encode(to_tensor(frames[i:i + batch]))[0].numpy() for i in range(0, len(frames), batch)]
    return np.concatenate(out).astype(np.float32) if out else np.zeros((0, vae.mu.out_features), np.float32)


def split_episodes(values: np.ndarray, episode: np.ndarray) -> list[np.ndarray]:
    """Rows of ``values`` grouped by ``episode`` (the rollouts' per-frame episode index), in order: the
    per-episode lists :func:`train_mdn_rnn` takes."""
    check(len(values) == len(episode), "one episode index per row", (len(values), len(episode)))
    return [values[episode == e] for e in np.unique(episode)]


def train_mdn_rnn(latents: Sequence[np.ndarray], actions: Sequence[np.ndarray], cfg: MDNRNNConfig, *,
                  seed: int, on_batch: Callable[[int], None] | None = None) -> MDNRNNResult:
    """Train M on the rollouts: ``latents[e]`` (T_e, Z) the VAE latents of episode e's frames, and
    ``actions[e]`` (T_e,) the action taken at each of them (so frame t+1 followed action t). Windows are
    drawn uniformly over transitions; on the CPU, as the VAE's encoder and the controller are."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    data = Windows(latents, actions, cfg.sequence_length)
    model = MDNRNN(data.z.shape[1], N_ACTIONS, cfg.hidden, cfg.mixtures)
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
    params = list(model.parameters())
    loss_curve, seconds = np.zeros(cfg.steps), np.zeros(cfg.steps)
    t0 = time.perf_counter()
    for step in range(cfg.steps):
        z, a, target, mask = data.sample(rng, cfg.batch_size)
        mixture, _, _ = model(z, a)
        loss = nll(mixture, target, mask)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_value_(params, cfg.grad_clip)
        optimiser.step()
        loss_curve[step], seconds[step] = loss.item(), time.perf_counter() - t0
        if on_batch:
            on_batch(step + 1)
    weights = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    return MDNRNNResult(weights=weights, loss=loss_curve, seconds=seconds)


@torch.no_grad()
def hidden_state(model: MDNRNN, z: np.ndarray, action: int,
                 state: LSTMState | None = None) -> tuple[np.ndarray, LSTMState]:
    """One step of M as the controller uses it: read (z_t, a_t) on top of ``state`` (``None``: the zero
    state of an episode's start) and return h_{t+1} (hidden,) float32 and the new LSTM state. The
    controller's h at an episode's first step is zeros (:func:`initial_hidden`)."""
    x = torch.zeros(1, 1, model.latent + model.n_actions)
    x[0, 0, :model.latent] = torch.as_tensor(np.asarray(z, dtype=np.float32))
    x[0, 0, model.latent + int(action)] = 1.0  # the one-hot of forward(), without its mixture head
    h, state = model.lstm(x, state)
    return h[0, 0].numpy(), state


def initial_hidden(model: MDNRNN) -> np.ndarray:
    """h_0: the zero state, before M has read anything."""
    return np.zeros(model.hidden, dtype=np.float32)
