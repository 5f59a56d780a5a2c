"""Goal predicates over abstract-state centres (thesis §4.2.4), written as small expressions.

An expression such as ``"position > 0.5"`` or ``"abs(paddle_x - fruit_x) < 10 and abs(paddle_v) < 3"``
is parsed with :mod:`ast` and evaluated by walking a whitelist of node types over numpy arrays: no
``eval``, no attribute access, no calls but ``abs``, no names but the state's dimensions.

>>> import numpy as np
>>> goal_mask("x > 0.5 and not y < 0", ("x", "y"), np.array([[0.6, 1.0], [0.6, -1.0], [0.1, 1.0]]))
array([ True, False, False])
"""

from __future__ import annotations

import ast
import operator

import numpy as np

from abshape_cli.errors import AbshapeError

_COMPARE = {ast.Gt: operator.gt, ast.GtE: operator.ge, ast.Lt: operator.lt, ast.LtE: operator.le,
            ast.Eq: operator.eq, ast.NotEq: operator.ne}
_BINARY = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv}


def goal_mask(expression: str, names: tuple[str, ...], centres: np.ndarray) -> np.ndarray:
    """Evaluate ``expression`` on every row of ``centres`` (columns named by ``names``): a bool mask."""
    try:
        tree = ast.parse(expression, mode="eval")
    except SyntaxError:
        raise AbshapeError(f"goal '{expression}' is not a valid expression; e.g. --goal \"position > 0.5\"") from None
    columns = {name: centres[:, i] for i, name in enumerate(names)}
    result = _evaluate(tree.body, columns, expression)
    if not isinstance(result, np.ndarray) or result.dtype != bool:
        raise AbshapeError(f"goal '{expression}' is not a condition; compare a dimension, e.g. \"{names[0]} > 0\"")
    return result


def _evaluate(node: ast.AST, columns: dict, expression: str):
    match node:
        case ast.Constant(value=value) if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        case ast.Name(id=name) if name in columns:
            return columns[name]
        case ast.Name(id=name):
            raise AbshapeError(f"goal '{expression}' uses unknown dimension '{name}'; the dimensions are: "
                               + ", ".join(columns))
        case ast.UnaryOp(op=ast.USub(), operand=operand):
            return -_evaluate(operand, columns, expression)
        case ast.UnaryOp(op=ast.Not(), operand=operand):
            return ~_as_condition(_evaluate(operand, columns, expression), expression)
        case ast.BinOp(op=op, left=left, right=right) if type(op) in _BINARY:
            return _BINARY[type(op)](_evaluate(left, columns, expression), _evaluate(right, columns, expression))
        case ast.Call(func=ast.Name(id="abs"), args=[arg], keywords=[]):
            return np.abs(_evaluate(arg, columns, expression))
        case ast.Compare(left=left, ops=ops, comparators=comparators) if all(type(o) in _COMPARE for o in ops):
            # a < b < c means (a < b) and (b < c), as in Python
            values = [_evaluate(n, columns, expression) for n in [left, *comparators]]
            result = np.ones(len(next(iter(columns.values()))), dtype=bool)
            for comparison, a, b in zip(ops, values, values[1:]):
                result &= _COMPARE[type(comparison)](a, b)
            return result
        case ast.BoolOp(op=op, values=values):
            parts = [_as_condition(_evaluate(v, columns, expression), expression) for v in values]
            combine = np.logical_and if isinstance(op, ast.And) else np.logical_or
            return combine.reduce(parts)
    raise AbshapeError(f"goal '{expression}' uses '{ast.unparse(node)}', which goals do not allow; use dimension "
                       "names, numbers, + - * /, abs(), comparisons, and/or/not")


def _as_condition(value, expression: str) -> np.ndarray:
    if not isinstance(value, np.ndarray) or value.dtype != bool:
        raise AbshapeError(f"goal '{expression}': and/or/not need conditions on both sides")
    return value
