"""Chapter 5's VAE figures: the loss against training batches (Fig 5.5) and frames beside their
reconstructions after given numbers of batches (Figs 5.6–5.7). Pure plotting: arrays in, PNG bytes out."""

from __future__ import annotations

import io

import numpy as np

from abshape_cli.report.curves import plt, smooth


def _png(fig) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    return buffer.getvalue()


def loss_figure(loss: np.ndarray, reconstruction_error: np.ndarray, kl: np.ndarray) -> bytes:
    """Fig 5.5: per-frame loss (squared error + KL) against batches, raw and smoothed over 50."""
    fig, ax = plt.subplots(figsize=(8, 4.5), constrained_layout=True)
    batches = np.arange(1, len(loss) + 1)
    ax.plot(batches, loss, color="tab:blue", alpha=0.3, linewidth=0.7)
    ax.plot(batches, smooth(loss, 50), color="tab:blue", label="loss (smoothed over 50 batches)")
    ax.plot(batches, smooth(reconstruction_error, 50), color="tab:orange", label="summed squared error")
    ax.plot(batches, smooth(kl, 50), color="tab:green", label="KL")
    ax.set_xlabel("training batch")
    ax.set_ylabel("per frame")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("VAE loss against training batches (Fig 5.5)")
    return _png(fig)


def reconstruction_figure(sample: np.ndarray, reconstructions: np.ndarray, batches: int) -> bytes:
    """Figs 5.6–5.7: the sample frames (top row) and their reconstructions (bottom row)."""
    k = len(sample)
    fig, axes = plt.subplots(2, k, figsize=(1.6 * k, 3.6), constrained_layout=True, squeeze=False)
    for i in range(k):
        for row, image in ((0, sample[i]), (1, reconstructions[i])):
            axes[row, i].imshow(image)
            axes[row, i].set_xticks([])
            axes[row, i].set_yticks([])
    axes[0, 0].set_ylabel("frame")
    axes[1, 0].set_ylabel("reconstruction")
    fig.suptitle(f"after {batches} training batches")
    return _png(fig)
