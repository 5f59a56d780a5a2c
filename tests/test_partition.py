import numpy as np
import pytest

from abshape_cli.abstraction.partition import UniformPartition, parse_bins
from abshape_cli.errors import AbshapeError


def mountain_car(bins=(50, 50)):
    return UniformPartition((-1.2, -0.07), (0.6, 0.07), bins, ("position", "velocity"))


def test_bounds_map_to_first_and_last_bins():
    p = mountain_car()
    assert p.index([-1.2, -0.07]) == 0
    assert p.index([0.6, 0.07]) == p.n_states - 1
    assert p.index([0.5999, 0.0]) == 49 * 50 + 25


@pytest.mark.parametrize("state, expected", [([-9.0, 0.0], (0, 25)), ([9.0, 0.0], (49, 25)),
                                             ([0.0, -1.0], None), ([0.0, 1.0], None)])
def test_out_of_range_values_fall_into_edge_bins(state, expected):
    p = mountain_car()
    z = p.index(state)
    row, col = divmod(z, 50)
    if expected:
        assert (row, col) == expected
    else:
        assert col in (0, 49)


def test_per_dimension_bin_counts_and_row_major_order():
    p = UniformPartition((0, 0, 0), (1, 1, 1), (2, 3, 4), ("a", "b", "c"))
    assert p.n_states == 24
    assert p.index([0.99, 0.0, 0.0]) == 12
    assert p.index([0.0, 0.99, 0.0]) == 8
    assert p.index([0.0, 0.0, 0.99]) == 3
    centres = p.centres()
    assert centres.shape == (24, 3)
    assert np.array_equal(p.indices(centres), np.arange(24))


def test_scalar_and_batch_index_agree():
    p = mountain_car((7, 3))
    rng = np.random.default_rng(0)
    states = rng.uniform([-2.0, -0.1], [1.0, 0.1], size=(2000, 2))
    assert np.array_equal(p.indices(states), [p.index(s) for s in states])


@pytest.mark.parametrize("text", ["50,x", "", "50;50", "0,5", "-3"])
def test_malformed_partitions_are_user_errors(text):
    with pytest.raises(AbshapeError):
        parse_bins(text)


def test_dimension_mismatch_is_a_user_error():
    with pytest.raises(AbshapeError, match="one count per dimension"):
        UniformPartition((0, 0), (1, 1), (5,), ("x", "y"))


def test_round_trip_through_dict():
    p = mountain_car((10, 20))
    assert UniformPartition.from_dict(p.to_dict()) == p
