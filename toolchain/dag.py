"""Expressions as a shared DAG with exact constants, and Lie derivatives by forward differentiation.

Iterated Lie derivatives swell as trees (a 9-state chain reaches millions of operations in SymPy) but
stay small as DAGs: each node is stored once (hash-consed) and differentiated once per vector field.
Nodes are small integers; children always have smaller ids, so id order is a topological order.
"""
from __future__ import annotations

import math
import sys
from types import SimpleNamespace
from typing import Callable, Iterable, Mapping, Sequence

import mpmath
import numpy as np
import sympy as sp

UNARY = ("sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh", "tanh", "exp", "log", "abs", "sign")
_SYMPY_FUNCTION = {"sin": sp.sin, "cos": sp.cos, "tan": sp.tan, "asin": sp.asin, "acos": sp.acos,
                   "atan": sp.atan, "sinh": sp.sinh, "cosh": sp.cosh, "tanh": sp.tanh, "exp": sp.exp,
                   "log": sp.log, "abs": sp.Abs, "sign": sp.sign, "atan2": sp.atan2}
_FROM_SYMPY = {v: k for k, v in _SYMPY_FUNCTION.items()}
RESOLUTION = 1e-8            # a double value above RESOLUTION * its rounding magnitude is resolved (not rounding)
PRECISE_RESOLUTION = mpmath.mpf("1e-45")   # the same for a 60-digit value
ARC_CONTINUITY = math.pi / math.sqrt(2)   # |asin(u + d) - asin(u)| <= ARC_CONTINUITY sqrt|d| on [-1, 1]
PRECISE_MAX_BITS = 4_000     # 60-digit evaluation stops (OverflowError) at values beyond 2**4000, about 1e1204
DOUBLE_MIN, DOUBLE_MAX = sys.float_info.min, sys.float_info.max     # the normal doubles: 2.2e-308 ... 1.8e308
DOUBLE_RANGE = "outside the range of a double (about 2.2e-308 to 1.8e308)"


class GraphTooLarge(Exception):
    """The DAG grew past its node budget."""


CHECK_EVERY = 1024           # nodes built or evaluated between two calls of the graph's checkpoint


class Graph:
    """A hash-consed expression DAG. Node kinds: sym, const, add, mul, pow, atan2, and UNARY functions.

    `checkpoint` is called every CHECK_EVERY nodes built or evaluated: a cooperative time limit raises there.
    """

    def __init__(self, max_nodes: int = 2_000_000, checkpoint: Callable[[], None] = lambda: None):
        self.kind: list[str] = []
        self.args: list[tuple] = []
        self._index: dict[tuple, int] = {}
        self._derivatives: dict[tuple[int, int], int] = {}
        self._fields: dict[tuple[int, ...], int] = {}
        self._symbol_index: dict[sp.Symbol, int] = {}
        self.max_nodes = max_nodes
        self.checkpoint = checkpoint
        self.zero = self.const(sp.Integer(0))
        self.one = self.const(sp.Integer(1))

    # -- construction ------------------------------------------------------------------
    def _node(self, kind: str, args: tuple) -> int:
        key = (kind, args)
        found = self._index.get(key)
        if found is not None:
            return found
        if len(self.kind) >= self.max_nodes:
            raise GraphTooLarge(f"more than {self.max_nodes} expression nodes")
        if len(self.kind) % CHECK_EVERY == 0:
            self.checkpoint()
        self.kind.append(kind)
        self.args.append(args)
        self._index[key] = len(self.kind) - 1
        return len(self.kind) - 1

    def symbol(self, s: sp.Symbol) -> int:
        node = self._node("sym", (s,))
        self._symbol_index[s] = node
        return node

    def const(self, value: sp.Expr) -> int:
        return self._node("const", (value,))

    def value_of(self, node: int) -> sp.Expr | None:
        return self.args[node][0] if self.kind[node] == "const" else None

    def add(self, a: int, b: int) -> int:
        if a == self.zero:
            return b
        if b == self.zero:
            return a
        va, vb = self.value_of(a), self.value_of(b)
        if va is not None and vb is not None:
            return self.const(va + vb)
        return self._node("add", (min(a, b), max(a, b)))

    def mul(self, a: int, b: int) -> int:
        if a == self.zero or b == self.zero:
            return self.zero
        if a == self.one:
            return b
        if b == self.one:
            return a
        va, vb = self.value_of(a), self.value_of(b)
        if va is not None and vb is not None:
            return self.const(va * vb)
        return self._node("mul", (min(a, b), max(a, b)))

    def neg(self, a: int) -> int:
        return self.mul(self.const(sp.Integer(-1)), a)

    def sub(self, a: int, b: int) -> int:
        return self.add(a, self.neg(b))

    def pow(self, base: int, exponent: int) -> int:
        ve = self.value_of(exponent)
        if ve == 0:
            return self.one
        if ve == 1:
            return base
        vb = self.value_of(base)
        if vb is not None and ve is not None and (ve.is_integer or vb.is_positive):
            return self.const(vb ** ve)
        return self._node("pow", (base, exponent))

    def div(self, a: int, b: int) -> int:
        return self.mul(a, self.pow(b, self.const(sp.Integer(-1))))

    def func(self, name: str, *args: int) -> int:
        values = [self.value_of(a) for a in args]
        if all(v is not None for v in values):
            folded = _SYMPY_FUNCTION[name](*values)
            if folded.is_Rational:
                return self.const(folded)
        return self._node(name, tuple(args))

    def from_sympy(self, expr: sp.Expr, cache: dict | None = None) -> int:
        """Insert a SymPy expression (from the plant reader) into the graph."""
        cache = {} if cache is None else cache
        if expr in cache:
            return cache[expr]
        if expr.is_Symbol:
            node = self.symbol(expr)
        elif expr.is_Number or expr is sp.pi or expr.is_NumberSymbol:
            node = self.const(expr)
        elif expr.is_Add:
            node = self.zero
            for arg in expr.args:
                node = self.add(node, self.from_sympy(arg, cache))
        elif expr.is_Mul:
            node = self.one
            for arg in expr.args:
                node = self.mul(node, self.from_sympy(arg, cache))
        elif expr.is_Pow:
            node = self.pow(self.from_sympy(expr.base, cache), self.from_sympy(expr.exp, cache))
        elif type(expr) in _FROM_SYMPY:
            node = self.func(_FROM_SYMPY[type(expr)], *(self.from_sympy(a, cache) for a in expr.args))
        else:
            raise ValueError(f"unsupported expression {expr}")
        cache[expr] = node
        return node

    # -- differentiation ------------------------------------------------------------------
    def field(self, symbols: Sequence[sp.Symbol], components: Sequence[int]) -> int:
        """Register a vector field (components along `symbols`); returns its handle."""
        key = tuple(components)
        if key not in self._fields:
            self._fields[key] = len(self._fields)
            self._field_map = getattr(self, "_field_map", {})
            self._field_map[self._fields[key]] = {s: c for s, c in zip(symbols, components)}
        return self._fields[key]

    def lie(self, node: int, field: int) -> int:
        """The directional derivative of `node` along a registered vector field (its Lie derivative)."""
        memo = self._derivatives
        components = self._field_map[field]
        stack = [node]
        while stack:
            top = stack[-1]
            if (top, field) in memo:
                stack.pop()
                continue
            kind, args = self.kind[top], self.args[top]
            children = [a for a in args if isinstance(a, int)] if kind not in ("sym", "const") else []
            pending = [c for c in children if (c, field) not in memo]
            if pending:
                stack.extend(pending)
                continue
            stack.pop()
            memo[(top, field)] = self._derivative(top, kind, args, components, field)
        return memo[(node, field)]

    def jacobian(self, roots: Sequence[int], symbols: Sequence[sp.Symbol]) -> list[list[int]]:
        """d root_i / d symbol_j as nodes (Lie derivatives along the coordinate directions)."""
        n = len(symbols)
        directions = [self.field(symbols, [self.one if i == j else self.zero for i in range(n)]) for j in range(n)]
        return [[self.lie(root, e) for e in directions] for root in roots]

    def _derivative(self, node: int, kind: str, args: tuple, components: Mapping, field: int) -> int:
        """One node's derivative from its children's. sign has derivative 0 and abs the derivative sign: their
        values everywhere but at the kink (argument 0), where none exists; no DiracDelta is ever written."""
        d = lambda a: self._derivatives[(a, field)]  # noqa: E731  (children are done first)
        if kind == "sym":
            return components.get(args[0], self.zero)
        if kind == "const":
            return self.zero
        if kind == "add":
            return self.add(d(args[0]), d(args[1]))
        if kind == "mul":
            a, b = args
            return self.add(self.mul(d(a), b), self.mul(a, d(b)))
        if kind == "pow":
            base, exponent = args
            if self.value_of(exponent) is not None:
                lower = self.pow(base, self.const(self.value_of(exponent) - 1))
                return self.mul(self.mul(exponent, lower), d(base))
            # d(a^b) = a^b (b' log a + b a'/a)
            return self.mul(node, self.add(self.mul(d(exponent), self.func("log", base)),
                                           self.mul(exponent, self.div(d(base), base))))
        if kind == "atan2":
            a, b = args
            return self.div(self.sub(self.mul(b, d(a)), self.mul(a, d(b))),
                            self.add(self.mul(a, a), self.mul(b, b)))
        (a,) = args
        da = d(a)
        if da == self.zero or kind == "sign":
            return self.zero
        half = self.const(sp.Rational(1, 2))
        if kind == "sin":
            outer = self.func("cos", a)
        elif kind == "cos":
            outer = self.neg(self.func("sin", a))
        elif kind == "tan":
            outer = self.add(self.one, self.mul(node, node))
        elif kind in ("asin", "acos"):
            outer = self.pow(self.sub(self.one, self.mul(a, a)), self.neg(half))
            outer = outer if kind == "asin" else self.neg(outer)
        elif kind == "atan":
            outer = self.div(self.one, self.add(self.one, self.mul(a, a)))
        elif kind == "sinh":
            outer = self.func("cosh", a)
        elif kind == "cosh":
            outer = self.func("sinh", a)
        elif kind == "tanh":
            outer = self.sub(self.one, self.mul(node, node))
        elif kind == "exp":
            outer = node
        elif kind == "log":
            outer = self.div(self.one, a)
        elif kind == "abs":
            outer = self.func("sign", a)
        else:
            raise ValueError(kind)
        return self.mul(outer, da)

    # -- inspection ------------------------------------------------------------------
    def reachable(self, roots: Iterable[int]) -> list[int]:
        """The nodes below `roots`, in topological (id) order."""
        seen: set[int] = set()
        stack = list(roots)
        while stack:
            n = stack.pop()
            if n in seen:
                continue
            seen.add(n)
            if self.kind[n] not in ("sym", "const"):
                stack.extend(self.args[n])
        return sorted(seen)

    def tree_size(self, root: int) -> int:
        """Operations the expression would have written out as a tree (may be astronomically large)."""
        size: dict[int, int] = {}
        for n in self.reachable([root]):
            size[n] = 1 if self.kind[n] in ("sym", "const") else 1 + sum(size[a] for a in self.args[n])
        return size[root]

    def kinks(self, roots: Sequence[int], point: Mapping[sp.Symbol, float]) -> list[int]:
        """The sign and abs nodes below `roots` whose argument is 0 at `point` (not resolved from 0 in double):
        there the derivatives of `jacobian` are the values beside the kink, not derivatives."""
        nodes = [n for n in self.reachable(roots) if self.kind[n] in ("sign", "abs")]
        values, magnitudes = self.evaluate_at([self.args[n][0] for n in nodes], point)
        return [n for n, v, m in zip(nodes, values, magnitudes) if math.isfinite(v) and abs(v) <= RESOLUTION * m]

    def to_sympy(self, root: int) -> sp.Expr:
        out: dict[int, sp.Expr] = {}
        for n in self.reachable([root]):
            kind, args = self.kind[n], self.args[n]
            if kind in ("sym", "const"):
                out[n] = args[0]
            elif kind == "add":
                out[n] = out[args[0]] + out[args[1]]
            elif kind == "mul":
                out[n] = out[args[0]] * out[args[1]]
            elif kind == "pow":
                out[n] = out[args[0]] ** out[args[1]]
            else:
                out[n] = _SYMPY_FUNCTION[kind](*(out[a] for a in args))
        return out[root]

    # -- numbers ------------------------------------------------------------------
    def evaluate(self, roots: Sequence[int], values: Mapping[sp.Symbol, np.ndarray]) -> tuple[list, list]:
        """Values of `roots` at sample points (arrays), and magnitudes bounding their rounding error.

        A value is known to within a small multiple of eps * magnitude (first-order running error: sums add
        magnitudes, products multiply them, a function f(u) adds |f'(u)| mag(u) to |f(u)|). A value that is
        not finite anywhere below a node (0**-1, exp(800), atan2(0, 0)) is NaN, so it cannot hide behind a
        finite result such as atan(1/0) = pi/2.
        """
        with np.errstate(all="ignore"):
            val, mag = self._evaluate(roots, values, _DOUBLE)
        return [val[r] for r in roots], [mag[r] for r in roots]

    def evaluate_at(self, roots: Sequence[int], point: Mapping[sp.Symbol, float]) -> tuple[list[float], list[float]]:
        """`evaluate` at one point: the values and rounding magnitudes of `roots` as floats."""
        values, magnitudes = self.evaluate(roots, {s: np.array([v]) for s, v in point.items()})
        return [float(np.ravel(v)[0]) for v in values], [float(np.ravel(m)[0]) for m in magnitudes]

    def evaluate_precise(self, root: int, values: Mapping[sp.Symbol, float],
                         digits: int = 60) -> tuple[mpmath.mpf, mpmath.mpf]:
        """The value at one point in `digits`-digit arithmetic, and its rounding magnitude (as `evaluate`, in
        mpmath: no underflow), for deciding near-zero results.

        Raises ZeroDivisionError or ValueError where the expression is undefined or not real anywhere below
        the root (1/0, atan2(0, 0), sqrt(-1)) and OverflowError where a value passes 2**PRECISE_MAX_BITS (an
        exp(exp(...)) tower), so the work stays small.
        """
        precise = SimpleNamespace(number=mpmath.mpf, constant=lambda c: mpmath.mpmathify(sp.N(c, digits + 10)),
                                  function=precise_function, finish=lambda v: v)
        with mpmath.workdps(digits):
            val, mag = self._evaluate([root], values, precise)
            return val[root], mag[root]

    def _evaluate(self, roots: Sequence[int], values: Mapping, arithmetic: SimpleNamespace) -> tuple[dict, dict]:
        """Values and rounding magnitudes of the nodes below `roots`, in the arithmetic given (numpy doubles or
        mpmath numbers: its `number`, `constant`, `function` (value and magnitude of a function node) and
        `finish` (applied to every value)). The same rules for both, so both carry the same guarantees."""
        val: dict = {}
        mag: dict = {}
        for i, n in enumerate(self.reachable(roots), start=1):
            if i % CHECK_EVERY == 0:
                self.checkpoint()
            kind, args = self.kind[n], self.args[n]
            if kind in ("sym", "const"):
                val[n] = arithmetic.number(values[args[0]]) if kind == "sym" else arithmetic.constant(args[0])
                mag[n] = abs(val[n])
            elif kind == "add":
                val[n] = val[args[0]] + val[args[1]]
                mag[n] = mag[args[0]] + mag[args[1]]
            elif kind == "mul":
                val[n] = val[args[0]] * val[args[1]]
                mag[n] = mag[args[0]] * mag[args[1]]
            else:
                val[n], mag[n] = arithmetic.function(kind, [val[a] for a in args], self._slope_magnitudes(args, mag))
            val[n] = arithmetic.finish(val[n])
        return val, mag

    def _slope_magnitudes(self, args: tuple, mag: Mapping) -> list:
        """The magnitudes a function carries through its slope: 0 for a state or parameter, whose value is
        the point itself and has no rounding (asin(x1) at x1 = -1 is -pi/2, though its slope is infinite)."""
        return [0 * mag[a] if self.kind[a] == "sym" else mag[a] for a in args]

    def numeric_function(self, roots: Sequence[int], symbols: Sequence[sp.Symbol],
                         fixed: Mapping[sp.Symbol, float]) -> Callable[[np.ndarray], np.ndarray]:
        """points (m, len(symbols)) -> values (m, len(roots)), other symbols fixed at `fixed`."""
        def evaluate(points: np.ndarray) -> np.ndarray:
            points = np.atleast_2d(np.asarray(points, dtype=float))
            values = {s: points[:, i] for i, s in enumerate(symbols)}
            values.update({s: np.full(points.shape[0], v) for s, v in fixed.items()})
            results, _ = self.evaluate(roots, values)
            return np.stack([np.broadcast_to(r, (points.shape[0],)) for r in results], axis=1)
        return evaluate


def _double_function(kind: str, inputs: list[np.ndarray], mags: list) -> tuple[np.ndarray, np.ndarray]:
    """(value, rounding magnitude) of one function node in double; NaN where an input is not finite."""
    defined = np.isfinite(inputs[0]) & np.isfinite(inputs[-1])    # 1**nan is 1 in numpy
    value = np.where(defined, _numpy_function(kind, inputs), np.nan)
    return value, np.abs(value) + propagated(kind, inputs, value, mags, _NUMPY, RESOLUTION)


def _numpy_function(kind: str, args: list[np.ndarray]) -> np.ndarray:
    if kind == "pow":
        base, exponent = args
        return np.power(base, exponent) if np.all(base > 0) or np.all(exponent == np.round(exponent)) \
            else np.where(base > 0, np.power(np.abs(base), exponent), np.nan)
    if kind == "atan2":
        return np.where((args[0] == 0) & (args[1] == 0), np.nan, np.arctan2(args[0], args[1]))
    table = {"sin": np.sin, "cos": np.cos, "tan": np.tan, "asin": np.arcsin, "acos": np.arccos,
             "atan": np.arctan, "sinh": np.sinh, "cosh": np.cosh, "tanh": np.tanh, "exp": np.exp,
             "log": np.log, "abs": np.abs, "sign": np.sign}
    return table[kind](args[0])


def propagated(kind: str, args: list, value, mags: list, m, resolution: float):
    """The rounding of a function's arguments carried to its value: sum of |d value / d arg| * mag(arg).

    The same rules for numpy arrays (m = _NUMPY) and mpmath numbers (m = mp_namespace(context)). An argument known
    exactly (magnitude 0) contributes nothing, even where the derivative is infinite (m.times); sign() of
    an argument that rounding cannot tell from 0 is unknown (infinite magnitude).
    """
    u = args[0]
    if kind == "pow":
        base, exponent = args
        # d/d exponent is value * log|base|; at base 0 the value is 0 and so is the term (log 1 stands in).
        # Near base 0 a power 0 < c < 1 moves by at most d**c for a change d (up to resolution * mag).
        linear = m.times(mags[0], lambda: abs(exponent) * abs(base) ** (exponent - 1))
        return (m.minimum(linear, m.continuity_of_power(exponent, resolution * mags[0]) / resolution)
                + m.times(mags[1], lambda: abs(value) * abs(m.log(abs(base) + (base == 0)))))
    if kind in ("asin", "acos"):
        # the slope is infinite at +-1, but asin and acos move by at most (pi/sqrt 2) sqrt(d) for a change d
        linear = m.times(mags[0], lambda: 1 / m.sqrt(1 - u * u))
        return m.minimum(linear, ARC_CONTINUITY * m.sqrt(resolution * mags[0]) / resolution)
    if kind == "atan2":
        a, b = args
        return (m.times(mags[0], lambda: abs(b)) + m.times(mags[1], lambda: abs(a))) / (a * a + b * b)
    if kind == "sign":
        return m.times(mags[0], lambda: m.where(abs(u) > resolution * mags[0], 0 * u, m.inf))
    slope = {"sin": lambda: abs(m.cos(u)), "cos": lambda: abs(m.sin(u)), "tan": lambda: 1 + value * value,
             "atan": lambda: 1 / (1 + u * u), "sinh": lambda: m.cosh(u), "cosh": lambda: abs(m.sinh(u)),
             "tanh": lambda: 1 - value * value, "exp": lambda: abs(value), "log": lambda: 1 / abs(u),
             "abs": lambda: 1 + 0 * u}[kind]
    return m.times(mags[0], slope)


def _array_times(magnitude: np.ndarray, factor: Callable[[], np.ndarray]) -> np.ndarray:
    return np.where(magnitude == 0, 0.0, magnitude * factor())


def _precise_times(magnitude, factor: Callable):
    if magnitude == 0:
        return 0 * magnitude
    try:
        return magnitude * factor()
    except ZeroDivisionError:               # an infinite slope: sqrt at 0, asin at 1
        return magnitude * mpmath.inf


def mp_namespace(context) -> SimpleNamespace:
    """What `propagated` needs of an mpmath context (mpmath.mp, or a private mpmath.MPContext())."""
    return SimpleNamespace(cos=context.cos, sin=context.sin, sqrt=context.sqrt, cosh=context.cosh,
                           sinh=context.sinh, log=context.log, inf=context.inf,
                           where=lambda c, a, b: a if c else b, times=_precise_times, minimum=min,
                           continuity_of_power=lambda c, d: d ** c if 0 < c < 1 else context.inf)


_NUMPY = SimpleNamespace(cos=np.cos, sin=np.sin, sqrt=np.sqrt, cosh=np.cosh, sinh=np.sinh, log=np.log,
                         inf=np.inf, where=np.where, times=_array_times, minimum=np.minimum,
                         continuity_of_power=lambda c, d: np.where((c > 0) & (c < 1), d ** np.clip(c, 0, 1), np.inf))
_MPMATH = mp_namespace(mpmath.mp)
_DOUBLE = SimpleNamespace(number=lambda v: np.asarray(v, dtype=float), constant=lambda c: np.asarray(float(c)),
                          function=_double_function, finish=lambda v: np.where(np.isfinite(v), v, np.nan))


def precise_function(kind: str, args: list, mags: list) -> tuple[mpmath.mpf, mpmath.mpf]:
    """(value, rounding magnitude) of one function node in mpmath, at the working precision. Raises
    ValueError or ZeroDivisionError where it is not a finite real number, OverflowError past the bound."""
    value = _mpmath_function(kind, args)
    if isinstance(value, mpmath.mpc) or not mpmath.isfinite(value):
        raise ValueError(f"{kind}: not a finite real value")
    if value != 0 and mpmath.mag(value) > PRECISE_MAX_BITS:
        raise OverflowError(f"a value beyond 2**{PRECISE_MAX_BITS}")
    return value, abs(value) + propagated(kind, args, value, mags, _MPMATH, PRECISE_RESOLUTION)


def _mpmath_function(kind: str, args: list):
    """One node in mpmath; refuses (OverflowError) the growth functions whose result would pass the bound."""
    if kind in ("exp", "sinh", "cosh") and abs(args[0]) > PRECISE_MAX_BITS * math.log(2):
        raise OverflowError(f"{kind} of {mpmath.nstr(args[0], 5)}")
    if kind == "pow":
        base, exponent = args
        if base == 0 and exponent < 0:
            raise ZeroDivisionError("0 to a negative power")
        if base != 0 and abs(exponent) * abs(mpmath.log(abs(base), 2)) > PRECISE_MAX_BITS:
            raise OverflowError("a power beyond the bound")
        return mpmath.power(base, exponent)
    if kind == "atan2":
        if args[0] == 0 and args[1] == 0:
            raise ValueError("atan2(0, 0)")
        return mpmath.atan2(args[0], args[1])
    if kind == "abs":
        return abs(args[0])
    if kind == "sign":
        return mpmath.sign(args[0])
    return getattr(mpmath, kind)(args[0])


def shared_form(graph: Graph, roots: Sequence[int], prefix: str = "_t") -> tuple[list[tuple[str, str]], list[str]]:
    """Print `roots` in SymPy syntax, each node used more than once named once: (temporaries, root texts).

    Temporaries are numbered in topological order, so the text is deterministic and linear in DAG size.
    """
    order = graph.reachable(roots)
    uses: dict[int, int] = {}
    for n in order:
        if graph.kind[n] not in ("sym", "const"):
            for a in graph.args[n]:
                uses[a] = uses.get(a, 0) + 1
    named: dict[int, str] = {}
    temporaries: list[tuple[str, str]] = []
    text: dict[int, tuple[str, int]] = {}
    for n in order:
        text[n] = _node_text(graph, n, text)
        if uses.get(n, 0) > 1 and graph.kind[n] not in ("sym", "const"):
            name = f"{prefix}{len(temporaries) + 1}"
            temporaries.append((name, text[n][0]))
            named[n] = name
            text[n] = (name, 4)
    return temporaries, [text[r][0] for r in roots]


def _node_text(graph: Graph, n: int, text: Mapping[int, tuple[str, int]]) -> tuple[str, int]:
    """(text, precedence): 1 sum, 2 product, 3 power, 4 atom."""
    kind, args = graph.kind[n], graph.args[n]

    def wrap(a: int, precedence: int) -> str:
        s, p = text[a]
        return s if p >= precedence else f"({s})"

    if kind == "sym":
        return str(args[0]), 4
    if kind == "const":
        value = args[0]
        s = str(value)
        return s, (4 if value.is_Integer and value >= 0 or value.is_NumberSymbol else 1)
    if kind == "add":
        left, right = text[args[0]][0], text[args[1]][0]
        return (f"{left} - {right[1:]}" if right.startswith("-") and text[args[1]][1] >= 2
                else f"{left} + {right}"), 1
    if kind == "mul":
        a, b = args
        if graph.value_of(a) == -1:
            return f"-{wrap(b, 2)}", 2
        return f"{wrap(a, 2)}*{wrap(b, 3)}", 2
    if kind == "pow":
        return f"{wrap(args[0], 4)}**{wrap(args[1], 4)}", 3
    name = {"abs": "Abs"}.get(kind, kind)
    return f"{name}({', '.join(text[a][0] for a in args)})", 4
