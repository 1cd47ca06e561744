"""The steps of stage 2 that the single-input analysis (toolchain.analysis) and the MIMO analysis
(toolchain.mimo.analysis) share: the limits and the time limit, the exact zero test, the values at the
operating point, the internal coordinates, the symbolic normal form within a budget, the zero dynamics,
and how both print an expression and the normal form's keys of the contract's JSON.

Expressions are DAG nodes of a toolchain.dag.Graph with exact constants; they are turned into SymPy only
where a person reads them and they are small enough to read.
"""
from __future__ import annotations

import math
import signal
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator, Mapping, Sequence

import mpmath
import numpy as np
import sympy as sp

from .dag import DOUBLE_MAX, DOUBLE_MIN, PRECISE_RESOLUTION, RESOLUTION, Graph, GraphTooLarge, shared_form
from .spec import PlantSpec

READABLE_TREE_SIZE = 4_000     # larger expressions are printed with shared subexpressions
SYMBOLIC_ZERO_TREE_SIZE = 2_000
SIMPLIFY_OPS = 60
SAMPLE_POINTS = 6


@dataclass(frozen=True)
class ZeroDynamics:
    """The internal dynamics with the output held at the operating point's value y0 = h(x0): z = (y0, 0, ..., 0).
    The equations, the eigenvalues and the classification all refer to that one output value."""
    equations: tuple[sp.Expr, ...] | None          # eta_dot on z = (y0, 0, ..., 0), in eta1 ... eta(n-r); None if unknown
    eigenvalues: tuple[complex, ...]               # of the linearized zero dynamics at the operating point
    classification: str                            # minimum_phase | non_minimum_phase | inconclusive | none
    output_value: sp.Expr = sp.Integer(0)          # y0 = h(x0), exact, in the parameters (0: z = 0); MIMO: a tuple
    output_value_nominal: float = 0.0              # y0 with the parameters at their nominal values; MIMO: a tuple


@dataclass(frozen=True)
class AnalysisLimits:
    max_nodes: int = 2_000_000
    max_seconds: float = 120.0
    max_symbolic_nodes: int = 1_000_000    # expression nodes the symbolic zero dynamics may write


class _TimeUp(BaseException):
    """The analysis ran out of time (a BaseException, so that `except Exception` in a library cannot keep it)."""


class _OverBudget(Exception):
    """The symbolic zero dynamics wrote more expression nodes than their budget."""


RETRY_SECONDS = 0.25       # after the time is up, the alarm repeats until the analysis has stopped
_clock = time.monotonic


class Deadline:
    """The analysis's time limit: check() raises _TimeUp once it has passed. The analysis and its graph call
    check() at their loop points, so the limit holds in every thread; stop() ends it."""

    def __init__(self, seconds: float):
        self.active = seconds > 0
        self.end = _clock() + seconds

    def check(self) -> None:
        if self.active and _clock() > self.end:
            raise _TimeUp()

    def stop(self) -> None:
        self.active = False


@contextmanager
def _time_limit(seconds: float) -> Iterator[Deadline]:
    """A Deadline after `seconds` (0: none). In the main thread also SIGALRM, which stops a long call into
    SymPy between two of the deadline's checks; it repeats every RETRY_SECONDS until it gets through (a
    library's bare `except:` may swallow one: mpmath has some). Elsewhere only the checks apply."""
    deadline = Deadline(seconds)
    if not deadline.active or threading.current_thread() is not threading.main_thread():
        try:
            yield deadline
        finally:
            deadline.stop()
        return

    def expire(signum, frame):
        if deadline.active:
            raise _TimeUp()

    previous = signal.signal(signal.SIGALRM, expire)
    try:
        signal.setitimer(signal.ITIMER_REAL, seconds, RETRY_SECONDS)
        yield deadline
    finally:
        deadline.stop()            # first: from here on an alarm does nothing
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def within_limits(plant: PlantSpec, limits: AnalysisLimits, body: Callable):
    """body(plant, graph, limits, deadline) on a fresh graph within `limits`; a PlantError when they run out."""
    try:
        with _time_limit(limits.max_seconds) as deadline:
            graph = Graph(max_nodes=limits.max_nodes, checkpoint=deadline.check)
            return body(plant, graph, limits, deadline)
    except GraphTooLarge as exc:
        raise plant.error("f", f"the analysis stopped: {exc} (raise the bound with --max-nodes)") from None
    except _TimeUp:
        raise plant.error("f", f"the analysis took longer than {limits.max_seconds:g} s and was stopped "
                               f"(raise the bound with --max-seconds)") from None


NOT_AN_EQUILIBRIUM = ("the operating point is not an equilibrium (no constant u makes f + g u vanish there): "
                      "the zero-dynamics eigenvalues are those of the linearization at that point only")


def input_row(graph: Graph, h: int, f_field: int, g_fields: Sequence[int], samples: Sequence[dict], n: int,
              deadline: Deadline) -> tuple[list[int], int | None, list[int] | None, list[tuple[int, int]]]:
    """(L_f^k h for k = 0 ... r-1, r, the row L_gj L_f^(r-1) h, the (k, j) of entries that look zero but are not
    proven zero): r is the first k + 1 <= n at which some L_gj L_f^k h is not identically zero (entries shown
    zero are the graph's zero, unproven ones count as nonzero); r and the row are None where none is, with
    the n derivatives L_f^k h, k < n."""
    derivatives = [h]
    unproven: list[tuple[int, int]] = []
    for k in range(n):
        deadline.check()
        row = []
        for j, g_field in enumerate(g_fields):
            candidate = graph.lie(derivatives[-1], g_field)
            verdict = identically_zero(graph, candidate, samples)
            if verdict == "unproven":
                unproven.append((k, j))
            row.append(graph.zero if verdict == "zero" else candidate)
        if any(entry != graph.zero for entry in row):
            return derivatives, k + 1, row, unproven
        derivatives.append(graph.lie(derivatives[-1], f_field))
    return derivatives[:n], None, None, unproven


def not_found_warning(not_found: Sequence[tuple[str, str]]) -> str:
    """The warning for symbolic normal-form fields left out because a budget ran out."""
    fields = " and ".join("the zero-dynamics equations" if key == "zero_dynamics.equations" else
                          "det d(z, eta)/dx" for key, _ in not_found)
    return (f"{fields} {'were' if len(not_found) > 1 else 'was'} not found within {not_found[0][1]}; the "
            f"eigenvalues and the classification do not depend on {'them' if len(not_found) > 1 else 'it'}")


def exact_output_value(plant: PlantSpec, h: sp.Expr) -> sp.Expr:
    """y0 = h(x0), exact (the operating point's numbers as written: 0.1 is 1/10), symbolic in the parameters."""
    return h.xreplace({x: sp.Rational(repr(v)) for x, v in plant.operating_point.items()})


def kink_warning(graph: Graph, kinks: Sequence[int]) -> str:
    names = sorted({str(graph.to_sympy(node)) if graph.tree_size(node) <= 200 else f"a {graph.kind[node]}(...)"
                    for node in kinks})
    return (f"{', '.join(names)} {'is' if len(names) == 1 else 'are'} at the kink (argument 0) at the operating point, "
            f"where no derivative exists: the linearization takes d sign(s)/ds = 0 and d abs(s)/ds = sign(s), their "
            f"values beside the kink, so the zero-dynamics eigenvalues are those of the smooth part")


# ------------------------------------------------------------------ bounded symbolic work

def swells(expr: sp.Expr) -> bool:
    """Whether expand/simplify could blow up: large, or with high powers of anything but a name, like
    (x1 + x2)**64, atan2(1, x1)**64 or pi**64 (simplify ran over two minutes on pi**64/2**64 - pi*log(2)/m)."""
    if sp.count_ops(expr) > 400:
        return True
    return any(p.exp.is_Integer and (abs(p.exp) > 64 or abs(p.exp) > 8 and not p.base.is_Symbol)
               for p in expr.atoms(sp.Pow))


def expand_if_cheap(expr: sp.Expr) -> sp.Expr:
    return expr if swells(expr) else sp.expand(expr)


def tidy(expr: sp.Expr) -> sp.Expr:
    """SymPy's simplify where it is cheap, the expression as it is elsewhere. A number stays as it is:
    simplify spends seconds on -2*sinh(1) + pi**64/2**64 (found by make fuzz)."""
    return expr if expr.is_number or swells(expr) else sp.simplify(expr)


# ------------------------------------------------------------------ exact zero test

def sample_points(plant: PlantSpec, rng: np.random.Generator) -> list[dict]:
    """Random points near the operating point; parameters perturbed too (zero means zero for all of them)."""
    points = []
    for _ in range(SAMPLE_POINTS):
        point = {x: v + rng.uniform(-1.0, 1.0) for x, v in plant.operating_point.items()}
        point.update({p: v * rng.uniform(0.5, 1.5) + rng.uniform(-0.1, 0.1) for p, v in plant.parameters.items()})
        points.append(point)
    return points


def identically_zero(graph: Graph, node: int, samples: Sequence[dict]) -> str:
    """'zero' when shown zero, 'nonzero' when shown nonzero, 'unproven' when it looks zero but is not shown.

    Structure first (the DAG folds exact zeros); then double values at the sample points (a value above
    RESOLUTION of its rounding magnitude shows nonzero); then 60-digit values at up to three points (the
    same with PRECISE_RESOLUTION); then SymPy simplification where it cannot swell, which must agree with
    the 60-digit values. Where SymPy is not asked (large or swelling expressions), "zero" rests on the
    60-digit values alone: numerical evidence, not a proof.
    """
    if node == graph.zero:
        return "zero"
    if graph.value_of(node) is not None:
        return "nonzero"
    values = {s: np.array([p[s] for p in samples]) for s in samples[0]}
    (value,), (magnitude,) = graph.evaluate([node], values)
    value, magnitude = np.broadcast_to(value, (len(samples),)), np.broadcast_to(magnitude, (len(samples),))
    finite = np.isfinite(value) & np.isfinite(magnitude)
    if np.any(finite & (np.abs(value) > RESOLUTION * magnitude)):
        return "nonzero"
    precise = _precisely_nonzero(graph, node, [samples[i] for i in np.argsort(~finite, kind="stable")[:3]])
    if precise:
        return "nonzero"
    if graph.tree_size(node) <= SYMBOLIC_ZERO_TREE_SIZE:
        expr = graph.to_sympy(node)
        if not swells(expr):      # simplify (trigsimp above all) is slow on all but small expressions
            small = sp.count_ops(expr) <= SIMPLIFY_OPS
            # simplify can chop tiny constants to 0 (acos(tanh(25)) = 2.8e-11): the numbers above must agree
            return "zero" if sp.expand(expr) == 0 or small and sp.simplify(expr) == 0 else "unproven"
    return "zero" if precise is False else "unproven"


def _precisely_nonzero(graph: Graph, node: int, points: Sequence[dict]) -> bool | None:
    """Whether a 60-digit value is above PRECISE_RESOLUTION of its rounding magnitude at one of `points`
    (False: below it at every point evaluated; None: none could be, e.g. poles, a value past 2**4000)."""
    evaluated = False
    for point in points:
        precise = _precise(graph, node, point)
        if precise is None or not mpmath.isfinite(precise[1]):
            continue                              # a pole, a domain edge or an infinite slope: no evidence
        value, magnitude = precise
        if abs(value) > PRECISE_RESOLUTION * magnitude:
            return True
        evaluated = True
    return False if evaluated else None


def _nominal_point(plant: PlantSpec) -> dict[sp.Symbol, float]:
    """The operating point with the parameters at their nominal values."""
    return {**plant.operating_point, **plant.parameters}


def value_at_operating_point(graph: Graph, node: int, plant: PlantSpec) -> float | None:
    """b(x0): the double value where it is resolved, else decided in 60 digits; 0.0 where it is zero, None
    where it is undefined, cannot be resolved, or is not a normal double."""
    point = _nominal_point(plant)
    (value,), (magnitude,) = graph.evaluate_at([node], point)
    if np.isfinite(value) and np.isfinite(magnitude) and abs(value) > RESOLUTION * magnitude:
        return value if abs(value) >= DOUBLE_MIN else None
    precise = _precise(graph, node, point)
    if precise is None and not np.isfinite(value) and graph.tree_size(node) <= SYMBOLIC_ZERO_TREE_SIZE:
        # e.g. x**(-1/2) * x**(1/2) at x = 0: a simplified form may be defined there
        try:
            precise = _precise(graph, graph.from_sympy(tidy(graph.to_sympy(node))), point)
        except ValueError:                                    # simplify wrote something the DAG lacks
            precise = None
    if precise is None or not mpmath.isfinite(precise[1]):
        return None
    value, magnitude = precise
    # 60 digits decide what double cannot resolve (log(1 + 1e-20) is 0 in double, 1e-20 here)
    if abs(value) <= PRECISE_RESOLUTION * magnitude:
        return 0.0
    return float(value) if DOUBLE_MIN <= abs(value) <= DOUBLE_MAX else None


def _precise(graph: Graph, node: int, point: dict) -> tuple[mpmath.mpf, mpmath.mpf] | None:
    """(60-digit value, its rounding magnitude) at `point`, or None where it is undefined or not real."""
    try:
        return graph.evaluate_precise(node, point)
    except (ZeroDivisionError, ValueError, OverflowError):
        return None


def at_operating_point(plant: PlantSpec, graph: Graph, nodes: dict[str, list[int]],
                        expressions: Mapping[str, Sequence[sp.Expr]] | None = None) -> dict[str, np.ndarray]:
    """f, g and h at the operating point with nominal parameters; an error where one is undefined. Each key
    of `nodes` is a plant-file key; its expressions are that field of the plant unless `expressions` has them."""
    point = _nominal_point(plant)
    values = {}
    for key, roots in nodes.items():
        texts = expressions[key] if expressions is not None else getattr(plant, key)
        doubles, _ = graph.evaluate_at(roots, point)
        numbers = []
        for i, (node, value) in enumerate(zip(roots, doubles)):
            if not np.isfinite(value):           # exp(800) / exp(799) is finite, but not in double
                precise = _precise(graph, node, point)
                if precise is not None and abs(precise[0]) <= DOUBLE_MAX:
                    value = float(precise[0])
            if not np.isfinite(value):
                where = ", ".join(f"{x} = {v:g}" for x, v in point.items())
                raise plant.error(f"{key}[{i}]", f"{texts[i]} is not defined, not real or not finite "
                                                 f"in double at the operating point ({where}); choose an "
                                                 f"operating_point (or parameters) where it is")
            numbers.append(value)
        values[key] = np.array(numbers)
    return values


def is_equilibrium(f0: np.ndarray, g0: np.ndarray) -> bool:
    """Whether some constant u makes f(x0) + g(x0) u vanish (g0: n x m; least squares, relative tolerance)."""
    with np.errstate(all="ignore"):
        u0 = np.linalg.lstsq(g0, -f0, rcond=None)[0]
        residual = np.linalg.norm(f0 + g0 @ u0)
        return bool(residual <= 1e-9 * max(1.0, float(np.linalg.norm(f0))))


# ------------------------------------------------------------------ internal coordinates

def internal_coordinates(plant, graph, output_derivatives, g_fields, samples):
    """Check the given eta, or find eta with L_g eta = 0 from constant null-space directions of g (of every
    input's column g_j, one field each in `g_fields`; output_derivatives: all of z)."""
    n, r = len(plant.states), len(output_derivatives)
    readable = all(graph.tree_size(node) <= READABLE_TREE_SIZE for node in output_derivatives)
    if plant.internal_coordinates is not None:
        eta = plant.internal_coordinates
        if len(eta) != n - r:
            raise plant.error("internal_coordinates", f"needs n - r = {n} - {r} = {n - r} expressions, "
                                                      f"got {len(eta)}")
        for j, e in enumerate(eta):
            for u, g_field in zip(plant.inputs, g_fields):
                lg = graph.lie(graph.from_sympy(e), g_field)
                if identically_zero(graph, lg, samples) != "zero":
                    name = "L_g" if len(g_fields) == 1 else f"L_g({u})"
                    raise plant.error(f"internal_coordinates[{j}]",
                                      f"{name} eta{j + 1} = {tidy(graph.to_sympy(lg))} is not identically zero: "
                                      f"eta{j + 1} = {e} is not an internal coordinate (its derivative contains {u})")
        if readable and len(_independent_rows(plant, graph, output_derivatives, eta)) < n - r:
            raise plant.error("internal_coordinates", "the Jacobian of (z, eta) is singular at the operating "
                                                      "point: (z, eta) is not a change of coordinates there")
        return tuple(eta), "given"
    if not readable:
        return None, "unknown"
    chosen = _independent_rows(plant, graph, output_derivatives, _null_space_directions(plant))
    return (tuple(chosen), "found") if len(chosen) == n - r else (None, "unknown")


def _independent_rows(plant, graph, output_derivatives, candidates: Sequence[sp.Expr]) -> list[sp.Expr]:
    """The first candidates (in order) that complete z to coordinates at the operating point: each is taken
    when its gradient there is independent of z's and of those taken before, up to n - r of them. For
    independence this greedy choice is the first combination that works, the one a search of all would find.
    None are taken where dz/dx is not finite or not of rank r there."""
    n, r = len(plant.states), len(output_derivatives)
    rows = _jacobian_at(plant, graph, output_derivatives)
    if rows is None or np.linalg.matrix_rank(rows) < r:
        return []
    chosen: list[sp.Expr] = []
    for candidate in candidates:
        if len(chosen) == n - r:
            break
        graph.checkpoint()
        gradient = _jacobian_at(plant, graph, [graph.from_sympy(candidate)])
        if gradient is not None and np.linalg.matrix_rank(np.vstack([rows, gradient])) == len(rows) + 1:
            rows = np.vstack([rows, gradient])
            chosen.append(candidate)
    return chosen


def _null_space_directions(plant: PlantSpec) -> list[sp.Expr]:
    """Linear functions c.x with c constant and c.g_j(x) = 0 for every input j and all x, with small integer
    coefficients."""
    g = sp.Matrix.hstack(*(sp.Matrix(column) for column in input_columns(plant)))
    if any(e.has(*plant.states) for e in g):
        vectors = [sp.Matrix([1 if i == j else 0 for i in range(len(plant.states))])
                   for j in range(g.rows) if all(e == 0 for e in g.row(j))]
    else:
        vectors = (g.T).nullspace()
    out = []
    for v in vectors:
        if all(c.is_Rational for c in v):       # clean integers: [1/2, 1/2] -> [1, 1], first one positive
            v = v * sp.ilcm(*[sp.fraction(c)[1] for c in v])
            nonzero = [int(c) for c in v if c != 0]
            v = v / (math.gcd(*nonzero) * (1 if nonzero[0] > 0 else -1))
        out.append(sp.expand(sum(sp.simplify(c) * x for c, x in zip(v, plant.states))))
    return out


def input_columns(plant: PlantSpec) -> tuple[tuple[sp.Expr, ...], ...]:
    """g_j(x), one column of n expressions per input."""
    return plant.g_columns if plant.is_mimo else (plant.g,)


def _jacobian_at(plant: PlantSpec, graph: Graph, nodes: Sequence[int]) -> np.ndarray | None:
    """d node_i / dx_j at the operating point (nominal parameters); None where one is not finite in double.
    The derivatives are the DAG's: sign and abs have their values beside a kink (see Graph.jacobian)."""
    entries = [d for row in graph.jacobian(nodes, plant.states) for d in row]
    values, _ = graph.evaluate_at(entries, _nominal_point(plant))
    matrix = np.array(values).reshape(len(nodes), len(plant.states))
    return matrix if np.all(np.isfinite(matrix)) else None


# ------------------------------------------------------------------ the symbolic normal form, within a budget

class _Budget:
    """Expression nodes the symbolic normal form may still write (counted as trees, stopping at the budget)."""

    def __init__(self, nodes: int, deadline: Deadline):
        self.left = nodes
        self.deadline = deadline

    def spend(self, expressions: Iterable[sp.Expr]) -> None:
        self.deadline.check()
        for expr in expressions:
            for _ in sp.preorder_traversal(expr):
                self.left -= 1
                if self.left < 0:
                    raise _OverBudget()


def symbolic_normal_form(plant, graph, output_derivatives, internal, f_field, held, limits, deadline):
    """(det d(z, eta)/dx, eta_dot on z = held (the values of z: (y0, 0, ..., 0) per output), what was not found
    within which budget). Both are optional: past the symbolic budget, the time limit or the graph's node
    bound they are left out and named."""
    budget = _Budget(limits.max_symbolic_nodes, deadline)
    jacobian_det = None
    try:
        jacobian_det = _jacobian_det(plant, graph, output_derivatives, internal, budget)
        return jacobian_det, _zero_dynamics_equations(plant, graph, output_derivatives, internal, f_field,
                                                      held, budget), ()
    except (_OverBudget, _TimeUp, GraphTooLarge) as stop:
        deadline.stop()            # what follows is quick; the alarm must not stop it
        within = {_OverBudget: f"the symbolic budget of {limits.max_symbolic_nodes} expression nodes "
                               f"(raise it with --max-symbolic-nodes)",
                  _TimeUp: f"the time limit of {limits.max_seconds:g} s (raise it with --max-seconds)",
                  GraphTooLarge: f"the graph's bound of {limits.max_nodes} nodes (raise it with --max-nodes)"}[type(stop)]
        missing = ("zero_dynamics.equations",) if jacobian_det is not None else ("jacobian_det", "zero_dynamics.equations")
        return jacobian_det, None, tuple((key, within) for key in missing)


def _jacobian_det(plant, graph, output_derivatives, internal, budget) -> sp.Expr | None:
    """det d(z, eta)/dx, factored where that cannot swell; None where z is too large to read."""
    if any(graph.tree_size(node) > READABLE_TREE_SIZE for node in output_derivatives):
        return None
    rows = [*output_derivatives, *(graph.from_sympy(e) for e in internal)]
    jacobian = sp.Matrix([[graph.to_sympy(d) for d in row] for row in graph.jacobian(rows, plant.states)])
    budget.spend(jacobian)
    jacobian_det = determinant(jacobian)
    budget.spend([jacobian_det])
    return jacobian_det if swells(jacobian_det) else sp.factor(sp.expand(jacobian_det))


COFACTOR_ROWS = 3          # determinants of at most this many rows are written out by cofactors


def determinant(matrix: sp.Matrix) -> sp.Expr:
    """det(matrix) without expanding anything (SymPy's det wrote out 8128 terms for a Jacobian with a 64th
    power). Rows of rational numbers (linear coordinates) are eliminated exactly: with C = [C_P C_Q] those rows,
    C_P invertible, and S = [S_P S_Q] the others, det = +-det(C_P) det(S_Q - S_P C_P^-1 C_Q). What is left
    goes by cofactors, or by SymPy's det past COFACTOR_ROWS rows."""
    n = matrix.rows
    numeric = [i for i in range(n) if all(e.is_Rational for e in matrix.row(i))]
    symbolic = [i for i in range(n) if i not in numeric]
    pivots = list(matrix.extract(numeric, list(range(n))).rref()[1])
    if len(pivots) < len(numeric):
        return sp.Integer(0)                          # the rational rows are dependent
    rest = [j for j in range(n) if j not in pivots]
    c_p, c_q = matrix.extract(numeric, pivots), matrix.extract(numeric, rest)
    s_p, s_q = matrix.extract(symbolic, pivots), matrix.extract(symbolic, rest)
    sign = _permutation_sign(numeric + symbolic) * _permutation_sign(pivots + rest)
    return sign * c_p.det() * _cofactor_determinant(s_q - s_p * (c_p.inv() * c_q))


def _cofactor_determinant(matrix: sp.Matrix) -> sp.Expr:
    if matrix.rows > COFACTOR_ROWS:
        return matrix.det()
    if matrix.rows == 0:
        return sp.Integer(1)
    return sp.Add(*((-1) ** j * matrix[0, j] * _cofactor_determinant(matrix.minor_submatrix(0, j))
                    for j in range(matrix.cols) if matrix[0, j] != 0))


def _permutation_sign(order: Sequence[int]) -> int:
    """+1 or -1: the parity of the permutation that lists 0 ... n-1 in `order`."""
    inversions = sum(1 for i in range(len(order)) for j in range(i + 1, len(order)) if order[i] > order[j])
    return -1 if inversions % 2 else 1


def _zero_dynamics_equations(plant, graph, output_derivatives, internal, f_field, held, budget):
    """eta_dot with z held at `held` (y at y0, its derivatives at 0), written in eta (None where it cannot be
    found)."""
    if any(graph.tree_size(node) > READABLE_TREE_SIZE for node in output_derivatives):
        return None
    z = [graph.to_sympy(node) for node in output_derivatives]
    eta_symbols = sp.symbols(f"eta1:{len(internal) + 1}", real=True)
    eta_dot = [expand_if_cheap(graph.to_sympy(graph.lie(graph.from_sympy(e), f_field))) for e in internal]
    budget.spend(eta_dot)
    equations = [*(zi - value for zi, value in zip(z, held)), *(e - s for e, s in zip(internal, eta_symbols))]
    solved = _eliminate(eta_dot, equations, list(plant.states), budget)
    return tuple(tidy(e) for e in solved) if solved is not None else None


def _eliminate(targets, equations, unknowns, budget: _Budget):
    """Rewrite `targets` free of `unknowns` using `equations` (= 0), solving linear ones one at a time.

    An equation is linear in x where its derivative in x is free of the unknowns (no expansion: (x1 + x2 + 1)**64
    is seen to be nonlinear from 64*(x1 + x2 + 1)**63 without writing out its 2145 terms). An equation in one
    unknown is solved first (no other order does better); otherwise every choice is tried in turn, and a set of
    equations and unknowns that failed once is not tried again. Everything written is charged to `budget`."""
    failed: set = set()
    solutions: dict = {}

    def linear_solution(eq, x, unknowns):
        """x = value from eq where eq is linear in x, else None (the verdict holds while eq is unchanged)."""
        if (eq, x) not in solutions:
            coefficient = sp.diff(eq, x)
            budget.spend([coefficient])
            linear = not coefficient.has(*unknowns) and expand_if_cheap(coefficient) != 0
            solutions[eq, x] = -eq.subs(x, 0) / coefficient if linear else None
        return solutions[eq, x]

    def substitute(targets, equations, values):
        targets = [expand_if_cheap(t.xreplace(values)) for t in targets]
        equations = [(i, expand_if_cheap(e.xreplace(values))) for i, e in equations]
        budget.spend([*targets, *(e for _, e in equations)])
        return targets, equations

    def in_one_unknown(equations, unknowns):
        """{equation id: (x, value)} for the first equation in each unknown x that is linear in x alone."""
        found: dict = {}
        for i, eq in equations:
            present = [x for x in unknowns if x in eq.free_symbols]
            if len(present) == 1 and present[0] not in {x for x, _ in found.values()}:
                value = linear_solution(eq, present[0], unknowns)
                if value is not None:
                    found[i] = (present[0], value)
        return found

    def solve(targets, equations, unknowns):
        while any(t.has(*unknowns) for t in targets):
            single = in_one_unknown(equations, unknowns)     # these values are free of unknowns: all at once
            if not single:
                break
            values = dict(single.values())
            targets, equations = substitute(targets, [(j, e) for j, e in equations if j not in single], values)
            unknowns = [u for u in unknowns if u not in values]
        else:
            return targets
        key = (frozenset(i for i, _ in equations), frozenset(unknowns))
        if not equations or key in failed:
            return None
        for i, eq in equations:
            for x in unknowns:
                value = linear_solution(eq, x, unknowns) if eq.has(x) else None
                if value is None:
                    continue
                found = solve(*substitute(targets, [(j, e) for j, e in equations if j != i], {x: value}),
                              [u for u in unknowns if u != x])
                if found is not None:
                    return found
        failed.add(key)
        return None

    return solve(list(targets), list(enumerate(equations)), list(unknowns))


# ------------------------------------------------------------------ zero dynamics

def zero_dynamics_eigenvalues(plant, graph, output_derivatives, f_nodes, g_columns, u_star):
    """(eigenvalues of the linearized zero dynamics, sign and abs nodes at their kink there): the eta-block of
    the closed loop f + sum_j g_j u*_j (u* = -a/b; MIMO: -b^-1 a), in coordinates (z, N^T x) with N the null
    space of dz/dx at the operating point. The eigenvalues are None where that linearization is not finite
    in double precision."""
    r = len(output_derivatives)
    closed_loop = list(f_nodes)
    for column, u in zip(g_columns, u_star):
        closed_loop = [graph.add(fi, graph.mul(gi, u)) for fi, gi in zip(closed_loop, column)]
    kinks = graph.kinks([*closed_loop, *output_derivatives], _nominal_point(plant))
    jac_f = _jacobian_at(plant, graph, closed_loop)
    jac_z = _jacobian_at(plant, graph, output_derivatives)
    if jac_f is None or jac_z is None:
        return None, kinks
    _, _, vt = np.linalg.svd(jac_z)
    null = vt[r:].T
    transform = np.vstack([jac_z, null.T])
    transformed = transform @ jac_f @ np.linalg.inv(transform)
    block = transformed[r:, r:]
    eigenvalues = np.linalg.eigvals(block)
    rounding = 1e-12 * max(1.0, float(np.linalg.norm(jac_f)))    # parts below this are rounding noise
    snapped = [complex(v.real if abs(v.real) > rounding else 0.0, v.imag if abs(v.imag) > rounding else 0.0)
               for v in eigenvalues]
    return tuple(sorted(snapped, key=lambda v: (v.real, v.imag))), kinks


def classify(eigenvalues: Sequence[complex]) -> str:
    if not eigenvalues:
        return "none"
    scale = max(1.0, max(abs(v) for v in eigenvalues))
    tolerance = 1e-9 * scale
    if any(v.real > tolerance for v in eigenvalues):
        return "non_minimum_phase"
    if any(abs(v.real) <= tolerance for v in eigenvalues):
        return "inconclusive"
    return "minimum_phase"


# ------------------------------------------------------------------ printed forms, shared by both analyses

def readable(expr: sp.Expr) -> sp.Expr:
    """The expanded form when it is no longer than the given one (and cheap to find)."""
    expanded = expand_if_cheap(expr)
    return expanded if sp.count_ops(expanded) <= sp.count_ops(expr) else expr


def expression_texts(graph: Graph, roots: list[int]) -> tuple[list[tuple[str, str]], list[str]]:
    """(shared subexpressions, texts) of `roots`: each spelled out where all are small enough to read, else
    with the subexpressions used more than once named (dag.shared_form)."""
    if all(graph.tree_size(node) <= READABLE_TREE_SIZE for node in roots):
        return [], [str(readable(graph.to_sympy(node))) for node in roots]
    return shared_form(graph, roots)


def eigenvalue_pair(v: complex) -> list[float]:
    return [float(v.real), float(v.imag)]


def normal_form_json(analysis, eigenvalues: bool, output_value) -> dict:
    """The keys internal_coordinates, jacobian_det, zero_dynamics and internal_coordinates_source of the
    `analyze --json` object (SISO and MIMO); zero_dynamics has eigenvalues where `eigenvalues`, output_value
    where it is not None."""
    out: dict = {}
    if analysis.internal_coordinates is not None:
        out["internal_coordinates"] = [str(e) for e in analysis.internal_coordinates]
        if analysis.jacobian_det is not None:
            out["jacobian_det"] = str(analysis.jacobian_det)
    zd = analysis.zero_dynamics
    if zd is not None:
        block: dict = {}
        if zd.equations is not None:
            block["equations"] = [str(e) for e in zd.equations]
        if eigenvalues:
            block["eigenvalues"] = [eigenvalue_pair(v) for v in zd.eigenvalues]
        block["classification"] = zd.classification
        if output_value is not None:
            block["output_value"] = output_value
        out["zero_dynamics"] = block
    out["internal_coordinates_source"] = analysis.internal_coordinates_source
    return out
