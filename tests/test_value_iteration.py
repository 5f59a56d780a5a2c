import itertools

import numpy as np
import pytest

from abshape_cli.abstraction.amdp import AMDP, build_amdp, extend
from abshape_cli.abstraction.value_iteration import value_iteration


def random_amdp(rng, n=6, max_degree=3, reward_range=(-3.0, 0.0)):
    """Goal = state n-1; every other state has 1..max_degree successors, one of them on a chain to the goal."""
    src, dst = [], []
    for s in range(n - 1):
        successors = {s + 1} | set(rng.integers(0, n, size=rng.integers(0, max_degree)).tolist())
        successors.discard(s)
        for t in sorted(successors):
            src.append(s)
            dst.append(t)
    reward = rng.uniform(*reward_range, size=len(src))
    goal = np.zeros(n, dtype=bool)
    goal[n - 1] = True
    return AMDP(n, np.array(src), np.array(dst), reward, goal, np.ones(n, dtype=bool))


def brute_force_values(amdp, gamma):
    """Max over every stationary deterministic policy of its exact value (a linear solve each)."""
    n = amdp.n_states
    choices = [np.flatnonzero(amdp.src == s) for s in range(n)]
    non_goal = [s for s in range(n) if not amdp.goal[s]]
    best = np.full(n, -np.inf)
    for policy in itertools.product(*(choices[s] for s in non_goal)):
        P, r = np.zeros((n, n)), np.zeros(n)
        for s, edge in zip(non_goal, policy):
            P[s, amdp.dst[edge]] = 1.0
            r[s] = amdp.reward[edge]
        best = np.maximum(best, np.linalg.solve(np.eye(n) - gamma * P, r))
    return best


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("gamma", [0.9, 0.995])
def test_matches_brute_force_on_random_amdps(seed, gamma):
    rng = np.random.default_rng(seed)
    amdp = random_amdp(rng, reward_range=(-3.0, 0.5) if seed % 2 else (-3.0, 0.0))
    result = value_iteration(amdp, gamma, tol=1e-12)
    np.testing.assert_allclose(result.values, brute_force_values(amdp, gamma), atol=1e-6)
    assert result.reaches_goal.all()


def chain(n=5):
    """0 → 1 → … → n-1 (goal), step penalty."""
    src = np.arange(n - 1)
    goal = np.zeros(n, dtype=bool)
    goal[-1] = True
    return AMDP(n, src, src + 1, -np.ones(n - 1), goal, np.ones(n, dtype=bool))


def test_step_penalty_values_are_discounted_distances():
    result = value_iteration(chain(), 0.9)
    distance = np.array([4, 3, 2, 1, 0])
    np.testing.assert_allclose(result.values, -(1 - 0.9 ** distance) / (1 - 0.9))
    assert result.iterations <= 5


def test_dead_end_gets_the_worst_finite_value_not_zero():
    base = chain()
    # state 5 is seen (entered from 0) but never left: a dead end
    amdp = AMDP(6, np.array([0, 0, 1, 2, 3]), np.array([1, 5, 2, 3, 4]), -np.ones(5),
                np.r_[base.goal, False], np.ones(6, dtype=bool))
    result = value_iteration(amdp, 0.9)
    assert result.values[5] == pytest.approx(result.values[0])
    assert result.values[5] == result.worst < 0
    assert not result.reaches_goal[5]


@pytest.mark.parametrize("unseen, expected", [("worst", "worst"), ("zero", 0.0)])
def test_unseen_state_rules(unseen, expected):
    seen = np.ones(6, dtype=bool)
    seen[5] = False
    amdp = AMDP(6, np.arange(4), np.arange(1, 5), -np.ones(4), np.r_[chain().goal, False], seen)
    result = value_iteration(amdp, 0.9, unseen=unseen)
    assert result.values[5] == (result.worst if expected == "worst" else expected)


def test_zero_rule_makes_an_entered_unseen_state_a_false_goal_when_re_solved():
    """The thesis's rule (§4.3): an unexplored state is worth 0, so after re-solving with the transition
    into it, its predecessor looks one step from a goal. We keep the rule (its harm: docs/readings.md)."""
    seen = np.ones(6, dtype=bool)
    seen[5] = False
    amdp = AMDP(6, np.arange(4), np.arange(1, 5), -np.ones(4), np.r_[chain().goal, False], seen)
    amdp = extend(amdp, np.array([0]), np.array([5]), np.array([-1.0]))
    assert value_iteration(amdp, 0.9, unseen="zero").values[0] == pytest.approx(-1.0)
    assert value_iteration(amdp, 0.9, unseen="worst").values[0] == pytest.approx(-(1 - 0.9 ** 4) / 0.1)


def test_build_amdp_averages_accumulated_rewards():
    amdp = build_amdp(4, np.array([0, 0, 1, 0]), np.array([1, 1, 2, 2]), np.array([-2.0, -4.0, -1.0, -7.0]),
                      np.array([0]), np.array([False, False, True, False]), "mean-return")
    assert amdp.src.tolist() == [0, 0, 1] and amdp.dst.tolist() == [1, 2, 2]
    assert amdp.reward.tolist() == [-3.0, -7.0, -1.0]
    assert amdp.seen.tolist() == [True, True, True, False]
    step = build_amdp(4, amdp.src, amdp.dst, amdp.reward, np.array([0]), amdp.goal, "step-penalty")
    assert step.reward.tolist() == [-1.0, -1.0, -1.0]


def test_extend_keeps_known_rewards_and_adds_new_edges():
    amdp = extend(chain(), np.array([0, 2]), np.array([1, 0]), np.array([-9.0, -2.0]))
    assert list(zip(amdp.src.tolist(), amdp.dst.tolist(), amdp.reward.tolist())) == [
        (0, 1, -1.0), (1, 2, -1.0), (2, 0, -2.0), (2, 3, -1.0), (3, 4, -1.0)]


def test_residual_is_finite_when_values_first_appear():
    """Regression: a state's first value (a rise from −∞) made the residual infinite, which the
    store's JSON refuses."""
    result = value_iteration(chain(3), 0.9)
    assert np.isfinite(result.residual) and result.residual == 0.0


def test_nearest_gives_unseen_states_the_value_of_their_nearest_valued_neighbour():
    # a 2×5 grid: the goal (4) is reached from 3; 0 is seen but leads nowhere (a dead end: the worst value);
    # the whole second row and 1, 2 were never seen
    goal = np.zeros(10, dtype=bool)
    goal[4] = True
    seen = np.zeros(10, dtype=bool)
    seen[[0, 3, 4]] = True
    amdp = AMDP(10, np.array([3]), np.array([4]), np.array([-1.0]), goal, seen)
    v = value_iteration(amdp, 1.0, unseen="nearest", grid=(2, 5)).values
    assert (v[0], v[3], v[4]) == (-1.0, -1.0, 0.0)  # the dead end: the worst finite value, −1
    assert v[1] == v[0] and v[2] == v[3] and v[5] == v[0] and v[8] == v[3] and v[9] == v[4]
    assert value_iteration(amdp, 1.0, unseen="worst").values[9] == -1.0  # where worst gives the cliff
    with pytest.raises(ValueError, match="grid"):
        value_iteration(amdp, 1.0, unseen="nearest")


def test_best_gives_unseen_states_the_best_value_and_leaves_dead_ends_at_the_worst():
    goal = np.zeros(10, dtype=bool)
    goal[4] = True
    seen = np.zeros(10, dtype=bool)
    seen[[0, 2, 3, 4]] = True
    amdp = AMDP(10, np.array([2, 3]), np.array([3, 4]), np.array([-1.0, -1.0]), goal, seen)
    v = value_iteration(amdp, 1.0, unseen="best").values
    assert (v[0], v[2], v[3], v[4]) == (-2.0, -2.0, -1.0, 0.0)  # the dead end 0 takes the worst finite value
    assert all(v[z] == 0.0 for z in (1, 5, 6, 7, 8, 9))  # never seen: the best, the goal's 0


def test_the_reward_unit_converts_abstract_steps_into_ground_reward():
    src, dst, starts = np.array([0, 1, 0]), np.array([1, 2, 1]), np.array([0])
    ground = np.array([-3.0, -1.0, 1.0])
    goal = np.array([False, False, True])
    assert build_amdp(3, src, dst, ground, starts, goal, "step-penalty").reward_unit == 5.0 / 3
    mean_return = build_amdp(3, src, dst, ground, starts, goal, "mean-return")
    assert mean_return.reward_unit == 1.0 and extend(mean_return, [2], [0], [-4.0]).reward_unit == 1.0
    again = AMDP.from_arrays(build_amdp(3, src, dst, ground, starts, goal, "step-penalty").to_arrays())
    assert again.reward_unit == 5.0 / 3
    older = {k: v for k, v in mean_return.to_arrays().items() if k != "reward_unit"}  # stored before the unit
    assert np.isnan(AMDP.from_arrays(older).reward_unit)
