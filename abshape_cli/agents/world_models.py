"""C, World Models' controller, trained by CMA-ES on the real CarRacing (Ha & Schmidhuber 2018, "World
Models"; thesis §5.5.1, §5.13.1).

**C** is linear: o = W·[z_t, h_t] + b, with z_t the VAE encoder's latent mean of frame t (Z_S,
:class:`~abshape_cli.shaping.latent.LatentEncoder`) and h_t the MDN-RNN's hidden state
(:func:`~abshape_cli.abstraction.mdn_rnn.hidden_state`, zeros at an episode's start). The flat
parameter vector is W row by row (3 × (Z + H)) then b (3).

**Its output as one of the 20 discrete actions** (ours; §5.13.1 runs World Models on the thesis's
discrete CarRacing without saying how): three outputs, squashed as World Models does (steer = tanh o₀,
gas = (tanh o₁ + 1)/2, brake = clip(tanh o₂, 0, 1); hardmaru's ``carracing/model.py``), then the
nearest of the 20 (steer, gas, brake) triples of :data:`~abshape_cli.envs.car_racing.ACTIONS`.
Since the 20 are 5 steering levels × 4 pedal pairs, that is the nearest steering level with the
nearest pedal pair. Why not 20 logits and an argmax: C then has (Z + H + 1)·3 parameters (1 155 at
Z = 128, H = 256; 867 at World Models' Z = 32, exactly its controller) instead of (Z + H + 1)·20
(7 700). Full CMA-ES keeps an n × n covariance (1.3 M numbers at 1 155; 59 M, 0.47 GB, at 7 700),
pays O(λn²) per generation for its update plus an O(n³) eigendecomposition every O(n/λ) generations,
and learns that covariance at a rate of ~2/n², so 6.7× the parameters adapt ~44× slower
(``benchmarks/speed/world_models_speed.py``, population 64, 2-core CPU: 0.14 s per generation at 1 155,
3.1 s at 7 700 before any eigendecomposition; sep-CMA 0.006 and 0.05 s). 20 logits
would need sep-CMA (the diagonal, O(λn), ``diagonal=True``), giving up the correlations World Models'
CMA-ES learns. With three outputs the search is World Models' own, in a space of the same size.

**CMA-ES** (the ``cma`` package): x₀ = 0, σ₀ = 0.1 and population 64 are World Models' (hardmaru's
``train.py`` and ``es.py``; the thesis does not give a population); each member's fitness is its mean
return over ``episodes_per_member`` = 4 episodes (thesis §5.13.1; World Models: 16). Ours:

- every member of a generation, and the CMA mean, plays the same tracks (seeds drawn from the run's
  seed and the generation): common random numbers, so the ranking compares controllers, not tracks;
- the CMA mean is scored every generation, on those tracks (World Models every 25 generations);
- no weight decay: hardmaru's CMA-ES wrapper adds 0.01·mean(x²) to the value it minimises as we read
  it, which favours larger weights rather than smaller ones;
- cma draws its normals from its own seeded generator (its ``randn`` option), never from numpy's
  global one, so a generation depends on the seed alone and the generator travels with the state.

**Parallel evaluation.** Every episode of every member (and of the mean) is one task
``(params, track seed)``, handed to ``map_fn`` — ``map`` in this process, or an executor's
(:class:`abshape_cli.executors.TaskMap`, as ``train --method worldmodels --jobs N`` runs it; the
:class:`EpisodeEvaluator` travels with each task and every worker builds its models once). A task whose
episode raises, returns a non-finite value or runs past ``episode_timeout_s`` (SIGALRM, in the main
thread of the process that plays it) scores NaN and its member ranks below every other; nothing waits
on it. A task that never comes back (its worker died, it stalled where no signal reaches) is the
``map_fn``'s to retry or score (``TaskMap`` runs it once more, then gives :func:`failed_episode`).

**Resume.** ``ControllerResult.state`` (and ``on_generation``'s second argument) is a pickle of the
cma strategy, its generator and the history: ``train_controller(..., state=...)`` runs generation
k + 1 onwards exactly as the uninterrupted run would have.
"""

from __future__ import annotations

import hashlib
import math
import pickle
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import Any, NamedTuple, cast

import cma
import gymnasium as gym
import numpy as np
import torch

from abshape_cli.abstraction.mdn_rnn import MDNRNN, LSTMState, hidden_state, initial_hidden
from abshape_cli.abstraction.vae import ConvVAE
from abshape_cli.config import ControllerConfig
from abshape_cli.envs.car_racing import ACTIONS
from abshape_cli.errors import AbshapeError, check
from abshape_cli.shaping.latent import LatentEncoder

CAR_RACING = "abshape/CarRacingDiscrete-v0"
OUTPUTS = 3
"""C's outputs: steer, gas, brake, as World Models' controller."""
STATE_FORMAT = 1

Evaluate = Callable[[np.ndarray, int], float | tuple[float, int]]
"""One episode of the controller ``params`` on the track of the given seed: its return, or its return
and its agent steps (:class:`EpisodeEvaluator`'s, for the steps per second of Table 5.3)."""
MapFn = Callable[[Callable[[Any], Any], Iterable[Any]], Iterable[Any]]


# -- C ------------------------------------------------------------------------------------------------

def controller_size(latent: int, hidden: int) -> int:
    """C's parameter count: (latent + hidden + 1) × 3."""
    return (latent + hidden + 1) * OUTPUTS


def controller_output(params: np.ndarray, z: np.ndarray, h: np.ndarray) -> np.ndarray:
    """(steer, gas, brake) as World Models squashes them: tanh, (tanh + 1)/2, clip(tanh, 0, 1)."""
    x = np.concatenate([np.asarray(z, dtype=np.float64).ravel(), np.asarray(h, dtype=np.float64).ravel()])
    n = x.size
    check(params.size == OUTPUTS * (n + 1), f"{OUTPUTS * (n + 1)} controller parameters for [z, h] of {n}",
          params.size)
    o = np.tanh(params[:OUTPUTS * n].reshape(OUTPUTS, n) @ x + params[OUTPUTS * n:])
    return np.array([o[0], (o[1] + 1.0) / 2.0, min(max(o[2], 0.0), 1.0)])


def controller_action(params: np.ndarray, z: np.ndarray, h: np.ndarray) -> int:
    """C's action: the nearest of the 20 discrete (steer, gas, brake) to :func:`controller_output`.

    Example:
        >>> int(controller_action(np.zeros(controller_size(2, 3)), np.zeros(2), np.zeros(3)))  # straight, half gas
        9
    """
    target = controller_output(params, z, h)
    return int(np.argmin(((ACTIONS - target) ** 2).sum(axis=1)))


def rollout_return(env: gym.Env, encoder: LatentEncoder, mdn: MDNRNN, params: np.ndarray, seed: int, *,
                   max_steps: int | None = None) -> float:
    """One episode of C on ``env`` (the real environment, e.g. ``abshape/CarRacingDiscrete-v0`` with
    ``early_stop=False``) from ``env.reset(seed=seed)``: z from ``encoder``, h from ``mdn`` fed the
    latent and the action taken; at most ``max_steps`` agent steps. Returns the undiscounted return."""
    return rollout(env, encoder, mdn, params, seed, max_steps=max_steps)[0]


def rollout(env: gym.Env, encoder: LatentEncoder, mdn: MDNRNN, params: np.ndarray, seed: int, *,
            max_steps: int | None = None) -> tuple[float, int]:
    """:func:`rollout_return`, and the episode's agent steps."""
    obs, _ = env.reset(seed=int(seed))
    h, state = initial_hidden(mdn), cast(LSTMState | None, None)
    total, step = 0.0, 0
    while max_steps is None or step < max_steps:
        z = encoder(obs)
        action = controller_action(params, z, h)
        obs, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
        step += 1
        if terminated or truncated:
            break
        h, state = hidden_state(mdn, z, action, state)
    return total, step


class EpisodeEvaluator:
    """``evaluate(params, seed)`` for :func:`train_controller` on CarRacing: one :func:`rollout`, its
    return and agent steps.
    Picklable (it keeps the encoder's part of the VAE and M's weights, as numpy arrays), so it travels with
    every task; each process builds its environment, encoder and MDN-RNN once for the weights it is sent
    (kept by their digest) and plays its episodes on one torch thread (the tasks are the parallelism)."""

    def __init__(self, vae_weights: dict, latent: int, mdn_weights: dict, *, env_id: str = CAR_RACING,
                 max_steps: int | None = None):
        encoder = {k: v for k, v in vae_weights.items() if k.startswith(("encoder.", "mu.", "logvar."))}
        self.encoder_weights, self.mdn_weights = _arrays(encoder), _arrays(mdn_weights)
        self.latent, self.env_id, self.max_steps = latent, env_id, max_steps
        digest = hashlib.sha256(f"{env_id} {latent}".encode())
        for weights in (self.encoder_weights, self.mdn_weights):
            for name, array in sorted(weights.items()):
                digest.update(name.encode())
                digest.update(array.tobytes())
        self.digest = digest.hexdigest()

    def parts(self) -> tuple[gym.Env, LatentEncoder, MDNRNN]:
        if self.digest not in _PARTS:
            torch.set_num_threads(1)
            with torch.random.fork_rng():  # the decoder's throw-away initialisation leaves torch's RNG as it was
                weights = {**ConvVAE(self.latent).state_dict(), **_tensors(self.encoder_weights)}
            env = gym.make(self.env_id, early_stop=False)  # World Models runs without the early stop (§5.13.1)
            _PARTS.clear()  # one run's models per process
            _PARTS[self.digest] = (env, LatentEncoder(weights, self.latent),
                                   MDNRNN.from_weights(_tensors(self.mdn_weights)))
        return _PARTS[self.digest]

    def __call__(self, params: np.ndarray, seed: int) -> tuple[float, int]:
        env, encoder, mdn = self.parts()
        return rollout(env, encoder, mdn, params, seed, max_steps=self.max_steps)


_PARTS: dict[str, tuple[gym.Env, LatentEncoder, MDNRNN]] = {}
"""This process's environment, encoder and MDN-RNN, by the digest of the weights they were built from."""


def _arrays(weights: dict) -> dict[str, np.ndarray]:
    return {name: tensor.detach().cpu().numpy().copy() for name, tensor in weights.items()}


def _tensors(weights: dict[str, np.ndarray]) -> dict:
    return {name: torch.from_numpy(array.copy()) for name, array in weights.items()}


def failed_episode(error: BaseException) -> tuple[float, int, str]:
    """What :class:`Guarded` gives for an episode whose task never came back (its worker died, it stalled
    with no task back for the timeout): it scores as failed."""
    return math.nan, 0, f"{type(error).__name__}: {error}"


# -- one task, guarded ---------------------------------------------------------------------------------

class EpisodeTimeout(Exception):
    """An episode ran past ``episode_timeout_s``."""


@contextmanager
def _deadline(seconds: float | None) -> Iterator[None]:
    """Raise :class:`EpisodeTimeout` inside the block after ``seconds`` (main thread, POSIX only;
    elsewhere no limit)."""
    if seconds is None or not hasattr(signal, "setitimer") or threading.current_thread() is not threading.main_thread():
        yield
        return

    def expire(signum, frame):
        raise EpisodeTimeout(f"episode still running after {seconds} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


class Guarded:
    """A task ``(params, seed)`` → ``(return, steps, None)``, or ``(nan, 0, why)`` when the episode
    raised, was not finite or ran out of time (steps: 0 where ``evaluate`` gives only a return).
    Module level, so a process pool can pickle it."""

    def __init__(self, evaluate: Evaluate, timeout_s: float | None):
        self.evaluate, self.timeout_s = evaluate, timeout_s

    def __call__(self, task: tuple[np.ndarray, int]) -> tuple[float, int, str | None]:
        params, seed = task
        try:
            with _deadline(self.timeout_s):
                out = self.evaluate(params, seed)
            value, steps = (float(out[0]), int(out[1])) if isinstance(out, tuple) else (float(out), 0)
        except Exception as error:  # any failure of one episode scores it, never stops the run
            return math.nan, 0, f"{type(error).__name__}: {error}"
        return (value, steps, None) if math.isfinite(value) else (math.nan, 0, f"non-finite return {value}")


# -- CMA-ES ------------------------------------------------------------------------------------------

class Randn:
    """cma's ``randn`` option: standard normals of shape ``(lam, n)`` from a generator of our own, so
    ``ask()`` depends on the seed only and the generator's state pickles with the strategy."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng([seed, 1])

    def __call__(self, *shape: int) -> np.ndarray:
        return self.rng.standard_normal(shape)


def episode_seeds(seed: int, generation: int, count: int) -> list[int]:
    """The tracks of a generation: ``count`` environment seeds from (run seed, generation)."""
    state = np.random.SeedSequence([seed, 2, generation]).generate_state(count, dtype=np.uint32)
    return [int(s) >> 1 for s in state]  # < 2³¹


def fitness(scores: np.ndarray) -> list[float]:
    """cma minimises: −score, and a failed member (NaN) just above the worst finite one."""
    f = -np.asarray(scores, dtype=np.float64)
    finite = np.isfinite(f)
    worst = float(f[finite].max()) + 1.0 if finite.any() else 0.0
    return [float(v) if ok else worst for v, ok in zip(f, finite)]


class Generation(NamedTuple):
    """One generation, as ``on_generation`` receives it."""

    generation: int
    """0 for the first."""
    best: float
    """The best member's score (mean return over its episodes)."""
    mean: float
    """The mean of the members' scores (the failed ones left out)."""
    cma_mean: float
    """The CMA mean's score (NaN without ``mean_episodes``)."""
    failures: int
    """Members with a failed episode (scored worst)."""
    sigma: float
    episodes: int
    """Episodes played so far, this generation's included (members' and the mean's)."""
    env_steps: int
    """Agent steps played so far (0 where ``evaluate`` gives only returns)."""
    time: float
    """Seconds since the run began (across resumes)."""
    member_returns: np.ndarray
    """(population, episodes_per_member); NaN where an episode failed."""
    mean_returns: np.ndarray
    """(mean_episodes,)."""
    errors: tuple[str, ...]
    """Why episodes failed, one line each."""


class Generations(NamedTuple):
    """The per-generation columns of a run (one entry per generation)."""

    best: np.ndarray
    mean: np.ndarray
    cma_mean: np.ndarray
    failures: np.ndarray
    sigma: np.ndarray
    episodes: np.ndarray
    env_steps: np.ndarray
    time: np.ndarray


class ControllerResult(NamedTuple):
    best: np.ndarray
    """The best-scoring member of the whole run."""
    best_score: float
    mean: np.ndarray
    """The CMA mean after the last generation (World Models' "current param")."""
    generations: Generations
    member_returns: np.ndarray
    """(generations, population, episodes_per_member) episode returns; NaN where one failed."""
    mean_returns: np.ndarray
    """(generations, mean_episodes)."""
    state: bytes
    """Pickle of the CMA-ES run after the last generation: pass it back as ``state`` to go on."""


_FINGERPRINT = ("population", "episodes_per_member", "sigma0", "mean_episodes", "diagonal")


def _new_run(n_params: int, cfg: ControllerConfig, seed: int) -> dict:
    options = {"popsize": cfg.population, "randn": Randn(seed), "seed": np.nan, "CMA_diagonal": cfg.diagonal,
               "verbose": -9, "verb_disp": 0, "verb_log": 0, "signals_filename": ""}
    es = cma.CMAEvolutionStrategy(np.zeros(n_params), cfg.sigma0, options)
    return {"format": STATE_FORMAT, "es": es, "seed": seed, "n_params": n_params,
            "config": {k: getattr(cfg, k) for k in _FINGERPRINT}, "history": [], "member_returns": [],
            "mean_returns": [], "best": np.zeros(n_params), "best_score": math.nan, "elapsed": 0.0, "episodes": 0,
            "env_steps": 0}


def _load_run(state: bytes, n_params: int, cfg: ControllerConfig, seed: int) -> dict:
    try:
        run = pickle.loads(state)
    except Exception:  # a truncated or foreign file: any unpickling error means the same to the user
        raise AbshapeError("the CMA state is not a readable pickle of a controller run; start the run afresh") from None
    check(isinstance(run, dict) and run.get("format") == STATE_FORMAT, f"a CMA state of format {STATE_FORMAT}",
          run.get("format") if isinstance(run, dict) else type(run).__name__)
    check(run["n_params"] == n_params and run["seed"] == seed, "the resumed run's parameter count and seed",
          (run["n_params"], run["seed"]))
    config = {k: getattr(cfg, k) for k in _FINGERPRINT}
    check(run["config"] == config, f"the resumed run's CMA settings {run['config']}", config)
    return run


def train_controller(evaluate: Evaluate, n_params: int, cfg: ControllerConfig, *, seed: int, map_fn: MapFn = map,
                     on_generation: Callable[[Generation, Callable[[], bytes]], None] | None = None,
                     state: bytes | None = None) -> ControllerResult:
    """CMA-ES over C's ``n_params`` parameters until ``cfg.generations`` generations have run (counting
    those of a resumed ``state``). ``evaluate(params, seed)`` plays one episode and returns its return;
    every episode is one task through ``map_fn`` (see the module docstring). ``on_generation(g, state)``
    after each generation: its record, and a function giving the state bytes to resume from it (call it
    inside the callback: the run goes on afterwards)."""
    run = _load_run(state, n_params, cfg, seed) if state is not None else _new_run(n_params, cfg, seed)
    es: cma.CMAEvolutionStrategy = run["es"]
    guard = Guarded(evaluate, cfg.episode_timeout_s)
    p, e, m = cfg.population, cfg.episodes_per_member, cfg.mean_episodes
    t0 = time.perf_counter() - run["elapsed"]
    while len(run["history"]) < cfg.generations:
        index = len(run["history"])
        asked = es.ask()
        centre = np.array(es.mean, dtype=np.float64)
        seeds = episode_seeds(seed, index, max(e, m))
        tasks = [(np.asarray(x), s) for x in asked for s in seeds[:e]] + [(centre, s) for s in seeds[:m]]
        outcomes = list(map_fn(guard, tasks))
        if len(outcomes) != len(tasks):
            raise RuntimeError(f"map_fn returned {len(outcomes)} results for {len(tasks)} tasks")
        returns = np.array([r for r, _, _ in outcomes], dtype=np.float64)
        member_returns, mean_returns = returns[:p * e].reshape(p, e), returns[p * e:]
        scores = member_returns.mean(axis=1)  # NaN where an episode failed
        es.tell(asked, fitness(scores))
        finite = np.isfinite(scores)
        if finite.any():
            i = int(np.nanargmax(scores))
            if not scores[i] <= run["best_score"]:  # also when best_score is still NaN
                run["best"], run["best_score"] = np.asarray(asked[i], dtype=np.float64).copy(), float(scores[i])
        run["episodes"] += len(tasks)
        run["env_steps"] += sum(steps for _, steps, _ in outcomes)
        run["elapsed"] = time.perf_counter() - t0
        record = Generation(
            generation=index, best=float(scores[finite].max()) if finite.any() else math.nan,
            mean=float(scores[finite].mean()) if finite.any() else math.nan,
            cma_mean=float(mean_returns.mean()) if m else math.nan, failures=int((~finite).sum()),
            sigma=float(es.sigma), episodes=run["episodes"], env_steps=run["env_steps"], time=run["elapsed"],
            member_returns=member_returns, mean_returns=mean_returns,
            errors=tuple(why for _, _, why in outcomes if why is not None))
        run["history"].append(record[1:9])
        run["member_returns"].append(member_returns)
        run["mean_returns"].append(mean_returns)
        if on_generation:
            on_generation(record, lambda: pickle.dumps(run))
    c = np.array(run["history"], dtype=np.float64).reshape(-1, 8).T
    generations = Generations(best=c[0], mean=c[1], cma_mean=c[2], failures=c[3].astype(int), sigma=c[4],
                              episodes=c[5].astype(int), env_steps=c[6].astype(int), time=c[7])
    return ControllerResult(
        best=run["best"], best_score=run["best_score"], mean=np.array(es.mean, dtype=np.float64),
        generations=generations,
        member_returns=np.array(run["member_returns"]).reshape(len(c[0]), p, e),
        mean_returns=np.array(run["mean_returns"]).reshape(len(c[0]), m), state=pickle.dumps(run))
