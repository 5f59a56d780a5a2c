"""UPSA with nothing hand-set: bounds from visited states, partitions from a budget, the goal-free AMDP,
Φ's offset and clip — and the thesis presets untouched by them."""

from __future__ import annotations

import dataclasses
import json

import gymnasium as gym
import numpy as np
import pytest

from abshape_cli.abstraction.amdp import AMDP, build_amdp, coverage, end_state_amdp, terminal_states
from abshape_cli.abstraction.bounds import choose_bounds, resolve_bounds, robust_range
from abshape_cli.abstraction.exploration import Exploration, explore, observed_range
from abshape_cli.abstraction.partition import UniformPartition, auto_bins
from abshape_cli.abstraction.value_iteration import value_iteration
from abshape_cli.config import AMDPConfig, ExploreConfig, SB3Config, ShapingConfig, apply_settings
from abshape_cli.errors import AbshapeError
from abshape_cli.presets import PRESETS, ZOO, automatic_preset, task_preset
from abshape_cli.shaping.amdp_potential import AMDPPotential, loudness_factor, potential_clip, potential_offset
from abshape_cli.shaping.wrapper import PotentialShaping

# -- bounds from data --------------------------------------------------------------------------------


def test_lunar_lander_declared_bounds_leave_most_bins_empty_and_auto_replaces_them():
    cfg = dataclasses.replace(task_preset("LunarLander-v3").explore, range_episodes=5)
    (low, high), record, _ = resolve_bounds(cfg, 100, gym.make("LunarLander-v3"))
    assert record["rule"] == "auto"
    declared = np.array(cfg.high) - np.array(cfg.low)
    chosen = np.array(high) - np.array(low)
    for i in (2, 3, 4):  # velocities ±10 and the angle ±2π: the visited range is a small part
        assert record["source"][i] == "observed"
        assert chosen[i] < declared[i] / cfg.bounds_ratio
    assert record["source"][6:] == ["declared", "declared"]  # the leg contacts' 0 … 1 is what they visit
    # most of the declared velocity bins would hold nothing a random episode visits
    # the random episodes that measured the bounds are the exploration's first: no cost of their own
    first = resolve_bounds(cfg, 100, gym.make("LunarLander-v3"))[2]
    assert record["exploration_episodes"] == len(first) == 5 and "observed_steps" not in record
    assert all(e.rewards.sum() < 0 for e in first)  # random landers crash
    states = np.concatenate([e.obs for e in first])
    declared_bins = np.floor((states[:, 2] + 10.0) / 20.0 * 10).astype(int)
    assert len(np.unique(declared_bins)) <= 4  # of 10


def test_declared_rule_is_exactly_the_old_resolution():
    cartpole = dataclasses.replace(task_preset("CartPole-v1").explore, bounds="declared")
    assert not cartpole.bounded  # its velocities are unbounded
    (low, high), record, first = resolve_bounds(cartpole, 3, gym.make("CartPole-v1"))
    seen_low, seen_high, cost = observed_range(gym.make("CartPole-v1"), episodes=cartpole.range_episodes, seed=3)
    assert record["observed_steps"] == sum(cost.lengths) and cost.returns == [float(n) for n in cost.lengths]
    assert first == []  # one step per action: not the exploration's episodes, their cost recorded instead
    assert low == (cartpole.low[0], float(seen_low[1]), cartpole.low[2], float(seen_low[3]))
    assert high == (cartpole.high[0], float(seen_high[1]), cartpole.high[2], float(seen_high[3]))
    assert record["source"] == ["declared", "observed", "declared", "observed"]
    for name, chosen in PRESETS.items():  # bounded: the declared box, nothing run
        assert resolve_bounds(chosen.explore, 0, gym.make(name))[0] == (chosen.explore.low, chosen.explore.high)


def test_a_none_bound_takes_the_observed_range_and_a_tight_declared_one_is_kept():
    seen_low, seen_high = np.array([-0.5, -3.0, 0.0]), np.array([0.5, 3.0, 1.0])
    (low, high), source = choose_bounds((None, -100.0, 0.0), (None, 100.0, 1.5), seen_low, seen_high,
                                        rule="auto", ratio=2.5)
    assert (low, high) == ((-0.5, -3.0, 0.0), (0.5, 3.0, 1.5))
    assert source == ("observed", "observed", "declared")
    (low, _), source = choose_bounds((None, -100.0, 0.0), (None, 100.0, 1.5), seen_low, seen_high,
                                     rule="declared", ratio=2.5)
    assert low == (-0.5, -100.0, 0.0) and source == ("declared",) * 3


def test_robust_range_ignores_a_rare_excursion_and_widens_by_the_margin():
    states = np.c_[np.r_[np.linspace(-1, 1, 999), 50.0], np.ones(1000), np.r_[np.zeros(995), np.ones(5)]]
    low, high = robust_range(states, quantile=0.01, margin=0.1)
    assert high[0] < 1.3 and low[0] < -1.0  # the excursion to 50 is cut, the margin widens
    assert low[1] < 1.0 < high[1]  # a constant column still gets a width
    assert low[2] <= 0.0 and high[2] >= 1.0  # a rare flag: quantiles coincide, its min and max are used


# -- partitions from a budget ------------------------------------------------------------------------


@pytest.mark.parametrize(("d", "budget", "bins"), [(2, 2500, (50, 50)), (4, 2500, (7, 7, 7, 7)), (6, 2500, (3,) * 6),
                                                   (8, 2500, (2,) * 8), (2, 25, (5, 5)), (3, 1000, (10, 10, 10)),
                                                   (4, 25, (2, 2, 2, 2)), (20, 100, (2,) * 20)])
def test_auto_bins(d, budget, bins):
    assert auto_bins(d, budget) == bins
    if 2 ** d <= budget:
        assert np.prod(bins) <= budget < np.prod([b + 1 for b in bins])


def test_partitions_come_from_the_budgets_unless_given():
    cfg = task_preset("CartPole-v1").explore
    assert cfg.partitions == () and cfg.abstract_bins == (7, 7, 7, 7) and cfg.exploration_bins == (2, 2, 2, 2)
    cfg.require_partitions()  # nothing to give
    given = dataclasses.replace(cfg, partitions=(4, 5, 6, 7))
    assert given.abstract_bins == (4, 5, 6, 7)
    fine = dataclasses.replace(cfg, abstract_states=16, explore_states=2500)
    assert fine.exploration_bins == (2, 2, 2, 2)  # never finer than the abstract partition
    with pytest.raises(AbshapeError, match="no preset partition"):
        dataclasses.replace(cfg, abstract_states=0).require_partitions()
    with pytest.raises(AbshapeError, match="abstract_states"):
        apply_settings(task_preset("CartPole-v1"), {"explore.abstract_states": "-1"})
    with pytest.raises(AbshapeError, match="explore.bounds"):
        apply_settings(task_preset("CartPole-v1"), {"explore.bounds": "guess"})


# -- the goal-free AMDP ------------------------------------------------------------------------------


def test_exploration_records_where_each_episode_ended():
    env = gym.make("CartPole-v1", max_episode_steps=10)  # some episodes fall, some are cut at 10 steps
    partition = UniformPartition((-2.4, -3.0, -0.21, -3.0), (2.4, 3.0, 0.21, 3.0), (3, 3, 5, 3),
                                 ("x", "v", "angle", "w"))
    coarse = UniformPartition(partition.low, partition.high, (1, 1, 2, 1), partition.names)
    result = explore(env, partition, coarse, episodes=40, epsilon=1.0, action_repeat=4, seed=1)
    assert result.has_episode_ends and result.episode_end.dtype == np.int64
    assert result.episode_terminated.any() and not result.episode_terminated.all()
    mask = terminal_states(partition.n_states, result.episode_end, result.episode_terminated)
    fell = set(result.episode_end[result.episode_terminated].tolist())
    assert set(np.flatnonzero(mask).tolist()) == fell
    angle_bin = (np.flatnonzero(mask) // 3) % 5
    assert set(angle_bin.tolist()) <= {0, 4}  # CartPole falls at the angle's edge bins
    # a state where only time-cut episodes ended is not terminal
    cut_only = set(result.episode_end[~result.episode_terminated].tolist()) - fell
    assert not mask[list(cut_only)].any()


def test_a_terminal_share_keeps_only_the_states_where_most_entries_ended_the_episode():
    """Entries: episodes starting in a state and abstract transitions into it; a terminating step that stayed
    in its state is no entry. Catcher-like: state 2 (the paddle at a wall) is entered 4 times and one of
    them ended the episode; state 3 (a fall) ends the episode every time it is entered."""
    src, dst = np.array([0, 1, 2, 1, 2, 2, 1, 2, 0]), np.array([1, 2, 1, 2, 2, 1, 2, 3, 2])
    result = Exploration(src=src, dst=dst, reward=np.zeros(9), steps=np.ones(9, dtype=np.int64),
                         starts=np.array([0, 0]), episode_return=np.zeros(2), episode_length=np.ones(2),
                         episode_time=np.zeros(2), episode_terminated=np.array([True, True]),
                         episode_end=np.array([2, 3]))
    entries = result.entries(4)
    assert entries.tolist() == [2, 3, 4, 1]  # the row 2 → 2 is not an entry
    anywhere = terminal_states(4, result.episode_end, result.episode_terminated)
    assert anywhere.tolist() == [False, False, True, True]
    def at(share: float) -> list[bool]:
        return terminal_states(4, result.episode_end, result.episode_terminated, entries, share).tolist()

    assert at(0.25) == anywhere.tolist() and at(0.5) == [False, False, False, True]
    with pytest.raises(ValueError, match="entries"):
        terminal_states(4, result.episode_end, result.episode_terminated, None, 0.5)
    with pytest.raises(AbshapeError, match="terminal_share"):  # a rule of the goal-free AMDP's `states` ends
        AMDPConfig(reward_mode="mean-return", goal="x0 > 1", terminal_share=0.5).require_goal("CartPole-v1")
    with pytest.raises(AbshapeError, match="terminal_share"):
        AMDPConfig(reward_mode="mean-return", goal="", termination="end-state",
                   terminal_share=0.5).require_goal("CartPole-v1")


def test_old_explorations_load_without_episode_ends():
    arrays = {k: np.zeros(2, dtype=np.int64) for k in Exploration._fields if k != "episode_end"}
    old = Exploration.from_arrays(arrays)
    assert not old.has_episode_ends and len(old.episode_end) == 0
    with pytest.raises(AbshapeError, match="re-explore"):
        potential_offset(np.zeros(3), old.episode_end, old.episode_terminated, "terminal")


def chain(reward_per_step: float, reward_mode: str):
    """A CartPole-like AMDP: from state 1 the pole falls into state 0 (where the episodes terminate),
    from 2 it can only go to 1, from 3 it can go to 2 or to 4, and 3 ⇄ 4 keeps it up. Each abstract
    transition takes 3 ground steps at ``reward_per_step``."""
    src = np.array([1, 2, 3, 3, 4])
    dst = np.array([0, 1, 2, 4, 3])
    reward = np.full(len(src), 3 * reward_per_step)
    ends, terminated = np.array([0, 0, 0]), np.array([True, True, True])
    goal = terminal_states(5, ends, terminated)
    return build_amdp(5, src, dst, reward, np.array([3]), goal, reward_mode)


def test_goal_free_amdp_ranks_surviving_states_above_the_fall_under_positive_rewards():
    v = value_iteration(chain(+1.0, "mean-return"), 0.9).values
    assert v[0] == 0.0  # the terminal state: the lowest, not an attractor
    assert v[1] == pytest.approx(3.0) and v[2] == pytest.approx(3.0 + 0.9 * 3.0)  # the sooner it must fall, the lower
    assert v[3] == pytest.approx(30.0, abs=1e-3) and v[4] == pytest.approx(v[3])  # kept up: 3 / (1 − γ)
    # a step penalty would turn the fall into the best state: refused without a goal
    penalty = value_iteration(chain(+1.0, "step-penalty"), 0.9).values
    assert penalty[0] == penalty.max() and penalty[1] > penalty[2]
    with pytest.raises(AbshapeError, match="mean-return"):
        AMDPConfig(reward_mode="step-penalty", goal="").require_goal("CartPole-v1")
    AMDPConfig(reward_mode="mean-return", goal="").require_goal("CartPole-v1")


def test_goal_free_amdp_of_a_goal_task_has_its_best_states_at_the_goal():
    # Mountain Car-like: −1 a step, the episodes end at the goal (state 0)
    v = value_iteration(chain(-1.0, "mean-return"), 0.99).values
    assert v[0] == 0.0 and np.all(np.diff(v) < 0)  # the goal the highest, the farther the lower


def test_exploration_records_every_terminating_step_and_the_amdp_only_changes_of_state():
    env = gym.make("CartPole-v1", max_episode_steps=10)
    partition = UniformPartition((-2.4, -3.0, -0.21, -3.0), (2.4, 3.0, 0.21, 3.0), (3, 3, 5, 3),
                                 ("x", "v", "angle", "w"))
    coarse = UniformPartition(partition.low, partition.high, (1, 1, 2, 1), partition.names)
    result = explore(env, partition, coarse, episodes=40, epsilon=1.0, action_repeat=4, seed=1)
    assert result.has_terminal_rows and result.terminal.sum() == result.episode_terminated.sum()
    stayed = result.src == result.dst
    assert stayed.any() and np.all(result.terminal[stayed])  # only a terminating step may stay in its state
    # every row's reward is counted once: the rows and the unrecorded tails sum to the episodes' returns
    assert result.reward.sum() <= result.episode_return.sum() + 1e-9
    amdp = build_amdp(partition.n_states, result.src, result.dst, result.reward, result.starts,
                      np.zeros(partition.n_states, dtype=bool), "mean-return")
    assert not np.any(amdp.src == amdp.dst)
    moved = {(a, b) for a, b, s in zip(result.src.tolist(), result.dst.tolist(), stayed) if not s}
    assert set(zip(amdp.src.tolist(), amdp.dst.tolist())) == moved


def catcher_like():
    """Abstract states 0 (paddle under the fruit), 1 (middle), 2 (against the wall): −1 a move, +1 a catch;
    in 2 the episode sometimes ends (the last life lost, −6 on that step) and sometimes goes on to 1."""
    src = np.array([2, 1, 0, 1, 2, 2])
    dst = np.array([1, 0, 1, 2, 2, 2])
    reward = np.array([-1.0, -1.0, +1.0, -1.0, -6.0, -6.0])
    terminal = np.array([False, False, False, False, True, True])
    return src, dst, reward, terminal


def test_end_state_amdp_values_the_end_by_the_terminating_step_and_fixes_no_abstract_state():
    src, dst, reward, terminal = catcher_like()
    old = value_iteration(build_amdp(3, src, dst, reward, np.array([1]), terminal_states(3, np.array([2]),
                                                                                         np.array([True])),
                                     "mean-return"), 0.9).values
    assert old[2] == 0.0 and old[2] > old[1]  # the wall above its neighbour: the terminal trap
    amdp = end_state_amdp(3, src, dst, reward, terminal, np.array([1]))
    assert amdp.end and amdp.n_states == 4 and amdp.abstract_states == 3 and amdp.goal.tolist() == [0, 0, 0, 1]
    assert (2, 3) in set(zip(amdp.src.tolist(), amdp.dst.tolist()))  # the wall → END, the step's −6
    solved = value_iteration(amdp, 0.9)
    v = solved.values
    assert len(v) == 3 and len(solved.reaches_goal) == 3  # END's 0 is no abstract state's value
    assert v[2] < v[1] < v[0]  # the wall is no longer the best place, but the worst
    assert coverage(amdp)["abstract_states"] == 3 and coverage(amdp)["terminating_transitions"] == 1
    # stored and loaded, the END state survives
    assert end_state_amdp(3, src, dst, reward, terminal, np.array([1])).to_arrays()["end"]


def test_end_state_revision_sends_a_terminating_step_to_end_and_the_offset_is_zero():
    src, dst, reward, terminal = catcher_like()
    keep = ~terminal  # exploration never ended: no way into END yet
    amdp = end_state_amdp(3, src[keep], dst[keep], reward[keep], terminal[keep], np.array([1]))
    solved = value_iteration(amdp, 0.9)
    assert not solved.reaches_goal.any()
    partition = UniformPartition((0.0,), (3.0,), (3,), ("x",))
    phi = AMDPPotential(partition, amdp, solved.values, gamma=0.9, reward_mode="mean-return", unseen="worst",
                        tol=1e-9, revise=True)
    phi.observe(1, 1, -6.0, 1, terminated=True)  # ended within state 1: an edge 1 → END
    phi.end_episode()
    assert (1, 3) in set(zip(phi.amdp.src.tolist(), phi.amdp.dst.tolist())) and len(phi.values) == 3
    # 0 ⇄ 1 earns −1 + 0.9·1 every two moves, better than ending: V(1) = −0.1 / (1 − 0.81)
    assert phi.values == pytest.approx([0.1 / 0.19, -0.1 / 0.19, -1.0 - 0.9 * 0.1 / 0.19], abs=1e-6)
    config = AMDPConfig(reward_mode="mean-return", goal="x0 > 1", termination="end-state")
    with pytest.raises(AbshapeError, match="without a goal"):
        config.require_goal("CartPole-v1")


def puddle_like():
    """Abstract states 0 … 4 on a line, −1 a step right; the goal is in 4, and every step into 4 ends the
    episode (rows 3 → 4, terminal): under END nothing enters 4. State 5 is never reached."""
    src, dst = np.array([0, 1, 2, 3, 3]), np.array([1, 2, 3, 4, 4])
    return src, dst, -np.ones(5), np.array([False, False, False, True, True])


def test_a_state_seen_only_where_episodes_ended_takes_its_neighbours_value_not_the_worst():
    src, dst, reward, terminal = puddle_like()
    amdp = end_state_amdp(6, src, dst, reward, terminal, np.array([0]))
    assert amdp.ended.tolist() == [False, False, False, False, True, False, False] and not amdp.seen[4]
    assert coverage(amdp)["states_seen_only_where_episodes_ended"] == 1
    v = value_iteration(amdp, 1.0, grid=(6,)).values
    assert v[:5].tolist() == [-4.0, -3.0, -2.0, -1.0, -1.0]  # 4 as its neighbour 3: no cliff at the goal
    assert v[5] == -4.0  # never seen: the unseen rule's worst, as before
    assert value_iteration(amdp, 1.0, unseen="nearest", grid=(6,)).values[5] == -1.0  # 4 counts as seen
    zero = value_iteration(amdp, 1.0, unseen="zero", grid=(6,)).values  # not fixed at 0 as an unseen state
    assert zero[4] == -1.0 and zero[5] == 0.0
    with pytest.raises(ValueError, match="grid"):
        value_iteration(amdp, 1.0)
    # stored and loaded, the mask survives; an AMDP stored without it has none
    arrays = amdp.to_arrays()
    assert AMDP.from_arrays(arrays).ended.tolist() == amdp.ended.tolist()
    del arrays["ended"]
    assert not AMDP.from_arrays(arrays).ended.any()


def test_the_revision_adds_where_the_learners_episodes_end():
    src, dst, reward, terminal = puddle_like()
    keep = ~terminal  # exploration never reached the goal
    amdp = end_state_amdp(6, src[keep], dst[keep], reward[keep], terminal[keep], np.array([0]))
    partition = UniformPartition((0.0,), (6.0,), (6,), ("x",))
    phi = AMDPPotential(partition, amdp, value_iteration(amdp, 1.0, grid=(6,)).values, gamma=1.0,
                        reward_mode="mean-return", unseen="worst", tol=1e-9, revise=True)
    phi.observe(3, 4, -1.0, 1, terminated=True)  # the learner's step into the goal: 3 → END, 4 ended in
    phi.end_episode()
    assert phi.amdp.ended[4] and phi.values[:5] == pytest.approx([-4.0, -3.0, -2.0, -1.0, -1.0])
    revisions = phi.revisions
    phi.observe(3, 4, -1.0, 1, terminated=True)  # nothing new: no re-solve
    phi.end_episode()
    assert phi.revisions == revisions


def test_end_state_amdp_trains_from_the_automatic_preset_with_nothing_else():
    from abshape_cli.pipeline.records import Upstream
    from abshape_cli.pipeline.training import upsa_potential
    from abshape_cli.pipeline.upstream import compute_amdp, compute_explore, compute_solve

    chosen = apply_settings(automatic_preset("CartPole-v1"), {"amdp.termination": "end-state",
                                                              "explore.episodes": 20, "explore.episode_share": 0.0})
    _, upstream = compute_explore(chosen, 3, Upstream(), None, "test")
    built, upstream = compute_amdp(chosen, 3, upstream, None, "test")
    assert built.summary["end_state"] and built.summary["terminating_transitions"] > 0
    _, upstream = compute_solve(chosen, 3, upstream, None, "test")
    phi = upsa_potential(chosen, upstream)
    assert phi.offset == 0.0 and len(phi.values) == upstream.explored.partition.n_states


# -- Φ's offset and clip -----------------------------------------------------------------------------


class Tabular:
    """A potential over CartPole's pole angle (5 bins), V given per bin."""

    def __init__(self, values):
        self.values = list(values)

    def abstract_state(self, obs):
        return int(np.clip((obs[2] + 0.21) / 0.42 * 5, 0, 4))

    def value(self, z):
        return self.values[z]

    def observe(self, *args):
        pass

    def end_episode(self):
        pass


def shaped_return(values, gamma, seed, actions):
    env = PotentialShaping(gym.make("CartPole-v1"), Tabular(values), gamma=gamma)
    env.reset(seed=seed)
    total, discount = 0.0, 1.0
    for action in actions:
        _, reward, terminated, truncated, info = env.step(action)
        total += discount * info["shaping"]
        discount *= gamma
        if terminated or truncated:
            return total, terminated
    raise AssertionError("the episode did not end")


def test_an_offset_shifts_every_shaped_return_by_the_same_constant():
    values = np.array([-5.0, -2.0, -1.0, -2.5, -4.0])
    for seed, actions in ((0, [1] * 50), (1, [0] * 50), (2, [0, 1] * 10 + [1] * 40)):
        plain, terminated = shaped_return(values, 0.95, seed, actions)
        shifted, _ = shaped_return(values + 7.0, 0.95, seed, actions)
        assert terminated
        assert shifted == pytest.approx(plain - 7.0)  # −b from the start state, whichever way it ended


def test_terminal_offset_makes_phi_zero_on_average_where_the_task_ends():
    values = np.array([-6.0, -1.0, 0.0, -4.0])
    ends, terminated = np.array([0, 3, 0, 1]), np.array([True, True, True, False])
    b = potential_offset(values, ends, terminated, "terminal")
    assert b == pytest.approx(16.0 / 3)
    assert np.mean((values + b)[ends[terminated]]) == pytest.approx(0.0)
    assert potential_offset(values, ends, terminated, "none") == 0.0
    assert potential_offset(values, ends, np.zeros(4, dtype=bool), "terminal") == 0.0  # nothing terminated


def test_without_the_offset_a_failure_ending_pays_a_bonus_and_with_it_none():
    # Catcher-like: the goal is not where the episode ends; V < 0 at the ends, so the last step pays −Φ > 0
    values = np.array([-8.0, -8.0, -3.0, 0.0, -3.0])
    ends, terminated = np.array([0, 1, 0]), np.array([True, True, True])
    bonus = -values[ends].mean()
    assert bonus > 0
    b = potential_offset(values, ends, terminated, "terminal")
    assert -(values + b)[ends].mean() == pytest.approx(0.0)


def test_clip_bounds_phi_by_the_exploration_returns_and_keeps_it_through_revisions():
    assert potential_clip(np.array([-3.0, 12.0, 40.0]), "returns") == (-3.0, 40.0)
    assert potential_clip(np.array([-200.0, -150.0]), "returns") == (-200.0, 0.0)
    assert potential_clip(np.array([5.0]), "none") is None
    amdp = build_amdp(3, np.array([1, 2, 1]), np.array([0, 1, 2]), np.array([50.0, 50.0, 50.0]), np.array([2]),
                      np.array([True, False, False]), "mean-return")
    solved = value_iteration(amdp, 0.9)
    assert solved.values.max() > 100  # a positive cycle 1 ⇄ 2
    partition = UniformPartition((0.0,), (3.0,), (3,), ("x",))
    phi = AMDPPotential(partition, amdp, solved.values, gamma=0.9, reward_mode="mean-return", unseen="worst",
                        tol=1e-9, revise=True, offset=0.0, bounds=(0.0, 60.0))
    assert max(phi.values) == 60.0 and phi.value(0) == 0.0
    phi.observe(0, 2, 1.0, 1, False)
    phi.end_episode()
    assert phi.revisions == 1 and max(phi.values) == 60.0
    assert phi.summary()["potential_bounds"] == [0.0, 60.0]


def test_the_loudness_cap_scales_phi_down_to_the_rewards_and_never_up():
    # Φ rising 0, 10, 20 against rewards of 1: step differences of 10 (γ = 1), ten times the rewards
    phi, rewards = [np.array([0.0, 10.0, 20.0])], [np.array([1.0, 1.0])]
    assert loudness_factor(phi, [False], rewards, 1.0, 1.0) == pytest.approx(0.1)
    assert loudness_factor(phi, [False], rewards, 1.0, 2.0) == pytest.approx(0.2)
    assert loudness_factor(phi, [False], rewards, 1.0, 20.0) == 1.0  # quieter than the cap: unchanged
    assert loudness_factor(phi, [False], rewards, 1.0, 0.0) == 1.0  # 0: no cap
    assert loudness_factor(phi, [False], [np.zeros(2)], 1.0, 1.0) == 1.0  # no reward to measure against
    # a terminating step pays −Φ(s): differences 10 and −10, the same loudness
    assert loudness_factor(phi, [True], rewards, 1.0, 1.0) == pytest.approx(0.1)
    # the differences are γΦ(s') − Φ(s): a flat Φ of 10 under γ = 0.5 differs by −5 a step
    assert loudness_factor([np.full(3, 10.0)], [False], rewards, 0.5, 1.0) == pytest.approx(0.2)


# -- the presets ------------------------------------------------------------------------------------

THESIS = {  # the stage configurations the thesis presets had before the automatic rules existed
    "MountainCar-v0": {"explore": {"env": "MountainCar-v0", "partitions": [50, 50], "explore_partitions": [5, 5], "episodes": 500, "action_repeat": 64, "names": ["position", "velocity"], "low": [-1.2, -0.07], "high": [0.6, 0.07], "epsilon": 0.1, "range_episodes": 10, "stop": "episodes", "goal_visits": 20, "patience": 50, "min_growth": 0.01}, "amdp": {"reward_mode": "mean-return", "goal": "position > 0.5"}, "solve": {"gamma": 0.995, "tol": 1e-06, "unseen": "worst"}, "shaping": {"omega": 1.0, "scale": "value", "shape_on": "every-step", "revise": True, "action_repeat": 1}},  # noqa: E501
    "abshape/PuddleWorld-v0": {"explore": {"env": "abshape/PuddleWorld-v0", "partitions": [50, 50], "explore_partitions": [5, 5], "episodes": 1000, "action_repeat": 64, "names": ["x", "y"], "low": [0.0, 0.0], "high": [1.0, 1.0], "epsilon": 0.1, "range_episodes": 10, "stop": "episodes", "goal_visits": 20, "patience": 50, "min_growth": 0.01}, "amdp": {"reward_mode": "step-penalty", "goal": "x > 0.9 and y > 0.9"}, "solve": {"gamma": 0.99, "tol": 1e-06, "unseen": "worst"}, "shaping": {"omega": 1.0, "scale": "value", "shape_on": "every-step", "revise": True, "action_repeat": 1}},  # noqa: E501
    "abshape/Catcher-v0": {"explore": {"env": "abshape/Catcher-v0", "partitions": [20, 10, 20, 10], "explore_partitions": [10, 5, 10, 5], "episodes": 500, "action_repeat": 16, "names": ["paddle_x", "paddle_velocity", "fruit_x", "fruit_y"], "low": [0.0, -12.1, 8.0, -28.0], "high": [51.0, 12.1, 52.0, 66.0], "epsilon": 0.1, "range_episodes": 10, "stop": "episodes", "goal_visits": 20, "patience": 50, "min_growth": 0.01}, "amdp": {"reward_mode": "step-penalty", "goal": "abs(paddle_x - fruit_x) < 10 and abs(paddle_velocity) < 3"}, "solve": {"gamma": 0.95, "tol": 1e-06, "unseen": "worst"}, "shaping": {"omega": 1.0, "scale": "value", "shape_on": "every-step", "revise": True, "action_repeat": 1}},  # noqa: E501
}
THESIS_BEHAVIOUR = {"explore": {"bounds": "declared", "abstract_states": 0, "explore_states": 0, "episode_share": 0.0},
                    "amdp": {"termination": "states", "terminal_share": 0.0},
                    "shaping": {"offset": "none", "clip": "none", "interpolate": False, "loudness": 0.0,
                                "relabel": False}}
"""The new fields' values on the thesis presets: the declared box, no automatic partition, Φ = V."""


@pytest.mark.parametrize("env", sorted(THESIS))
def test_thesis_presets_keep_their_configuration(env):
    chosen = PRESETS[env]
    for section, old in THESIS[env].items():
        now = json.loads(json.dumps(dataclasses.asdict(getattr(chosen, section))))
        added = {k: v for k, v in now.items() if k not in old}
        assert {k: now[k] for k in old} == old
        # what is added either keeps the thesis's behaviour or tunes a rule the preset does not use
        for key, value in THESIS_BEHAVIOUR.get(section, {}).items():
            assert added.pop(key) == value
        assert set(added) <= {"bounds_quantile", "bounds_margin", "bounds_ratio", "episode_share"}
    assert chosen.explore.abstract_bins == chosen.explore.partitions
    assert chosen.explore.exploration_bins == chosen.explore.explore_partitions


@pytest.mark.parametrize("env", [*sorted(THESIS), "CartPole-v1", "Acrobot-v1"])
def test_automatic_rules_need_nothing_hand_set(env):
    chosen = automatic_preset(env)
    assert chosen.amdp.goal_free and chosen.amdp.reward_mode == "mean-return"
    assert chosen.explore.bounds == "auto" and chosen.explore.partitions == ()
    assert chosen.shaping == ShapingConfig(omega=chosen.shaping.omega, scale="auto", offset="terminal", clip="returns",
                                           loudness=2.5)
    chosen.explore.require_partitions()
    chosen.amdp.require_goal(env)
    d = len(chosen.explore.names)
    assert chosen.explore.abstract_bins == auto_bins(d, 2500)
    # the exploration a twentieth of the learner's episodes (at least the range episodes)
    assert chosen.explore.episodes == max(10, -(-chosen.dqn.episodes // 20))
    assert chosen.dqn.replay_exploration and chosen.dqn.exploration_in_budget  # the exploration is the learner's start
    assert chosen.sb3.replay_exploration and chosen.sb3.exploration_in_budget  # SB3's too, the zoo's values kept
    assert chosen.sb3 == dataclasses.replace(ZOO.get(env, SB3Config()), replay_exploration=True,
                                             exploration_in_budget=True)
    if env in THESIS:  # the thesis's budgets of training episodes, γ and DQN stay
        thesis = dataclasses.replace(PRESETS[env].dqn, replay_exploration=True, exploration_in_budget=True)
        assert chosen.dqn == thesis and chosen.solve == PRESETS[env].solve


def test_the_exploration_share_follows_the_learner_budget_and_given_episodes_win():
    from abshape_cli.requests import TRAIN_OPTIONS, configure

    chosen = automatic_preset("MountainCar-v0")
    assert chosen.explore.episode_share == 0.05 and chosen.explore.episodes == 25
    assert apply_settings(chosen, {"dqn.episodes": 1000}).explore.episodes == 50
    assert apply_settings(chosen, {"dqn.episodes": 40}).explore.episodes == 10  # never below the range episodes
    for options, settings in (({"explore_episodes": 77}, None), ({}, ["explore.episodes=77"])):
        keys = {name: key and key.format(agent="dqn") for name, key in TRAIN_OPTIONS["control"].items()}
        given, _ = configure(chosen, "MountainCar-v0", options, keys, None, settings)
        assert given.explore.episodes == 77 and given.explore.episode_share == 0.0
    assert PRESETS["MountainCar-v0"].explore.episodes == 500  # Table 4.1 keeps its count


def test_task_preset_is_the_automatic_one_and_user_settings_still_override():
    assert task_preset("CartPole-v1") == automatic_preset("CartPole-v1")
    chosen = apply_settings(task_preset("CartPole-v1"), {"explore.partitions": "4,4,4,4", "amdp.goal": "x0 > 0",
                                                         "amdp.reward_mode": "step-penalty"})
    assert chosen.explore.abstract_bins == (4, 4, 4, 4) and not chosen.amdp.goal_free
    chosen.amdp.require_goal("CartPole-v1")


def test_explore_config_still_validates_its_bounds_fields():
    base = task_preset("CartPole-v1").explore
    for bad in ({"bounds_quantile": 0.5}, {"bounds_margin": -0.1}, {"bounds_ratio": 0.5}):
        with pytest.raises(AbshapeError):
            dataclasses.replace(base, **bad)
    assert isinstance(base, ExploreConfig)


def test_replaying_the_exploration_needs_the_learner_to_act_every_step():
    from abshape_cli.errors import AbshapeError

    chosen = automatic_preset("CartPole-v1")
    replaying = dataclasses.replace(chosen, dqn=dataclasses.replace(chosen.dqn, replay_exploration=True))
    with pytest.raises(AbshapeError, match="dqn.replay_exploration=false or --set shaping.action_repeat=1"):
        dataclasses.replace(replaying, shaping=dataclasses.replace(chosen.shaping, action_repeat=4))


def test_the_learner_goes_on_with_the_schedule_from_the_explorations_episodes():
    """``dqn.exploration_in_budget``: a method that explores trains the budget's remaining episodes, at the
    ε the whole schedule has from the exploration's last episode on; one that does not is unchanged."""
    from abshape_cli.agents.dqn import epsilon_at
    from abshape_cli.pipeline.training import batch_key, learner_config

    chosen = automatic_preset("Acrobot-v1")
    preset = dataclasses.replace(chosen, dqn=dataclasses.replace(chosen.dqn, replay_exploration=True,
                                                                 exploration_in_budget=True))
    explored = preset.explore.episodes
    assert explored == 15  # a twentieth of 300
    learner = learner_config(preset, explores=True)
    assert learner.episodes == 300 - 15 and learner_config(preset, explores=False) == preset.dqn
    for episode in (0, 1, 100, learner.episodes - 1):
        assert epsilon_at(episode, learner) == pytest.approx(epsilon_at(explored + episode, preset.dqn))
    assert batch_key("upsa", preset) == ("Acrobot-v1", learner) != batch_key("dqn", preset)
    short = dataclasses.replace(preset, dqn=dataclasses.replace(preset.dqn, episodes=4))  # 10 range episodes
    assert short.explore.episodes == 10 and learner_config(short, explores=True).episodes == 1
    assert learner_config(short, explores=True).epsilon_start == pytest.approx(short.dqn.epsilon_end)



@pytest.mark.parametrize("spent", [0, 1_000, 9_000, 20_000, 99_999])
def test_sb3s_learner_goes_on_with_the_schedule_from_the_explorations_steps(spent):
    """``sb3.exploration_in_budget``: SB3's learner trains the steps the exploration left of ``n_timesteps``,
    with the ε SB3's whole schedule has from the exploration's last step on (before and after the schedule
    reaches its final ε), and its ``learning_starts`` counted from the same step."""
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.utils import LinearSchedule

    from abshape_cli.pipeline.training import sb3_learner_config

    whole = dataclasses.replace(automatic_preset("MountainCar-v0").sb3, n_timesteps=100_000)  # ε falls over 20 000
    assert whole.exploration_in_budget and whole.learning_starts == 1_000
    learner = sb3_learner_config(whole, spent)
    if not spent:
        assert learner == whole
        return
    assert learner.n_timesteps == whole.n_timesteps - spent
    assert learner.learning_starts == max(whole.learning_starts - spent, 0)

    def epsilon(cfg, step: int) -> float:  # SB3's ε after ``step`` of the cfg's steps
        schedule = LinearSchedule(cfg.exploration_initial_eps, cfg.exploration_final_eps, cfg.exploration_fraction)
        return schedule(1.0 - step / cfg.n_timesteps)

    for step in (0, 1, 5_000, 10_999, learner.n_timesteps - 1):
        assert epsilon(learner, step) == pytest.approx(epsilon(whole, spent + step))
    assert dataclasses.replace(whole, exploration_in_budget=False) == sb3_learner_config(
        dataclasses.replace(whole, exploration_in_budget=False), spent)


@pytest.mark.parametrize("gradient_steps, learning_starts", [(-1, 0), (3, 50)])
def test_the_replayed_steps_updates_are_those_sb3_makes_over_as_many_steps_of_its_own(gradient_steps, learning_starts):
    """``sb3.replay_updates = before``: the runs of gradient steps between target syncs that
    :func:`sb3_replay_schedule` gives for N steps are the ones SB3's DQN makes when it trains N steps itself."""
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import DQN

    from abshape_cli.pipeline.training import sb3_replay_schedule

    cfg = SB3Config(n_timesteps=230, train_freq=4, gradient_steps=gradient_steps, target_update_interval=30,
                    learning_starts=learning_starts, batch_size=8, buffer_size=1_000, net_arch=(8,))
    made = [0]

    class Counting(DQN):
        def train(self, gradient_steps: int, batch_size: int = 100) -> None:
            made[-1] += gradient_steps
            super().train(gradient_steps, batch_size)

        def _on_step(self) -> None:
            if (self._n_calls + 1) % self.target_update_interval == 0:  # the step DQN._on_step syncs at
                made.append(0)
            super()._on_step()

    model = Counting("MlpPolicy", gym.make("CartPole-v1"), learning_starts=cfg.learning_starts, batch_size=8,
                     buffer_size=1_000, train_freq=cfg.train_freq, gradient_steps=cfg.gradient_steps,
                     target_update_interval=cfg.target_update_interval, policy_kwargs={"net_arch": [8]}, seed=0,
                     device="cpu")
    model.learn(total_timesteps=cfg.n_timesteps)  # SB3 ends on a whole rollout: 232 steps
    assert made == sb3_replay_schedule(cfg, model.num_timesteps) and sum(made) > 0
    with pytest.raises(AbshapeError, match="sb3.replay_exploration=true"):
        SB3Config(replay_updates="before")


def test_an_exploration_longer_than_sb3s_budget_is_refused_with_what_to_do():
    from abshape_cli.pipeline.training import sb3_learner_config

    whole = dataclasses.replace(automatic_preset("Acrobot-v1").sb3, n_timesteps=3_000)
    with pytest.raises(AbshapeError, match="give more steps, or --set sb3.exploration_in_budget=false"):
        sb3_learner_config(whole, 3_000)
