"""Cheap diagnostics of UPSA's potential, no training: explore, build and solve the AMDP for a preset on
some seeds, and report what the learner would meet.

For each seed: the abstract states seen and terminal; Φ's range; the mean Φ over the abstract states in
which exploration episodes terminated (the step that ends an episode pays −ω·Φ there); the local
maxima of Φ over the partition's grid that are neither goal nor terminal (states whose every grid
neighbour has a lower potential: a learner following Φ is held there); and the terminal states that are
local maxima of Φ over the seen states, with the median share of the entries into them that ended the
episode (near 1 where the task ends at that place; low where a goal-free AMDP took for terminal a place
where episodes merely happened to end, a trap). Its exploration's steps give the shaping's loudness (the
RMS of ω(γΦ(s') − Φ(s)) over the rewards'). With ``--policy-store`` a trained learner's greedy play gives
it again, with the share of that play in abstract states the exploration never saw and the play's most
negative shaping step: what the potential says where a learner that learnt goes.

    python benchmarks/results/potential_diagnostics.py --env abshape/Catcher-v0 --seeds 100-104 [--automatic]
        [--set shaping.scale=auto ...]
    python benchmarks/results/potential_diagnostics.py --env CartPole-v1 --automatic --seeds 100-109 \
        --policy-store STORE [--policy-method sb3dqn]   # each seed's trained unshaped learner there
    python benchmarks/results/potential_diagnostics.py --env CartPole-v1 --automatic --quick   # one tiny seed (CI)
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from scipy.stats import spearmanr

import _path  # noqa: F401  (benchmarks/ on sys.path, for quick and machine)
from abshape_cli.abstraction.amdp import terminal_states
from abshape_cli.config import apply_settings, parse_seeds, parse_settings
from abshape_cli.pipeline.agents import agent_from_store, play
from abshape_cli.pipeline.records import Upstream
from abshape_cli.pipeline.training import upsa_potential
from abshape_cli.pipeline.upstream import compute_amdp, compute_explore, compute_solve
from abshape_cli.presets import automatic_preset, preset
from abshape_cli.shaping.amdp_potential import loudness, shaping_differences
from abshape_cli.store import existing_store
from quick import add_quick, pick, tiny_control


def local_maxima(phi: np.ndarray, grid: tuple[int, ...], exempt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(strict, plateau) masks over the abstract states: those not in ``exempt`` whose potential is above every
    face neighbour's in the grid (strict), or at least every neighbour's with one equal and some neighbour
    lower (plateau)."""
    v = phi.reshape(grid)
    above = np.ones(v.shape, dtype=bool)
    at_least = np.ones(v.shape, dtype=bool)
    some_lower = np.zeros(v.shape, dtype=bool)
    for axis in range(v.ndim):
        for shift in (1, -1):
            rolled = np.roll(v, shift, axis=axis)
            edge = [slice(None)] * v.ndim
            edge[axis] = 0 if shift == 1 else -1
            rolled[tuple(edge)] = -np.inf  # no neighbour beyond the grid's edge
            above &= v > rolled
            at_least &= v >= rolled
            some_lower |= v > rolled
    free = ~exempt.reshape(grid)
    return (above & free).ravel(), (at_least & ~above & some_lower & free).ravel()


def returns_to_go(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = Σ_k γ^k r_{t+k} over one episode's rewards."""
    out = np.zeros(len(rewards))
    running = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        running = rewards[t] + gamma * running
        out[t] = running
    return out


def shaping_on_exploration(potential, exploration, gamma: float, omega: float) -> dict:
    """Φ against what followed, on every ground step of the exploration: Spearman's ρ between Φ(s_t) and the
    discounted return G_t from s_t, and the root mean squares of the shaping term ω(γΦ(s') − Φ(s)) and of the
    reward per step (:func:`loudness`)."""
    episodes = list(exploration.ground_episodes())
    phi = [potential.along(e.obs) for e in episodes]
    terminated = [e.terminated for e in episodes]
    rewards = [e.rewards for e in episodes]
    phi_all = np.concatenate([values[:-1] for values in phi])
    future_all = np.concatenate([returns_to_go(r, gamma) for r in rewards])
    rho = spearmanr(phi_all, future_all).statistic if np.ptp(phi_all) > 0 and np.ptp(future_all) > 0 else float("nan")
    difference_rms, reward_rms = loudness(phi, terminated, rewards, gamma)
    shaping_rms = abs(omega) * difference_rms
    return {"phi_return_rho": round(float(rho), 3), "shaping_rms": round(shaping_rms, 4),
            "reward_rms": round(reward_rms, 4), "loudness": round(shaping_rms / reward_rms, 3) if reward_rms else None}


def trained_policy(store, env: str, method: str, seed: int):
    """The newest finished ``method`` training of ``env`` with ``seed`` in ``store``, as an agent."""
    for stage in store.stages("train", status="done"):
        config = stage["config"]
        if config.get("method") == method and config.get("env") == env and config.get("seed") == seed:
            return agent_from_store(store, stage["id"])
    raise SystemExit(f"--policy-store: no finished {method} training of {env} with seed {seed} there; train it "
                     f"(abshape train --method {method} --env {env} --seed {seed}) or give another store")


def shaping_on_learner(potential, seen: np.ndarray, agent, episodes: int, gamma: float, omega: float) -> dict:
    """The potential on a trained learner's greedy play (``episodes`` episodes from a seed its training never
    used): the share of its steps into abstract states the exploration never saw, the shaping's loudness on
    them (:func:`loudness`) and its most negative step ω(γΦ(s') − Φ(s)): where the learner meets Φ's cliffs."""
    played: list[list[tuple]] = [[]]
    play(agent, episodes, 10_000 + agent.seed, on_step=lambda *step: played[-1].append(step),
         on_episode=lambda _: played.append([]))
    episodes_played = [e for e in played if e]
    states = [np.array([potential.abstract_state(obs) for obs, _, _ in e]) for e in episodes_played]
    phi = [potential.along([obs for obs, _, _ in e]) for e in episodes_played]
    terminated = [e[-1][2] for e in episodes_played]
    rewards = [np.array([r for _, r, _ in e[1:]]) for e in episodes_played]
    difference_rms, reward_rms = loudness(phi, terminated, rewards, gamma)
    steps = np.concatenate(shaping_differences(phi, terminated, gamma))
    into = np.concatenate([z_list[1:] for z_list in states])
    return {"learner_return_mean": round(float(np.mean([r.sum() for r in rewards])), 2),
            "learner_unseen_share": round(float(np.mean(~seen[into])), 3),
            "learner_loudness": round(abs(omega) * difference_rms / reward_rms, 3) if reward_rms else None,
            "learner_worst_step": round(float(omega * steps.min()) if omega >= 0 else float(omega * steps.max()), 3)}


def diagnose(chosen, seed: int, policy_store=None, policy_method: str = "dqn", policy_episodes: int = 5) -> dict:
    """One seed's exploration, AMDP, solve and potential, computed as a training's chain computes them
    (:mod:`abshape_cli.pipeline.upstream`, :func:`abshape_cli.pipeline.training.upsa_potential`), and what
    they show; with ``policy_store``, also on the greedy play of the seed's ``policy_method`` training there
    (:func:`shaping_on_learner`)."""
    t0 = time.perf_counter()
    explored, upstream = compute_explore(chosen, seed, Upstream(), None, "diagnostics")
    _, upstream = compute_amdp(chosen, seed, upstream, None, "diagnostics")
    solved_out, upstream = compute_solve(chosen, seed, upstream, None, "diagnostics")
    result, partition = upstream.explored.exploration, upstream.explored.partition
    amdp = upstream.abstraction.amdp
    potential = upsa_potential(chosen, upstream)
    phi = np.asarray(potential.values)
    n = partition.n_states
    entries = result.entries(n)
    ends = terminal_states(n, result.episode_end, result.episode_terminated, entries, chosen.amdp.terminal_share)
    goal, seen = amdp.goal[:n], amdp.abstract_seen  # the partition's states (an END state is none of them)
    terminated = result.episode_terminated
    end_phi = phi[result.episode_end[terminated]]
    strict, plateau = local_maxima(phi, partition.bins, goal | ends)
    seen_strict, _ = local_maxima(np.where(seen, phi, -np.inf), partition.bins, goal | ends | ~seen)
    # terminal states that are maxima of Φ, and how often entering one ended the episode: near 1 where the
    # task ends at a place (a goal, a fall), low where it ends for a reason the state does not show (Catcher's
    # lives running out while the paddle rests against a wall), which makes that place a trap
    peak = np.logical_or(*local_maxima(np.where(seen, phi, -np.inf), partition.bins, ~seen)) & ends
    share = np.bincount(result.episode_end[terminated], minlength=n) / np.maximum(entries, 1)
    return {
        "seed": seed, "bins": list(partition.bins), "bounds": explored.summary.get("bounds", {}).get("source"),
        "low": [round(x, 3) for x in partition.low], "high": [round(x, 3) for x in partition.high],
        "states_seen": int(seen.sum()), "states": n, "terminal_states": int(ends.sum()),
        "goal_states_reached": int((goal & seen).sum()),
        "reach_goal": solved_out.summary["seen_states_reaching_goal"],
        "episodes_terminated": int(terminated.sum()), "episodes": len(terminated),
        "explore_return_mean": float(result.episode_return.mean()),
        "scale": potential.scale, "offset": potential.offset, "phi_min": float(phi.min()), "phi_max": float(phi.max()),
        "phi_seen_min": float(phi[seen].min()), "phi_seen_max": float(phi[seen].max()),
        "termination_shaping_mean": float(-chosen.shaping.omega * end_phi.mean()) if len(end_phi) else None,
        "local_maxima_strict": int(strict.sum()), "local_maxima_plateau": int(plateau.sum()),
        "local_maxima_seen_strict": int(seen_strict.sum()), "terminal_maxima": int(peak.sum()),
        "terminal_maxima_ended_share": float(np.median(share[peak])) if peak.any() else None,
        **(shaping_on_exploration(potential, result, chosen.solve.gamma, chosen.shaping.omega)
           if result.has_ground_steps else {}),
        **(shaping_on_learner(potential, seen, trained_policy(policy_store, chosen.env, policy_method, seed),
                              policy_episodes, chosen.solve.gamma, chosen.shaping.omega)
           if policy_store is not None else {}),
        "seconds": round(time.perf_counter() - t0, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--env", default=None, help="required (--quick: MountainCar-v0)")
    parser.add_argument("--seeds", default=None, help="[100-104] (--quick: 100)")
    parser.add_argument("--automatic", action="store_true", help="the automatic rules (automatic_preset)")
    parser.add_argument("--set", action="append", default=[], dest="settings")
    parser.add_argument("--policy-store", metavar="DIR", help="also measure the potential on the greedy play of "
                        "each seed's training in this store (--policy-method, its newest)")
    parser.add_argument("--policy-method", default="dqn", help="[dqn]; e.g. sb3dqn")
    parser.add_argument("--policy-episodes", type=int, default=5, help="greedy episodes a seed [5]")
    add_quick(parser, "one seed, 10 exploration episodes, partitions of at most 10 bins")
    args = parser.parse_args()
    args.env = pick(args.env, args.quick, "MountainCar-v0", None)
    if args.env is None:
        parser.error("--env is required")
    args.seeds = pick(args.seeds, args.quick, "100", "100-104")
    chosen = automatic_preset(args.env) if args.automatic else preset(args.env)
    chosen = apply_settings(tiny_control(chosen) if args.quick else chosen, parse_settings(args.settings))
    policy_store = existing_store(args.policy_store, read_only=True) if args.policy_store else None
    for seed in parse_seeds(None, args.seeds):
        print(json.dumps(diagnose(chosen, seed, policy_store, args.policy_method, args.policy_episodes)), flush=True)


if __name__ == "__main__":
    main()
