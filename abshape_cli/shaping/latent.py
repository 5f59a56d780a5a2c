"""Latent Property State Abstraction (thesis §5.8–5.12): the VAE's encoder is the abstraction Z_S, an
abstract DQN learns on stacks of latent states, and its values shape the ground DQN.

- :class:`LatentEncoder`: Z_S(frame) = the VAE encoder's mean μ on the 64×64×3 version of the frame.
- :class:`LatentObservations`: the abstract agent's observation, the latents of the last 4 agent steps
  (t, −3, −6, −9 frames with action repeat 3; 4 × 128 numbers, §5.11).
- :class:`LatentShaping`: r + ω(γ·V(Z(s′)) − V(Z(s))) with V = max_a Q_abstract(Z(s), a) (§5.12,
  ω from Table 5.2), V(terminal) = 0 and no zeroing on truncation, as the PBRS wrapper of Chapter 4 does.
  It sits under the ground agent's grey-scale frame stack and keeps its own latent stack.
"""

from __future__ import annotations

from collections import deque

import gymnasium as gym
import numpy as np
import torch

from abshape_cli.abstraction.vae import ConvVAE, to_tensor
from abshape_cli.agents.dqn import q_row
from abshape_cli.envs.car_racing import vae_frame


class LatentEncoder:
    """Z_S of §5.11: a frame's latent mean under the trained VAE (CPU, one frame at a time)."""

    def __init__(self, weights: dict, latent: int):
        self.model = ConvVAE(latent)
        self.model.load_state_dict(weights)
        self.model.eval()
        self.latent = latent

    @torch.no_grad()
    def __call__(self, frame: np.ndarray) -> np.ndarray:
        mu, _ = self.model.encode(to_tensor(vae_frame(frame[None])))
        return mu[0].numpy()


class LatentStack:
    """The latents of the last ``stack`` frames, the oldest first, padded with the first at a reset."""

    def __init__(self, encoder: LatentEncoder, stack: int = 4):
        self.encoder, self.stack = encoder, stack
        self.frames: deque[np.ndarray] = deque(maxlen=stack)

    def reset(self, frame: np.ndarray) -> np.ndarray:
        z = self.encoder(frame)
        self.frames.extend([z] * self.stack)
        return np.concatenate(self.frames)

    def push(self, frame: np.ndarray) -> np.ndarray:
        self.frames.append(self.encoder(frame))
        return np.concatenate(self.frames)


class LatentObservations(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Observations → the stacked latents (the abstract agent's view of the environment, §5.11).

    Change logs:
        v0.1.0 - first version.
    """

    def __init__(self, env: gym.Env, encoder: LatentEncoder, stack: int = 4):
        gym.utils.RecordConstructorArgs.__init__(self, stack=stack)
        gym.Wrapper.__init__(self, env)
        self.latents = LatentStack(encoder, stack)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (stack * encoder.latent,), np.float32)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return self.latents.reset(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self.latents.push(obs), reward, terminated, truncated, info


class LatentShaping(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Add F = ω(γΦ(s′) − Φ(s)), Φ(s) = max_a Q_abstract(latents of s) (§5.12); ``info`` keeps the rest.

    Change logs:
        v0.1.0 - first version.
    """

    def __init__(self, env: gym.Env, encoder: LatentEncoder, abstract_weights: list[np.ndarray], *,
                 gamma: float, omega: float, stack: int = 4):
        gym.utils.RecordConstructorArgs.__init__(self, gamma=gamma, omega=omega, stack=stack)
        gym.Wrapper.__init__(self, env)
        self.latents = LatentStack(encoder, stack)
        self.weights, self.gamma, self.omega = abstract_weights, gamma, omega
        self._phi = 0.0

    def potential(self, latents: np.ndarray) -> float:
        return float(q_row(self.weights, latents).max())

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._phi = self.potential(self.latents.reset(obs))
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        phi_next = 0.0 if terminated else self.potential(self.latents.push(obs))
        shaping = self.omega * (self.gamma * phi_next - self._phi)
        self._phi = phi_next
        info["raw_reward"], info["shaping"] = reward, shaping
        return obs, reward + shaping, terminated, truncated, info
