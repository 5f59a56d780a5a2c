"""The ground agent's convolutional Q-network on CarRacing (thesis §5.12.1, Fig 5.9).

The thesis gives its shape — two convolutions interleaved with max pooling, a flattening, two fully
connected layers, one output per action — but Fig 5.9's sizes are lost. Ours: 4 grey 96×96 frames →
conv 5×5 stride 2, 16 channels → max-pool 2 → conv 5×5 stride 2, 32 channels → max-pool 2 → 800 → 256 → 20
(96 → 46 → 23 → 10 → 5 pixels): small enough to train on a CPU, the size the thesis's description fits.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


def ground_network(n_actions: int, stack: int = 4) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(stack, 16, 5, 2), nn.ReLU(), nn.MaxPool2d(2),
        nn.Conv2d(16, 32, 5, 2), nn.ReLU(), nn.MaxPool2d(2),
        nn.Flatten(), nn.Linear(32 * 5 * 5, 256), nn.ReLU(), nn.Linear(256, n_actions))


def ground_q_values(params: list[torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
    """The forward pass of :func:`ground_network` on its parameter list; ``obs`` uint8 frames (0–255)."""
    x = obs.float().div(255.0)
    x = F.max_pool2d(F.relu(F.conv2d(x, params[0], params[1], stride=2)), 2)
    x = F.max_pool2d(F.relu(F.conv2d(x, params[2], params[3], stride=2)), 2)
    x = F.relu(F.linear(x.flatten(1), params[4], params[5]))
    return F.linear(x, params[6], params[7])


@torch.no_grad()
def ground_greedy_action(params: list[torch.Tensor], obs: np.ndarray) -> int:
    return int(ground_q_values(params, torch.from_numpy(np.asarray(obs))[None].to(params[0].device)).argmax())
