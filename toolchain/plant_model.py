"""The numeric plant: the plant file's SymPy expressions as CasADi Functions (its dynamics, its output, one
sample integrated with the input held), parameters at their nominal or overridden values, and the exact
zero-order-hold discretisation of a linear system.

Everything downstream that evaluates the plant numerically (the check region's ideal run, the linearizations,
the reference simulation, the compiled loop, the sweeps) builds it from here.
"""
from __future__ import annotations

from typing import Mapping

import casadi as ca
import numpy as np
import sympy as sp

from .errors import PlantError, quoted
from .spec import PlantSpec, TruePlantSpec

CVODES_OPTIONS = {"abstol": 1e-12, "reltol": 1e-10, "max_num_steps": 100_000,
                  "disable_internal_warnings": True}   # a failure raises; no SUNDIALS chatter on stderr

_UNARY = {
    sp.sin: ca.sin, sp.cos: ca.cos, sp.tan: ca.tan,
    sp.asin: ca.asin, sp.acos: ca.acos, sp.atan: ca.atan,
    sp.sinh: ca.sinh, sp.cosh: ca.cosh, sp.tanh: ca.tanh,
    sp.exp: ca.exp, sp.log: ca.log, sp.Abs: ca.fabs, sp.sign: ca.sign,
}
_SUPPORTED = "+ - * / **, numbers, pi, E, atan2, sqrt, " + ", ".join(sorted(f.__name__ for f in _UNARY))

Casadi = ca.SX | ca.MX | float


# ---------------------------------------------------------------- SymPy -> CasADi

def sympy_to_casadi(expr: sp.Expr, symbols: Mapping[sp.Symbol, Casadi]) -> Casadi:
    """Translate a SymPy expression tree into CasADi, replacing each symbol by `symbols[symbol]`.

    A constant expression gives a Python float. Shared subtrees are translated once.
    Raises PlantError (without a location) for a symbol or operation it does not know, and for a
    division by zero among the numbers (a parameter value that makes the expression undefined).
    """
    cache: dict[sp.Basic, Casadi] = {}

    def walk(node: sp.Basic) -> Casadi:
        if node in cache:
            return cache[node]
        if node.is_Symbol:
            if node not in symbols:
                raise PlantError(f"no value for the symbol {node} when translating to CasADi")
            result = symbols[node]
        elif node.is_Rational or node.is_Float or node in (sp.pi, sp.E):
            result = float(node)
        elif node.is_Add:
            result = walk(node.args[0])
            for term in node.args[1:]:
                result = result + walk(term)
        elif node.is_Mul:
            result = walk(node.args[0])
            for factor in node.args[1:]:
                result = result * walk(factor)
        elif node.is_Pow:
            result = _power(walk(node.base), node.exp, walk)
        elif node.func in _UNARY and len(node.args) == 1:
            result = _UNARY[node.func](walk(node.args[0]))
        elif node.func is sp.atan2:
            result = ca.atan2(walk(node.args[0]), walk(node.args[1]))
        else:
            raise PlantError(f"cannot translate {node} ({type(node).__name__}) to CasADi; "
                             f"supported: {_SUPPORTED}")
        cache[node] = result
        return result

    if isinstance(expr, (int, float)) and not isinstance(expr, bool):
        return float(expr)
    if not isinstance(expr, sp.Basic):
        raise TypeError(f"expected a SymPy expression, got {type(expr).__name__}")
    try:
        return walk(expr)
    except ZeroDivisionError:            # numbers (parameter values) fold in Python floats: 1/m at m = 0
        values = ", ".join(f"{s} = {v:g}" for s, v in symbols.items()
                           if s in expr.free_symbols and isinstance(v, float))
        raise PlantError(f"{expr} divides by zero at {values}") from None


def _power(base: Casadi, exponent: sp.Expr, walk) -> Casadi:
    """base ** exponent, with square roots and reciprocals written as such."""
    if exponent == sp.Rational(1, 2):
        return ca.sqrt(base)
    if exponent == sp.Rational(-1, 2):
        return 1.0 / ca.sqrt(base)
    if exponent == -1:
        return 1.0 / base
    if exponent.is_Integer and exponent < 0:
        return 1.0 / ca.constpow(base, float(-exponent))
    if exponent.is_number:
        return ca.constpow(base, float(exponent))
    return ca.power(base, walk(exponent))


# ---------------------------------------------------------------- the plant

def parameter_values(plant: PlantSpec, parameter_overrides: Mapping[str, float] | None = None,
                     simulated: bool = False) -> dict[sp.Symbol, float]:
    """Nominal parameter values (with simulation.plant's own values when `simulated`), and
    `parameter_overrides` (name -> value) applied."""
    values = dict(plant.parameters)
    true_plant = _true_plant(plant) if simulated else None
    if true_plant is not None:
        values.update(true_plant.parameters)
    by_name = {p.name: p for p in values}
    for name, value in (parameter_overrides or {}).items():
        if name not in by_name:
            known = ", ".join(sorted(by_name)) or "none"
            raise plant.error("parameters", f"cannot override unknown parameter {quoted(name)} (parameters: {known})")
        values[by_name[name]] = float(value)
    return values


def _translate(plant: PlantSpec, key: str, expr: sp.Expr, symbols: Mapping[sp.Symbol, Casadi]) -> Casadi:
    try:
        return sympy_to_casadi(expr, symbols)
    except PlantError as exc:
        raise plant.error(key, exc.message) from None


def _true_plant(plant: PlantSpec) -> TruePlantSpec | None:
    return plant.simulation.plant if plant.simulation is not None else None


def _parameter_symbols(plant: PlantSpec, parameter_overrides: Mapping[str, float] | None, simulated: bool,
                       parametric: bool) -> tuple[dict[sp.Symbol, Casadi], list[ca.SX]]:
    """What the parameters translate to: their values, or with `parametric` the entries of an input
    vector p (in parameter_values' order); and the extra inputs ([p], or none)."""
    values = parameter_values(plant, parameter_overrides, simulated)
    if not parametric:
        return dict(values), []
    p = ca.SX.sym("p", len(values))
    return {symbol: p[i] for i, symbol in enumerate(values)}, [p]


def plant_function(plant: PlantSpec, parameter_overrides: Mapping[str, float] | None = None,
                   simulated: bool = False, parametric: bool = False) -> ca.Function:
    """casadi Function 'xdot'(x, u) -> f(x) + sum_j g_j(x) u_j, parameters at their (overridden) values;
    u has one entry per input (plant.g_columns: one column g_j per input; a scalar for one input).

    With `simulated`, the plant of simulation.plant where one is given: its own dynamics f(x, u)
    (if any), its parameter values and its input limits (the actuator saturates the applied u, each
    input at its own pair). With `parametric`, 'xdot'(x, u, p): the parameters are an input (one
    Function for any values).
    """
    x = ca.SX.sym("x", len(plant.states))
    u = ca.SX.sym("u", len(plant.inputs))
    true_plant = _true_plant(plant) if simulated else None
    symbols, extra = _parameter_symbols(plant, parameter_overrides, simulated, parametric)
    symbols.update({s: x[i] for i, s in enumerate(plant.states)})
    applied = u
    if true_plant is not None and true_plant.input_limits is not None:
        pairs = true_plant.input_limits if plant.is_mimo else (true_plant.input_limits,)
        applied = ca.vertcat(*(ca.fmin(ca.fmax(u[j], low), high) for j, (low, high) in enumerate(pairs)))
    if true_plant is not None and true_plant.f:
        symbols.update({name: applied[j] for j, name in enumerate(plant.inputs)})
        xdot = [_translate(plant, f"simulation.plant.f[{i}]", fi, symbols) for i, fi in enumerate(true_plant.f)]
    else:
        columns = plant.g_columns or (plant.g,)
        g_keys = [f"g.{name}" if f"g.{name}" in plant.lines else "g" for name in plant.inputs]
        xdot = []
        for i, fi in enumerate(plant.f):
            value = _translate(plant, f"f[{i}]", fi, symbols)
            for j, column in enumerate(columns):
                value = value + _translate(plant, f"{g_keys[j]}[{i}]", column[i], symbols) * applied[j]
            xdot.append(value)
    return ca.Function("xdot", [x, u, *extra], [ca.vertcat(*xdot)], ["x", "u", *("p" for _ in extra)], ["xdot"])


def end_stops(plant: PlantSpec, x: Casadi) -> Casadi:
    """The state after the end stops of simulation.plant: held at the limit, the rate into it zeroed."""
    true_plant = _true_plant(plant)
    if true_plant is None or not true_plant.end_stops:
        return x
    parts = [x[i] for i in range(len(plant.states))]
    for stop in true_plant.end_stops:
        i = plant.states.index(stop.state)
        below, above = parts[i] < stop.low, parts[i] > stop.high
        if stop.rate is not None:
            j = plant.states.index(stop.rate)
            parts[j] = ca.if_else(below, ca.fmax(parts[j], 0), ca.if_else(above, ca.fmin(parts[j], 0), parts[j]))
        parts[i] = ca.fmin(ca.fmax(parts[i], stop.low), stop.high)
    return ca.vertcat(*parts)


def output_function(plant: PlantSpec, parameter_overrides: Mapping[str, float] | None = None,
                    simulated: bool = False, parametric: bool = False) -> ca.Function:
    """casadi Function 'y'(x) -> h(x), parameters at their (overridden) values ('y'(x, p) with `parametric`)."""
    x = ca.SX.sym("x", len(plant.states))
    symbols, extra = _parameter_symbols(plant, parameter_overrides, simulated, parametric)
    symbols.update({s: x[i] for i, s in enumerate(plant.states)})
    y = [_translate(plant, f"h[{i}]", hi, symbols) for i, hi in enumerate(plant.h)]
    return ca.Function("y", [x, *extra], [ca.vertcat(*y)], ["x", *("p" for _ in extra)], ["y"])


def make_integrator(plant: PlantSpec, sample_time: float, method: str = "cvodes", substeps: int = 10,
                    overrides: Mapping[str, float] | None = None, simulated: bool = False) -> ca.Function:
    """casadi Function 'plant_step'(x_k, u_k) -> x_{k+1}: one sample with the input (vector) held (ZOH).

    method 'cvodes': CVODES with abstol 1e-12, reltol 1e-10 (raises RuntimeError where it fails,
    e.g. on a finite escape time); 'rk4': `substeps` classical Runge-Kutta steps. With `simulated`,
    the plant of simulation.plant (see plant_function), its end stops applied after each sample.
    """
    xdot = plant_function(plant, overrides, simulated)
    n, m = len(plant.states), len(plant.inputs)
    if method == "cvodes":
        x = ca.SX.sym("x", n)
        u = ca.SX.sym("u", m)
        dae = {"x": x, "p": u, "ode": xdot(x, u)}
        solver = ca.integrator("plant_cvodes", "cvodes", dae, 0.0, sample_time, CVODES_OPTIONS)
        x_k, u_k = ca.MX.sym("x", n), ca.MX.sym("u", m)
        x_next = solver(x0=x_k, p=u_k)["xf"]
    elif method == "rk4":
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        x_k, u_k = ca.SX.sym("x", n), ca.SX.sym("u", m)
        h = sample_time / substeps
        x_next = x_k
        for _ in range(substeps):
            x_next = rk4_step(xdot, x_next, (u_k,), h)
    else:
        raise ValueError(f"method must be 'cvodes' or 'rk4', got {method!r}")
    if simulated:
        x_next = end_stops(plant, x_next)
    return ca.Function("plant_step", [x_k, u_k], [x_next], ["x", "u"], ["x_next"])


def rk4_step(xdot: ca.Function, x: Casadi, inputs: tuple, h: float) -> Casadi:
    """One classical Runge-Kutta step of x' = xdot(x, *inputs) over h, the inputs held."""
    k1 = xdot(x, *inputs)
    k2 = xdot(x + h / 2 * k1, *inputs)
    k3 = xdot(x + h / 2 * k2, *inputs)
    k4 = xdot(x + h * k3, *inputs)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


# ---------------------------------------------------------------- the zero-order hold

def discretize_zoh(a: np.ndarray, b: np.ndarray, sample_time: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation: (e^{A Ts}, int_0^Ts e^{A s} ds B)."""
    n = a.shape[0]
    augmented = np.zeros((n + 1, n + 1))
    augmented[:n, :n] = a
    augmented[:n, n] = b
    phi = _expm(augmented * sample_time)
    return phi[:n, :n], phi[:n, n]


def _expm(m: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring with a Taylor series (norm scaled below 1/2)."""
    norm = np.linalg.norm(m, np.inf)
    squarings = max(0, int(np.ceil(np.log2(norm / 0.5)))) if norm > 0.5 else 0
    scaled = m / 2.0 ** squarings
    result = np.eye(m.shape[0])
    term = np.eye(m.shape[0])
    for k in range(1, 30):          # 0.5**30 / 30! is far below double precision
        term = term @ scaled / k
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result
