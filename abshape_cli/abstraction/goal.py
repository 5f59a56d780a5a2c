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
import math
import operator

import numpy as np

from abshape_cli.errors import AbshapeError

_COMPARE = {ast.Gt: operator.gt, ast.GtE: operator.ge, ast.Lt: operator.lt, ast.LtE: operator.le,
            ast.Eq: operator.eq, ast.NotEq: operator.ne}
_BINARY = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv}
MAX_LENGTH = 2000
"""Characters in a goal expression at most (the thesis's longest, Catcher's, has 55)."""
MAX_DEPTH = 50
"""Nesting of a goal expression at most (``not not …``, parentheses): deeper ones would exhaust Python's
parser and evaluator stacks long before they meant anything."""


def parse_goal(expression: str, names: tuple[str, ...]) -> ast.expr:
    """``expression``'s syntax tree, checked without evaluating it: valid, not too long or deep, only the
    allowed node types and the state's dimension names. A one-line :class:`AbshapeError` otherwise."""
    shown = _shown(expression)
    if len(expression) > MAX_LENGTH:
        raise AbshapeError(f"goal '{shown}' is {len(expression):,} characters long; at most {MAX_LENGTH:,}")
    try:
        tree = ast.parse(expression, mode="eval")
    except (SyntaxError, ValueError):  # ValueError: a null byte
        raise AbshapeError(f"goal '{shown}' is not a valid expression; e.g. --goal \"position > 0.5\"") from None
    except (RecursionError, MemoryError):
        raise AbshapeError(f"goal '{shown}' is nested too deeply; at most {MAX_DEPTH} levels") from None
    stack: list[tuple[ast.AST, int]] = [(tree.body, 1)]
    while stack:  # iterative, so that depth itself cannot exhaust the stack
        node, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise AbshapeError(f"goal '{shown}' is nested too deeply; at most {MAX_DEPTH} levels")
        _allowed(node, names, shown)
        stack += [(child, depth + 1) for child in ast.iter_child_nodes(node)
                  if not isinstance(child, (ast.operator, ast.cmpop, ast.boolop, ast.unaryop, ast.expr_context))]
    return tree.body


def _shown(expression: str) -> str:
    """The expression as messages quote it: printable, and cut to 80 characters."""
    printable = "".join(ch if ch.isprintable() else "?" for ch in expression)
    return printable if len(printable) <= 80 else printable[:77] + "..."


def _allowed(node: ast.AST, names: tuple[str, ...], expression: str) -> None:
    match node:
        case ast.Constant(value=value) if isinstance(value, (int, float)) and not isinstance(value, bool):
            if not math.isfinite(value):
                raise AbshapeError(f"goal '{expression}' has the number {value}; numbers must be finite")
            return
        case ast.Name(id=name) if name in names:
            return
        case ast.Name(id=name) if name != "abs":
            raise AbshapeError(f"goal '{expression}' uses unknown dimension '{name}'; the dimensions are: "
                               + ", ".join(names))
        case ast.UnaryOp(op=ast.USub() | ast.Not()) | ast.BoolOp():
            return
        case ast.BinOp(op=op) if type(op) in _BINARY:
            return
        case ast.Call(func=ast.Name(id="abs"), args=[_], keywords=[]):
            return
        case ast.Compare(ops=ops) if all(type(o) in _COMPARE for o in ops):
            return
    if isinstance(node, ast.Name) and node.id == "abs":  # abs as a value, not called: only the call's own child
        return
    raise AbshapeError(f"goal '{expression}' uses '{ast.unparse(node)}', which goals do not allow; use dimension "
                       "names, numbers, + - * /, abs(), comparisons, and/or/not")


def goal_mask(expression: str, names: tuple[str, ...], centres: np.ndarray) -> np.ndarray:
    """Evaluate ``expression`` on every row of ``centres`` (columns named by ``names``): a bool mask."""
    body = parse_goal(expression, names)
    expression = _shown(expression)
    columns = {name: centres[:, i] for i, name in enumerate(names)}
    with np.errstate(all="ignore"):  # every result is checked: a division by zero or an overflow is an error
        result = _evaluate(body, columns, expression, len(centres))
    if not isinstance(result, np.ndarray) or result.dtype != bool:
        raise AbshapeError(f"goal '{expression}' is not a condition; compare a dimension, e.g. \"{names[0]} > 0\"")
    return result


def _finite(value, expression: str, node: ast.AST):
    if not np.all(np.isfinite(value)):
        raise AbshapeError(f"goal '{expression}': '{ast.unparse(node)}' is not a finite number at some abstract "
                           "state's centre (an overflow)")
    return value


def _evaluate(node: ast.AST, columns: dict, expression: str, n: int):
    match node:
        case ast.Constant(value=value) if isinstance(value, (int, float)) and not isinstance(value, bool):
            return _finite(float(value), expression, node)
        case ast.Name(id=name) if name in columns:
            return columns[name]
        case ast.UnaryOp(op=ast.USub(), operand=operand):
            return -_number(_evaluate(operand, columns, expression, n), expression)
        case ast.UnaryOp(op=ast.Not(), operand=operand):
            return ~_as_condition(_evaluate(operand, columns, expression, n), expression)
        case ast.BinOp(op=op, left=left, right=right) if type(op) in _BINARY:
            a = _evaluate(left, columns, expression, n)
            b = _evaluate(right, columns, expression, n)
            if isinstance(op, ast.Div) and np.any(np.asarray(b) == 0):
                raise AbshapeError(f"goal '{expression}' divides by zero in '{ast.unparse(node)}' (at some abstract "
                                   "state's centre)")
            return _finite(_BINARY[type(op)](a, b), expression, node)
        case ast.Call(func=ast.Name(id="abs"), args=[arg], keywords=[]):
            return np.abs(_evaluate(arg, columns, expression, n))
        case ast.Compare(left=left, ops=ops, comparators=comparators) if all(type(o) in _COMPARE for o in ops):
            # a < b < c means (a < b) and (b < c), as in Python
            values = [_evaluate(c, columns, expression, n) for c in [left, *comparators]]
            result = np.ones(n, dtype=bool)
            for comparison, a, b in zip(ops, values, values[1:]):
                result &= _COMPARE[type(comparison)](a, b)
            return result
        case ast.BoolOp(op=op, values=values):
            parts = [_as_condition(_evaluate(v, columns, expression, n), expression) for v in values]
            combine = np.logical_and if isinstance(op, ast.And) else np.logical_or
            return combine.reduce(parts)
    raise AbshapeError(f"goal '{expression}' uses '{ast.unparse(node)}', which goals do not allow; use dimension "
                       "names, numbers, + - * /, abs(), comparisons, and/or/not")


def _number(value, expression: str):
    if isinstance(value, np.ndarray) and value.dtype == bool:
        raise AbshapeError(f"goal '{expression}': '-' needs a number, not a condition; negate a condition with not")
    return value


def _as_condition(value, expression: str) -> np.ndarray:
    if not isinstance(value, np.ndarray) or value.dtype != bool:
        raise AbshapeError(f"goal '{expression}': and/or/not need conditions on both sides")
    return value
