"""The convolutional VAE of World Models, with Chapter 5's latent size (thesis §5.10, Fig 5.4;
docs/sources.md: World Models VAE): the encoder is LPSA's abstraction function Z_S.

Encoder: 4 convolutions (kernel 4, stride 2, no padding, ReLU) 3→32→64→128→256 channels, 64→31→14→6→2
pixels, flattened to 1 024, then linear heads for μ and log σ² (latent size 128, §5.10). Decoder: linear
to 1 024 as 1×1×1024, 4 transposed convolutions (kernels 5, 5, 6, 6, stride 2) to 128, 64, 32 and 3
channels, 1→5→13→30→64 pixels, ReLU then a sigmoid. Loss per frame: the summed squared error over
pixels and channels plus the KL divergence to N(0, I) (hardmaru's form, without its free-bits floor:
ours, so the latent keeps what the reconstruction needs).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from abshape_cli.config import VAEConfig
from abshape_cli.errors import check


class ConvVAE(nn.Module):
    def __init__(self, latent: int = 128):
        super().__init__()
        self.encoder = nn.Sequential(
            nn.Conv2d(3, 32, 4, 2), nn.ReLU(), nn.Conv2d(32, 64, 4, 2), nn.ReLU(),
            nn.Conv2d(64, 128, 4, 2), nn.ReLU(), nn.Conv2d(128, 256, 4, 2), nn.ReLU(), nn.Flatten())
        self.mu = nn.Linear(1024, latent)
        self.logvar = nn.Linear(1024, latent)
        self.expand = nn.Linear(latent, 1024)
        self.decoder = nn.Sequential(
            nn.ConvTranspose2d(1024, 128, 5, 2), nn.ReLU(), nn.ConvTranspose2d(128, 64, 5, 2), nn.ReLU(),
            nn.ConvTranspose2d(64, 32, 6, 2), nn.ReLU(), nn.ConvTranspose2d(32, 3, 6, 2), nn.Sigmoid())

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(n, 3, 64, 64) in [0, 1] → μ, log σ² of shape (n, latent)."""
        h = self.encoder(x)
        return self.mu(h), self.logvar(h)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.expand(z).view(-1, 1024, 1, 1))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        mu, logvar = self.encode(x)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        return self.decode(z), mu, logvar


def to_tensor(frames: np.ndarray, device: torch.device | str = "cpu") -> torch.Tensor:
    """(n, 64, 64, 3) uint8 → (n, 3, 64, 64) float in [0, 1]."""
    return torch.as_tensor(frames, device=device).permute(0, 3, 1, 2).float().div_(255.0)


def vae_loss(recon: torch.Tensor, x: torch.Tensor, mu: torch.Tensor, logvar: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Per-frame mean of (summed squared error, KL); their sum is the loss."""
    sse = (recon - x).pow(2).sum(dim=(1, 2, 3)).mean()
    kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(dim=1)).mean()
    return sse + kl, sse, kl


class VAEResult(NamedTuple):
    weights: dict
    loss: np.ndarray
    reconstruction_error: np.ndarray
    kl: np.ndarray
    seconds: np.ndarray
    snapshots: dict[int, np.ndarray]
    """Batch → reconstructions (uint8, (k, 64, 64, 3)) of the fixed sample frames ``sample``."""
    sample: np.ndarray


def train_vae(frames: np.ndarray, cfg: VAEConfig, *, seed: int, device: str = "cpu", samples: int = 8,
              on_batch: Callable[[int], None] | None = None) -> VAEResult:
    """Train on batches drawn uniformly from ``frames`` (§5.10); keep the loss curve and snapshots."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = ConvVAE(cfg.latent).to(device)
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
    sample = frames[rng.choice(len(frames), size=min(samples, len(frames)), replace=False)]
    columns = {key: np.zeros(cfg.batches) for key in ("loss", "reconstruction_error", "kl", "seconds")}
    snapshots: dict[int, np.ndarray] = {}
    t0 = time.perf_counter()
    for batch in range(1, cfg.batches + 1):
        x = to_tensor(frames[rng.integers(len(frames), size=cfg.batch_size)], device)
        recon, mu, logvar = model(x)
        loss, sse, kl = vae_loss(recon, x, mu, logvar)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        for key, value in zip(columns, (loss.item(), sse.item(), kl.item(), time.perf_counter() - t0)):
            columns[key][batch - 1] = value
        if batch in cfg.snapshots or batch == cfg.batches:
            snapshots[batch] = reconstruct(model, sample, device)
        if on_batch:
            on_batch(batch)
    weights = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    return VAEResult(weights=weights, **columns, snapshots=snapshots, sample=sample)


@torch.no_grad()
def reconstruct(model: ConvVAE, frames: np.ndarray, device: str = "cpu") -> np.ndarray:
    """Decode the latent means of ``frames``: (k, 64, 64, 3) uint8."""
    mu, _ = model.encode(to_tensor(frames, device))
    out = model.decode(mu).permute(0, 2, 3, 1).cpu().numpy()
    return np.clip(np.rint(out * 255), 0, 255).astype(np.uint8)


def pick_device(device: str) -> str:
    """``auto`` → ``cuda`` when a GPU is there, else ``cpu``."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    check(device in ("cpu", "cuda") or device.startswith("cuda:"), "device in auto, cpu, cuda", device)
    return device
