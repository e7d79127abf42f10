"""Slip expressions ``s(t)`` of the prescribed-slip plant, read without running any code.

The expression comes from a config, a ``--set`` or a recorded MCAP log, so it is hostile
data. It is parsed with :mod:`ast` (parsing runs nothing) and only a whitelisted grammar
is accepted: numbers, ``t``, the constants ``pi`` and ``e``, ``+ - * /``, unary minus,
``**``, parentheses and a fixed set of math functions with fixed arities. The accepted
tree is turned into closures over plain floats (no ``eval``, no ``compile``); every
operation is float arithmetic, so each evaluation costs O(size) whatever the numbers:
``9**9**9`` is an overflow, found when the constant part is folded, not a 20-minute
big-integer power.

:func:`check_grid` evaluates the same tree with numpy over every time the plant will
sample, before a run starts, and names the first ``t`` at which the value is not finite,
not in (-1, 1), or a domain error.
"""

from __future__ import annotations

import ast
import math
from collections.abc import Callable
from typing import Any

import numpy as np

MAX_CHARS = 256  # the paper's expressions are ~15 characters
MAX_NODES = 128
MAX_GRID = 4_000_000  # sample times checked before a run (chunked; ~1 s of numpy)

SlipFunction = Callable[[float], float]


class SlipExpressionError(ValueError):
    """A slip expression outside the grammar, or with a bad value; names the problem."""


# name: (math version, numpy version, arity)
FUNCTIONS: dict[str, tuple[Callable[..., float], Callable[..., Any], int]] = {
    "sin": (math.sin, np.sin, 1), "cos": (math.cos, np.cos, 1), "tan": (math.tan, np.tan, 1),
    "asin": (math.asin, np.arcsin, 1), "acos": (math.acos, np.arccos, 1),
    "atan": (math.atan, np.arctan, 1), "atan2": (math.atan2, np.arctan2, 2),
    "sinh": (math.sinh, np.sinh, 1), "cosh": (math.cosh, np.cosh, 1),
    "tanh": (math.tanh, np.tanh, 1), "exp": (math.exp, np.exp, 1),
    "log": (math.log, np.log, 1), "log10": (math.log10, np.log10, 1),
    "log2": (math.log2, np.log2, 1), "sqrt": (math.sqrt, np.sqrt, 1),
    "abs": (math.fabs, np.abs, 1), "fabs": (math.fabs, np.abs, 1),
    "floor": (lambda x: float(math.floor(x)), np.floor, 1),
    "ceil": (lambda x: float(math.ceil(x)), np.ceil, 1),
    "min": (min, np.minimum, 2), "max": (max, np.maximum, 2),
    "hypot": (math.hypot, np.hypot, 2),
}
CONSTANTS = {"pi": math.pi, "e": math.e}

# a node of the checked tree: ("t",) | ("num", v) | ("neg", a) | (op, a, b) | ("call", f, args)
Node = tuple[Any, ...]
_BINOPS = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.Pow: "**"}
_REFUSED_OPS = {ast.Mod: "%", ast.FloorDiv: "//", ast.MatMult: "@", ast.LShift: "<<",
                ast.RShift: ">>", ast.BitOr: "|", ast.BitXor: "^", ast.BitAnd: "&"}


def _scalar(op: str, a: float, b: float) -> float:
    if op == "+":
        return a + b
    if op == "-":
        return a - b
    if op == "*":
        return a * b
    if op == "/":
        return a / b
    return math.pow(a, b)  # float power: O(1); a negative base with a fraction raises


def _vector(op: str, a: Any, b: Any) -> Any:
    if op == "+":
        return a + b
    if op == "-":
        return a - b
    if op == "*":
        return a * b
    if op == "/":
        return np.divide(a, b)
    return np.power(a, b)


def parse(expr: str) -> Node:
    """The checked tree of ``expr``; raises SlipExpressionError naming what is refused."""
    if not isinstance(expr, str):
        raise SlipExpressionError(f"slip expression must be a string, got {type(expr).__name__}")
    if len(expr) > MAX_CHARS:
        raise SlipExpressionError(f"slip expression is {len(expr)} characters long; "
                                  f"allowed at most {MAX_CHARS}")
    try:
        tree = ast.parse(expr.strip(), mode="eval")
    except (SyntaxError, ValueError, MemoryError, RecursionError) as e:
        msg = getattr(e, "msg", None) or str(e) or type(e).__name__
        raise SlipExpressionError(f"slip expression {expr!r}: {msg}") from None
    count = sum(1 for _ in ast.walk(tree))
    if count > MAX_NODES:
        raise SlipExpressionError(f"slip expression {expr!r}: {count} terms; allowed at "
                                  f"most {MAX_NODES}")
    node = _check(tree.body, expr)
    return _fold(node, expr)


def _check(n: ast.AST, expr: str) -> Node:
    def bad(what: str) -> SlipExpressionError:
        return SlipExpressionError(f"slip expression {expr!r}: {what} is not allowed (use "
                                   "numbers, t, pi, e, + - * / **, parentheses and "
                                   + ", ".join(FUNCTIONS) + ")")

    if isinstance(n, ast.Constant):
        v = n.value
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise bad(f"the constant {v!r}")
        try:
            f = float(v)
        except OverflowError:
            raise bad("a number this large") from None
        if not math.isfinite(f):
            raise bad("a number this large")
        return ("num", f)
    if isinstance(n, ast.Name):
        if n.id == "t":
            return ("t",)
        if n.id in CONSTANTS:
            return ("num", CONSTANTS[n.id])
        raise SlipExpressionError(f"slip expression {expr!r}: unknown name {n.id!r}")
    if isinstance(n, ast.UnaryOp) and isinstance(n.op, ast.USub | ast.UAdd):
        a = _check(n.operand, expr)
        return ("neg", a) if isinstance(n.op, ast.USub) else a
    if isinstance(n, ast.BinOp):
        if type(n.op) not in _BINOPS:
            raise bad(f"the operator {_REFUSED_OPS.get(type(n.op), type(n.op).__name__)}")
        return (_BINOPS[type(n.op)], _check(n.left, expr), _check(n.right, expr))
    if isinstance(n, ast.Call):
        if not isinstance(n.func, ast.Name) or n.func.id not in FUNCTIONS:
            name = n.func.id if isinstance(n.func, ast.Name) else ast.unparse(n.func)
            raise SlipExpressionError(f"slip expression {expr!r}: unknown name {name!r} "
                                      "(not one of the allowed functions)")
        arity = FUNCTIONS[n.func.id][2]
        if n.keywords or len(n.args) != arity or any(isinstance(a, ast.Starred)
                                                     for a in n.args):
            raise SlipExpressionError(f"slip expression {expr!r}: {n.func.id} takes "
                                      f"{arity} argument{'s' if arity > 1 else ''}")
        return ("call", n.func.id, tuple(_check(a, expr) for a in n.args))
    raise bad(type(n).__name__ if not isinstance(n, ast.operator | ast.unaryop)
              else f"the operator {type(n).__name__}")


def _fold(node: Node, expr: str) -> Node:
    """Evaluate the parts that do not depend on t now: their errors are refused here."""
    kind = node[0]
    if kind in ("t", "num"):
        return node
    if kind == "neg":
        kids: tuple[Node, ...] = (_fold(node[1], expr),)
        rebuilt: Node = ("neg", kids[0])
    elif kind == "call":
        kids = tuple(_fold(a, expr) for a in node[2])
        rebuilt = ("call", node[1], kids)
    else:
        kids = (_fold(node[1], expr), _fold(node[2], expr))
        rebuilt = (kind, *kids)
    if all(k[0] == "num" for k in kids):
        v = _compile(rebuilt)(0.0)
        if not math.isfinite(v):
            raise SlipExpressionError(f"slip expression {expr!r}: its constant part "
                                      f"{_text(rebuilt)} is {v} (overflow, division by "
                                      "zero or a domain error)")
        return ("num", v)
    return rebuilt


def _text(node: Node) -> str:
    """The node written back, short (for messages)."""
    kind = node[0]
    if kind == "t":
        out = "t"
    elif kind == "num":
        out = f"{node[1]:g}"
    elif kind == "neg":
        out = f"-({_text(node[1])})"
    elif kind == "call":
        out = f"{node[1]}({', '.join(_text(a) for a in node[2])})"
    else:
        a, b = (_text(x) if x[0] in ("t", "num") else f"({_text(x)})" for x in node[1:])
        out = f"{a}{kind}{b}"
    return out if len(out) <= 60 else out[:57] + "..."


def _ieee(np_fn: Callable[..., Any], *args: float) -> float:
    """What numpy gives where a math function raises (inf, nan): the per-step value is
    then the very value check_grid saw, and stepping never raises."""
    with np.errstate(all="ignore"):
        return float(np_fn(*(np.float64(a) for a in args)))


def _compile(node: Node) -> SlipFunction:
    """Closures over floats for the per-step evaluation (no code object is made). Plain
    float arithmetic on the fast path; IEEE results (as numpy's) where math raises."""
    kind = node[0]
    if kind == "t":
        return lambda t: t
    if kind == "num":
        v = float(node[1])
        return lambda t: v
    if kind == "neg":
        a = _compile(node[1])
        return lambda t: -a(t)
    if kind == "call":
        fn, np_fn, _ = FUNCTIONS[node[1]]
        args = [_compile(a) for a in node[2]]
        if len(args) == 1:
            a0 = args[0]

            def call1(t: float) -> float:
                x = a0(t)
                try:
                    return float(fn(x))
                except (ValueError, OverflowError):
                    return _ieee(np_fn, x)
            return call1
        a0, a1 = args

        def call2(t: float) -> float:
            x, y = a0(t), a1(t)
            try:
                return float(fn(x, y))
            except (ValueError, OverflowError):
                return _ieee(np_fn, x, y)
        return call2
    op = kind
    a, b = _compile(node[1]), _compile(node[2])
    if op == "+":
        return lambda t: a(t) + b(t)
    if op == "-":
        return lambda t: a(t) - b(t)
    if op == "*":
        return lambda t: a(t) * b(t)
    np_op = np.divide if op == "/" else np.power

    def binop(t: float) -> float:
        x, y = a(t), b(t)
        try:
            return _scalar(op, x, y)
        except (ValueError, ZeroDivisionError, OverflowError):
            return _ieee(np_op, x, y)
    return binop


def _evaluate(node: Node, t: np.ndarray) -> np.ndarray:
    kind = node[0]
    if kind == "t":
        return t
    if kind == "num":
        return np.full_like(t, node[1])
    if kind == "neg":
        return -_evaluate(node[1], t)
    if kind == "call":
        return FUNCTIONS[node[1]][1](*(_evaluate(a, t) for a in node[2]))
    return _vector(kind, _evaluate(node[1], t), _evaluate(node[2], t))


def compile_slip(expr: str) -> tuple[Node, SlipFunction]:
    """The checked tree and the float function of ``expr`` (the grid is not yet checked)."""
    node = parse(expr)
    return node, _compile(node)


def check_grid(expr: str, node: Node, t_end: float, dt: float, h: float = 1e-4) -> None:
    """Refuse ``expr`` if it is not finite, or not in (-1, 1), at a time the plant samples.

    The plant samples s(t) at its steps k dt for t in [0, t_end + dt] and at t +- h (for
    the slip rate). Up to MAX_GRID steps are checked one by one; a longer run is checked
    at MAX_GRID evenly spread steps.
    """
    n = int(math.ceil(t_end / dt)) + 2 if dt > 0 and math.isfinite(t_end) else 2
    n = max(2, n)
    stride = max(1.0, n / MAX_GRID)
    steps = min(n, MAX_GRID)
    chunk = 1_000_000
    with np.errstate(all="ignore"):
        for i0 in range(0, steps, chunk):
            k = np.arange(i0, min(steps, i0 + chunk), dtype=float) * stride
            base = k * dt
            first: tuple[float, float] | None = None  # the earliest offending (t, value)
            for t in (base - h, base, base + h):
                v = _evaluate(node, t)
                bad = ~np.isfinite(v) | (v <= -1.0) | (v >= 1.0)
                if bad.any():
                    i = int(np.argmax(bad))
                    if first is None or t[i] < first[0]:
                        first = (float(t[i]), float(v[i]))
            if first is not None:
                ti, vi = first
                if math.isfinite(vi):
                    raise SlipExpressionError(f"slip expression {expr!r} gives {vi:g} "
                                              f"at t={ti:.6g} s; allowed (-1, 1)")
                raise SlipExpressionError(
                    f"slip expression {expr!r} fails at t={ti:.6g} s: not a finite "
                    "number (division by zero, domain error or overflow)")


def slip_function(expr: str, t_end: float = 2.0, dt: float = 1e-3) -> SlipFunction:
    """The slip s(t) of ``expr`` as a float function, checked over [0, t_end] on steps dt.

    Raises SlipExpressionError (a ValueError) naming the refused construct or the first
    offending t.
    """
    node, f = compile_slip(expr)
    check_grid(expr, node, t_end, dt)
    return f
