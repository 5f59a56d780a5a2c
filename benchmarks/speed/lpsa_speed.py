"""Chapter 5's speed and memory numbers: VAE batches/s, ground (CNN) and abstract DQN updates/s, the
encoder's time per frame, and the frame replay's memory per 100 000 transitions.

Each rate is the best of 3 timings of a few dozen calls on random data, one torch thread per process
unless ``--threads``; the memory is exact (arrays allocated, not estimated).
Run on a quiet machine: `python benchmarks/speed/lpsa_speed.py` (add `--device cuda` on a GPU; `--quick`, for
CI: one timing of one or a few calls on batches of 16, and a replay of 1 000 transitions).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli.abstraction.vae import ConvVAE, to_tensor, vae_loss
from abshape_cli.agents.dqn import DQNConfig, q_learner, update
from abshape_cli.agents.frame_replay import FrameReplay
from abshape_cli.agents.replay import Batch
from abshape_cli.shaping.latent import LatentEncoder
from machine import describe
from quick import add_quick


def best_rate(step, calls: int, repeats: int = 3) -> float:
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            step()
        best = max(best, calls / (time.perf_counter() - t0))
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu", help="for the VAE and the ground (CNN) DQN")
    add_quick(parser, "one timing of a few calls, batches of 16")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(describe(), f"torch threads {args.threads}, VAE and ground DQN on {args.device}")
    rng = np.random.default_rng(0)
    calls = 1 if args.device == "cpu" else 10  # a GPU's calls are ~10x faster: time ten times as many
    # batch size, timings (best of), calls per timing of the VAE / ground DQN / abstract DQN / encoder,
    # frame-replay capacity
    if args.quick:
        n, repeats, capacity = 16, 1, 1_000
        vae_calls, ground_calls, abstract_calls, encoder_calls = 1, 2, 10, 10
        print(f"quick mode: batches of {n}, one timing each, timings are not comparable to the full run")
    else:
        n, repeats, capacity = 128, 3, 100_000
        vae_calls, ground_calls, abstract_calls, encoder_calls = 5, 10, 100, 100
    count = f"{capacity:,}".replace(",", " ")

    model = ConvVAE(128).to(args.device)
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-4)
    frames = rng.integers(0, 256, (8 * n, 64, 64, 3), dtype=np.uint8)

    def vae_step():
        x = to_tensor(frames[rng.integers(len(frames), size=n)], args.device)
        recon, mu, logvar = model(x)
        loss = vae_loss(recon, x, mu, logvar)[0]
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()

    print(f"| VAE batches of {n} per second | {best_rate(vae_step, vae_calls * calls, repeats):.2f} |")

    cfg = DQNConfig(batch_size=n, learning_rate=4e-4, gamma=0.95)
    ground = q_learner(0, 20, cfg, frames=True, device=args.device)
    stacks = rng.integers(0, 256, (n, 4, 96, 96), dtype=np.uint8)
    batch = Batch(stacks, rng.integers(20, size=n), rng.random(n, dtype=np.float32), stacks,
                  np.zeros(n, np.float32))
    print(f"| ground (CNN) DQN updates of {n} per second | "
          f"{best_rate(lambda: update(batch, ground, cfg), ground_calls * calls, repeats):.1f} |")
    abstract = q_learner(512, 20, DQNConfig(batch_size=n, hidden=(256, 256)))
    latents = rng.standard_normal((n, 512)).astype(np.float32)
    lbatch = Batch(latents, batch.action, batch.reward, latents, batch.terminated)
    print(f"| abstract DQN updates of {n} per second | "
          f"{best_rate(lambda: update(lbatch, abstract, cfg), abstract_calls, repeats):.0f} |")
    encoder = LatentEncoder({k: v.cpu() for k, v in model.state_dict().items()}, 128)
    frame = rng.integers(0, 256, (96, 96, 3), dtype=np.uint8)
    print(f"| encoder Z_S, frames per second (one at a time, CPU) | "
          f"{best_rate(lambda: encoder(frame), encoder_calls, repeats):.0f} |")

    replay = FrameReplay(capacity, (96, 96), rng)
    naive = capacity * 2 * 4 * 96 * 96 * 4
    print(f"| frame replay, {count} transitions | {replay.nbytes / 1e9:.3f} GB (stacks of float32 for o and o': "
          f"{naive / 1e9:.1f} GB) |")


if __name__ == "__main__":
    main()
