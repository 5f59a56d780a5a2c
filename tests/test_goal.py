import numpy as np
import pytest

from abshape_cli.abstraction.goal import goal_mask
from abshape_cli.errors import AbshapeError

CENTRES = np.array([[0.6, 0.01], [0.4, -0.02], [0.55, -0.05]])
NAMES = ("position", "velocity")


@pytest.mark.parametrize("expression, expected", [
    ("position > 0.5", [True, False, True]),
    ("position > 0.5 and velocity >= 0", [True, False, False]),
    ("not position > 0.5 or abs(velocity) > 0.04", [False, True, True]),
    ("0.5 < position < 0.58", [False, False, True]),
    ("position - 2 * velocity > 0.64", [False, False, True]),
])
def test_expressions(expression, expected):
    assert goal_mask(expression, NAMES, CENTRES).tolist() == expected


@pytest.mark.parametrize("expression", [
    "__import__('os').system('true')", "position.real > 0", "open('x')", "height > 1", "position >",
    "position + 1", "[x for x in position]", "lambda: 1",
])
def test_unsafe_or_malformed_expressions_are_rejected(expression):
    with pytest.raises(AbshapeError):
        goal_mask(expression, NAMES, CENTRES)
