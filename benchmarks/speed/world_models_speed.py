"""World Models' speed: MDN-RNN training sequences/s, controller episodes/s on CarRacing in
1 and 2 worker processes (the parallel efficiency), and CMA-ES's own cost per generation by the size
of the controller.

- **M**: ``train_mdn_rnn`` on random latents of 20 rollouts × 100 steps, latent 128 (the thesis's VAE)
  and 32 (World Models'), 256 LSTM units, 5 mixtures, windows of 32, batches of 100, one torch thread;
  the rate leaves out the first update.
- **C**: one CMA-ES generation of ``train_controller`` on ``abshape/CarRacingDiscrete-v0`` without the
  early stop, with an untrained VAE (latent 128) and MDN-RNN (256 units), every episode capped at
  ``--steps`` agent steps, each episode one task of an executor as ``train --method worldmodels --jobs N``
  runs them (``executors.TaskMap``: the evaluator travels with every task, each worker builds its models
  once): in this process (``--jobs 1``) and on a pool of 1 and of 2 worker processes (one torch thread
  each). Each runs a first generation to warm up; the timing is the second. Efficiency = rate(2) / (2 ×
  rate(1)). Also the size of the evaluator every task carries, and the time to pickle it.
- **CMA-ES**: seconds per ``ask`` + ``tell`` (population 64, dummy fitness) for C's sizes: 867 (World
  Models' z 32 + h 256, 3 outputs), 1 155 (z 128, 3 outputs), 7 700 (z 128, 20 logits), full and
  diagonal (sep-CMA) covariance; the full 7 700 (a 0.47 GB covariance) only without ``--quick``.

Run: ``python benchmarks/speed/world_models_speed.py`` (a few minutes); ``--quick`` (well under a minute):
small batches, 20-step episodes, a population of 4.
"""

from __future__ import annotations

import argparse
import os
import pickle
import time

import numpy as np
import torch

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
import abshape_cli  # noqa: F401  (registers abshape/CarRacingDiscrete-v0)
from abshape_cli.abstraction.mdn_rnn import MDNRNN, train_mdn_rnn
from abshape_cli.abstraction.vae import ConvVAE
from abshape_cli.agents.world_models import (
    EpisodeEvaluator,
    Randn,
    controller_size,
    failed_episode,
    train_controller,
)
from abshape_cli.config import ControllerConfig, MDNRNNConfig
from abshape_cli.executors import InlineExecutor, PoolExecutor, TaskMap
from machine import describe
from quick import add_quick, pick


def mdn_rate(latent: int, cfg: MDNRNNConfig) -> float:
    """Training sequences (windows) per second, the first update left out."""
    rng = np.random.default_rng(0)
    latents = [rng.normal(size=(100, latent)).astype(np.float32) for _ in range(20)]
    actions = [rng.integers(20, size=100) for _ in range(20)]
    result = train_mdn_rnn(latents, actions, cfg, seed=0)
    return cfg.batch_size * (cfg.steps - 1) / float(result.seconds[-1] - result.seconds[0])


def controller_rate(evaluator: EpisodeEvaluator, cfg: ControllerConfig,
                    workers: int | None) -> tuple[float, float, float]:
    """Episodes and agent steps per second of a generation's tasks, through ``workers`` processes (None:
    this one), and (in this process only, else NaN) the CPU seconds per episode, which a busy machine
    changes less."""
    n = controller_size(evaluator.latent, 256)
    two = ControllerConfig(**{**cfg.__dict__, "generations": 2})
    tasks = TaskMap(lambda: InlineExecutor() if workers is None else PoolExecutor(workers), failed_episode,
                    task_timeout_s=cfg.episode_timeout_s)
    t0 = time.process_time()
    result = train_controller(evaluator, n, two, seed=0, map_fn=tasks)
    tasks.close()
    cpu = (time.process_time() - t0) / float(result.generations.episodes[-1]) if workers is None else float("nan")
    g = result.generations
    assert (g.failures == 0).all(), "an episode failed"
    seconds = float(g.time[1] - g.time[0])
    return float(g.episodes[1] - g.episodes[0]) / seconds, float(g.env_steps[1] - g.env_steps[0]) / seconds, cpu


def cma_seconds(n: int, diagonal: bool, generations: int) -> float:
    """Seconds per ask + tell at population 64, after a first generation."""
    import cma

    options = {"popsize": 64, "randn": Randn(0), "seed": np.nan, "CMA_diagonal": diagonal, "verbose": -9,
               "verb_disp": 0, "verb_log": 0, "signals_filename": ""}
    es = cma.CMAEvolutionStrategy(np.zeros(n), 0.1, options)
    rng = np.random.default_rng(0)
    times = []
    for _ in range(generations + 1):
        t0 = time.perf_counter()
        asked = es.ask()
        es.tell(asked, list(rng.normal(size=64)))
        times.append(time.perf_counter() - t0)
    return float(np.mean(times[1:]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=None, help="agent steps per episode: 100 (--quick: 20)")
    add_quick(parser, "small batches, short episodes (well under a minute)")
    args = parser.parse_args()
    quick = args.quick
    steps = pick(args.steps, quick, 20, 100)
    torch.set_num_threads(1)
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"machine: {describe()}, torch {torch.__version__}, one torch thread per process; load average {load}")
    if quick:
        print("quick mode: small batches and short episodes, timings are not comparable to the full run")

    mdn = MDNRNNConfig(batch_size=16, steps=4) if quick else MDNRNNConfig(batch_size=100, steps=21)
    print(f"\n| MDN-RNN (256 units, 5 mixtures, windows of {mdn.sequence_length}, batch {mdn.batch_size}) "
          "| sequences/s | transitions/s |")
    print("|---|---:|---:|")
    for latent in (128, 32):
        rate = mdn_rate(latent, mdn)
        print(f"| latent {latent} | {rate:.1f} | {rate * mdn.sequence_length:,.0f} |")

    torch.manual_seed(0)
    evaluator = EpisodeEvaluator(ConvVAE(128).state_dict(), 128, MDNRNN(128).state_dict(), max_steps=steps)
    population = 4 if quick else 8
    cfg = ControllerConfig(population=population, episodes_per_member=2, mean_episodes=0, max_steps=steps)
    tasks = population * 2
    print(f"\n| controller on CarRacing ({steps}-step episodes, {tasks} per generation) | episodes/s "
          "| agent steps/s | parallel efficiency | CPU s per episode |")
    print("|---|---:|---:|---:|---:|")
    here, here_steps, cpu = controller_rate(evaluator, cfg, None)
    print(f"| this process (--jobs 1) | {here:.2f} | {here_steps:.0f} | | {cpu:.2f} |")
    one, one_steps, _ = controller_rate(evaluator, cfg, 1)
    print(f"| 1 worker process | {one:.2f} | {one_steps:.0f} | | |")
    two, two_steps, _ = controller_rate(evaluator, cfg, 2)
    print(f"| 2 worker processes | {two:.2f} | {two_steps:.0f} | {two / (2 * one):.2f} | |")
    t0 = time.perf_counter()
    sent = pickle.dumps(evaluator)
    print(f"(the evaluator each task carries: {len(sent) / 1e6:.1f} MB, pickled in "
          f"{(time.perf_counter() - t0) * 1e3:.1f} ms)")
    print(f"(load average after: {', '.join(f'{x:.2f}' for x in os.getloadavg())}; on a machine busy with "
          "other work the efficiency measures the contention, not the code)")

    sizes = [(867, "z 32 + h 256, 3 outputs"), (1155, "z 128 + h 256, 3 outputs"), (7700, "z 128 + h 256, 20 logits")]
    generations = 2 if quick else 5
    print("\n| CMA-ES, population 64 | parameters | s per generation, full | s per generation, diagonal |")
    print("|---|---:|---:|---:|")
    for n, what in sizes:
        full = cma_seconds(n, False, generations) if (n < 5000 or not quick) else float("nan")
        diagonal = cma_seconds(n, True, generations)
        shown = "–" if np.isnan(full) else f"{full:.3f}"
        print(f"| {what} | {n} | {shown} | {diagonal:.4f} |")


if __name__ == "__main__":
    main()
