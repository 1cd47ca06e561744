"""Property-based and adversarial tests of the analysis (and the design and generation behind it): random
valid plants finish within a time bound with a result or a located PlantError, and the result agrees with
Lie derivatives computed here independently by plain SymPy differentiation. Budgets: tests/conftest.py."""
from __future__ import annotations

import json
import math
import random
import re

import pytest
import sympy as sp
import yaml
from hypothesis import given, settings, strategies as st
from sympy.core.expr import Expr

from toolchain import normal_form as stage
from toolchain.analysis import AnalysisLimits, analysis_json, analyze
from toolchain.analysis_report import analysis_text
from toolchain.dag import DOUBLE_MAX, DOUBLE_MIN
from toolchain.errors import PlantError
from toolchain.pipeline import generate
from toolchain.spec import parse_plant

from conftest import MINIMAL, PLANTS
from test_fuzz_reader import BUDGET, FILE, assert_located, cpu_time_bound, flow

ANALYSIS_SECONDS = 10.0          # CPU seconds for reading, analysing and reporting one small random plant
HANG_SECONDS = 60.0              # CPU seconds that only a hang reaches: the cases below took 110 s and more before
                                 # their fixes. Tests bound the work by counts; speed is measured by make bench
POWER_TERMS = 2145               # terms of (x1 + x2 + 1)**64 written out: C(66, 2)
ORACLE_OPS = 1500                # the independent SymPy derivatives stop where they grow past this many operations
ORACLE_SECONDS = 5.0             # CPU seconds for the oracle of one example; beyond, the example is not checked
POINTS = 4                       # random points for the numeric comparisons


# ----------------------------------------------------------------------------- random valid plants

def valid_expressions(names: list[str], depth: int = 3):
    """Plant expressions that parse: declared names, numbers (many zeros and ones, so that structural
    zeros and relative degrees above 1 occur), + - * /, small and large powers, every function."""
    atoms = st.one_of(st.sampled_from(names), st.sampled_from(["0", "0", "1", "1", "2", "-3", "0.5", "2.5e-3", "pi", "1e3"]))
    if depth == 0:
        return atoms
    sub = valid_expressions(names, depth - 1)
    return st.one_of(
        atoms, atoms,
        st.tuples(sub, st.sampled_from(["+", "-", "*", "/"]), sub).map(lambda t: f"({t[0]}) {t[1]} ({t[2]})"),
        st.tuples(sub, st.sampled_from(["2", "3", "-1", "(1/2)", "64", "-2"])).map(lambda t: f"({t[0]})**{t[1]}"),
        st.tuples(st.sampled_from(["sin", "cos", "tan", "atan", "sinh", "cosh", "tanh", "exp",
                                   "log", "sqrt", "abs", "sign"]), sub).map(lambda t: f"{t[0]}({t[1]})"),
        st.tuples(st.sampled_from(["asin", "acos"]), sub).map(lambda t: f"{t[0]}({t[1]})"),
        st.tuples(sub, sub).map(lambda t: f"atan2({t[0]}, {t[1]})"),
    )


@st.composite
def plants(draw) -> str:
    """A plant file with one to three states, up to two parameters and random f, g, h and operating point."""
    n = draw(st.integers(1, 3))
    states = [f"x{i}" for i in range(1, n + 1)]
    parameters = draw(st.lists(st.sampled_from(["m", "I", "gamma", "k"]), unique=True, max_size=2))
    values = {p: draw(st.sampled_from([0.5, 1, 2, -3, 1e-3, 25])) for p in parameters}
    names = states + parameters
    small = valid_expressions(names, 2)
    f = []
    for i in range(n):                    # half the time a chain x_i' = x_{i+1} + ..., for higher degrees
        chained = i + 1 < n and draw(st.booleans())
        f.append(f"x{i + 2} + {draw(small)}" if chained else draw(valid_expressions(names)))
    g = [draw(st.one_of(st.just("0"), st.just("1"), small)) for _ in range(n)]
    h = draw(st.one_of(st.just("x1"), valid_expressions(names)))
    operating_point = {x: draw(st.sampled_from([0.5, -1, 2, 0.25])) for x in states if draw(st.booleans())}
    text = (f"name: fuzz\nstates: {flow(states)}\ninputs: [u]\noutputs: [y]\n"
            f"f: {flow(f)}\ng: {flow(g)}\nh: {flow([h])}\n")
    if values:
        text += f"parameters: {flow(values)}\n"
    if operating_point:
        text += f"operating_point: {flow(operating_point)}\n"
    return text


# ----------------------------------------------------------------------------- the independent oracle

class TooLarge(Exception):
    """The plain SymPy derivatives swelled past ORACLE_OPS: this order is not checked."""


def lie_derivatives(plant, orders: int) -> tuple[list[sp.Expr], list[sp.Expr]]:
    """L_f^k h and L_g L_f^k h for k = 0 ... orders-1 (and L_f^orders h), by sympy.diff, unsimplified."""
    lf, lglf = [plant.h[0]], []
    for _ in range(orders):
        current = lf[-1]
        lglf.append(sum((sp.diff(current, x) * gx for x, gx in zip(plant.states, plant.g)), sp.Integer(0)))
        lf.append(sum((sp.diff(current, x) * fx for x, fx in zip(plant.states, plant.f)), sp.Integer(0)))
        if sp.count_ops(lf[-1]) > ORACLE_OPS or sp.count_ops(lglf[-1]) > ORACLE_OPS:
            lglf.pop()
            lf.pop()
            raise TooLarge((lf, lglf))
    return lf, lglf


def random_points(plant, seed: int) -> list[dict]:
    """States near the operating point, parameters perturbed around their nominal values; exact rationals."""
    rng = random.Random(seed)
    points = []
    for _ in range(POINTS):
        point = {x: sp.Rational(round((v + rng.uniform(-1, 1)) * 2**20), 2**20) for x, v in plant.operating_point.items()}
        point.update({p: sp.Rational(round(v * rng.uniform(0.5, 1.5) * 2**20), 2**20) or sp.Rational(1, 2**20)
                      for p, v in plant.parameters.items()})
        points.append(point)
    return points


def stable_value(expr: sp.Expr, point: dict) -> complex | None:
    """The value at `point` when it is a finite real number that 30- and 60-digit evaluation agree on
    (so it is the value, not rounding noise); None otherwise (undefined there, or cancelling to noise)."""
    try:
        low, high = complex(expr.evalf(30, subs=point)), complex(expr.evalf(60, subs=point))
    except (TypeError, ValueError, ZeroDivisionError, OverflowError):
        return None
    if not all(map(_finite, (low, high))) or abs(high.imag) > 1e-12 * max(1.0, abs(high)):
        return None
    if high == 0 or abs(low - high) > 1e-10 * abs(high):
        return None
    return high.real


def _finite(v: complex) -> bool:
    return v == v and abs(v) != float("inf")


def clearly_nonzero(expr: sp.Expr, points: list[dict]) -> bool:
    return expr != 0 and any(stable_value(expr, p) is not None for p in points)


def read_back(report: dict, plant) -> dict[str, sp.Expr]:
    """The report's expressions read back with sympify, as the contract says programs read them."""
    names = {str(s): s for s in (*plant.states, *plant.parameters)}
    for name, text in report.get("subexpressions", []):
        names[name] = sp.sympify(text, locals=names)
    out = {}
    for key in ("a", "b"):
        if report[key] is not None:
            out[key] = sp.sympify(report[key], locals=names)
    out["z"] = [sp.sympify(text, locals=names) for text in report["output_derivatives"]]
    return out


def assert_same_values(ours: sp.Expr, theirs: sp.Expr, points: list[dict], what: str) -> None:
    for point in points:
        mine, reported = stable_value(ours, point), stable_value(theirs, point)
        if mine is not None and reported is not None:
            assert abs(mine - reported) <= 1e-9 * max(abs(mine), 1e-300), f"{what}: {mine} != {reported} at {point}"


def simplifies_to_zero(expr: sp.Expr) -> bool:
    """SymPy proves expr == 0 (False where SymPy itself fails, e.g. comparing a NaN inside atan2)."""
    try:
        return sp.simplify(expr) == 0
    except (TypeError, ValueError):
        return False


def check_against_oracle(plant, analysis, report: dict) -> None:
    """The relative degree, z, a and b against plain SymPy derivatives, where those stay small."""
    n, r = len(plant.states), analysis.relative_degree
    points = random_points(plant, seed=len(report["warnings"]) + n)
    try:
        lf, lglf = lie_derivatives(plant, n if r is None else r)
        complete = True
    except TooLarge as partial:
        lf, lglf = partial.args[0]
        complete = False
    zero_orders = len(lglf) if r is None else min(len(lglf), r - 1)
    for k in range(zero_orders):          # the tool proved these zero: a nonzero value is the worst bug
        assert not clearly_nonzero(lglf[k], points), f"L_g L_f^{k} h = {lglf[k]} is not zero, but r = {r}"
    if r is None or not complete:
        return
    b_ours = lglf[r - 1]
    unproven = any("could not be proven zero" in w for w in report["warnings"])
    if sp.count_ops(b_ours) <= 200 and not unproven:
        assert not simplifies_to_zero(b_ours), f"b = {b_ours} is identically zero, but r = {r}"
    at_operating_point = {s: sp.Rational(v) for s, v in {**plant.operating_point, **plant.parameters}.items()}
    b0 = stable_value(b_ours, at_operating_point)
    if b0 is not None and DOUBLE_MIN <= abs(b0) <= DOUBLE_MAX:      # the tool works in double
        assert analysis.well_defined, f"b = {b_ours} is {b0} at x0"
    elif sp.count_ops(b_ours) <= 200 and simplifies_to_zero(b_ours.subs(at_operating_point)):
        assert not analysis.well_defined, f"b = {b_ours} vanishes at x0"
    reported = read_back(report, plant)
    assert_same_values(b_ours, reported["b"], points, "b")
    assert_same_values(lf[r], reported["a"], points, "a")
    for k, z in enumerate(reported["z"]):
        assert_same_values(lf[k], z, points, f"z{k + 1}")


# ----------------------------------------------------------------------------- fuzzing

def analyse(text: str):
    """Read, analyse and report within the time bound: (plant, analysis, report) or None after a PlantError."""
    try:
        with cpu_time_bound(ANALYSIS_SECONDS):
            plant = parse_plant(text, FILE)
            analysis = analyze(plant)
            report = analysis_json(analysis)
            analysis_text(analysis)
    except PlantError as err:
        assert_located(err, text)
        return None
    json.dumps(report, allow_nan=False)   # the contract's JSON: no NaN or Infinity
    return plant, analysis, report


@settings(max_examples=2 * BUDGET)
@given(plants())
def test_random_plants_agree_with_sympy(text):
    result = analyse(text)
    if result is None:
        return
    plant, analysis, report = result
    r = analysis.relative_degree
    assert r is None or 1 <= r <= len(plant.states)
    try:
        with cpu_time_bound(ORACLE_SECONDS, on_expiry=TooLarge()):
            check_against_oracle(plant, analysis, report)
    except TooLarge:
        pass                              # the test's own SymPy is too slow here: not a finding


@settings(max_examples=BUDGET // 2)
@given(plants())
def test_the_symbolic_budget_never_changes_what_comes_first(text):
    """Issue 13 item 9: with a symbolic budget of one expression node, a random plant's report keeps every
    field but det d(z, eta)/dx and the zero-dynamics equations, which are named in not_found_within instead."""
    result = analyse(text)
    if result is None:
        return
    plant, _, report = result
    with cpu_time_bound(ANALYSIS_SECONDS):
        small = analysis_json(analyze(plant, AnalysisLimits(max_symbolic_nodes=1)))
    missing = set(small.get("not_found_within", {}))
    assert missing <= {"jacobian_det", "zero_dynamics.equations"}
    assert "not_found_within" not in report
    full_zero_dynamics, small_zero_dynamics = report.get("zero_dynamics", {}), small.get("zero_dynamics", {})
    assert ("equations" in full_zero_dynamics) <= ("equations" in small_zero_dynamics or "zero_dynamics.equations" in missing)
    assert ("jacobian_det" in report) <= ("jacobian_det" in small or "jacobian_det" in missing)
    assert {k: v for k, v in small_zero_dynamics.items() if k != "equations"} == \
        {k: v for k, v in full_zero_dynamics.items() if k != "equations"}
    ignore = {"jacobian_det", "zero_dynamics", "warnings", "not_found_within"}
    assert {k: v for k, v in small.items() if k not in ignore} == {k: v for k, v in report.items() if k not in ignore}
    assert small["warnings"][:len(report["warnings"])] == report["warnings"]
    assert len(small["warnings"]) == len(report["warnings"]) + (1 if missing else 0)


NUMBER = re.compile(r"(?<![\w.])(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")
DESIGN = yaml.safe_load((PLANTS / "third_order.yaml").read_text())["design"]


@settings(max_examples=BUDGET)
@given(st.fixed_dictionaries({
    "sample_time": st.sampled_from([1e-3, 1e-4, 0.01, 3e-3, 1e-9, 10.0]),
    "tdc_samples": st.one_of(st.integers(1, 30), st.sampled_from([0.5, 10.5, 1e-9, 0.0, -1.0])),
    "tdo_samples": st.one_of(st.integers(1, 30), st.sampled_from([1.5, 1e-9, 0.0])),
    "coefficients": st.one_of(st.lists(st.floats(-1e6, 1e6), min_size=1, max_size=3),
                              st.just([-4, -2])),
    "gains": st.one_of(st.lists(st.floats(-1e9, 1e9), min_size=1, max_size=3), st.just([-100, -1000])),
    "alpha": st.sampled_from([0.8, 1.0, 0.0, 1.5, -0.2, 1e-9]),
    "b_hat": st.sampled_from([4, -4, 0, 1e-300, 1e300, 3.9]),
    "limits": st.one_of(st.none(), st.lists(st.floats(-1e308, 1e308), min_size=2, max_size=2)),
    "precision": st.sampled_from(["double", "float"]),
    "force": st.booleans(),
}))
def test_random_designs_through_generation(d):
    """Delays of at most 30 samples (the checks' cost grows fast with the delay: test_long_delays_are_refused)."""
    design = {**DESIGN, "sample_time": d["sample_time"],
              "reference_model": {"coefficients": d["coefficients"]},
              "tdc": {"b_hat": d["b_hat"], "delay": d["tdc_samples"] * d["sample_time"]},
              "tdo": {"gains": d["gains"], "alpha": d["alpha"], "delay": d["tdo_samples"] * d["sample_time"]},
              "precision": d["precision"]}
    if d["limits"] is not None:
        design["input_limits"] = d["limits"]
    data = {**yaml.safe_load((PLANTS / "third_order.yaml").read_text()), "design": design}
    text = yaml.safe_dump(data, sort_keys=False, width=10**9)
    try:
        with cpu_time_bound(ANALYSIS_SECONDS):
            plant = parse_plant(text, FILE)
            generation = generate(plant, analyze(plant), force=d["force"])
    except PlantError as err:
        assert_located(err, text)
        return
    for name in ("third_order.c", "third_order.h", "third_order.py"):
        for literal in NUMBER.findall(generation.files[name]):
            assert math.isfinite(float(literal)), f"{literal} in {name}"
        assert not re.search(r"\b(NAN|INFINITY|HUGE_VAL|nan|inf)\b", generation.files[name]), name


# ----------------------------------------------------------------------------- the bounds on the work

def chain(n: int, f_last: str = "-x1", h: str = "x1", extra: str = "") -> str:
    """x_i' = x_{i+1}, x_n' = f_last + u: relative degree n."""
    states = [f"x{i}" for i in range(1, n + 1)]
    f = [f"x{i + 1}" for i in range(1, n)] + [f_last]
    return (f"name: chain\nstates: {flow(states)}\ninputs: [u]\noutputs: [y]\n"
            f"f: {flow(f)}\ng: {flow(['0'] * (n - 1) + ['1'])}\nh: {flow([h])}\n{extra}")


def timed_analysis(text: str, limits: AnalysisLimits = AnalysisLimits(), seconds: float = ANALYSIS_SECONDS):
    """The analysis or the PlantError of `text`, within the CPU-time bound (a hang guard)."""
    with cpu_time_bound(seconds):
        try:
            plant = parse_plant(text, FILE)
            analysis = analyze(plant, limits)
            analysis_json(analysis)
            result = analysis
        except PlantError as err:
            assert_located(err, text)
            result = err
    return result


class Expansions:
    """The terms of every expansion SymPy makes (Expr.expand, which sympy.expand, Poly and Matrix.det call)
    while a function wrapped by `during` runs: the work that swelled, counted rather than timed."""

    def __init__(self, monkeypatch):
        self.terms: list[int] = []
        self._depth = 0
        real = Expr.expand

        def expand(expr, *args, **kwargs):
            out = real(expr, *args, **kwargs)
            if self._depth:
                self.terms.append(len(sp.Add.make_args(out)))
            return out
        monkeypatch.setattr(Expr, "expand", expand)

    def during(self, function):
        def counted(*args, **kwargs):
            self._depth += 1
            try:
                return function(*args, **kwargs)
            finally:
                self._depth -= 1
        return counted


@pytest.mark.parametrize("n", [10, 60, 150])
def test_many_states(n):
    analysis = timed_analysis(chain(n))
    assert analysis.relative_degree == n and analysis.well_defined


def test_analysis_time_limit_stops_a_large_chain():
    text = chain(160, f_last="-sin(x1)*cos(x2)*exp(x3)", h="sin(x1)*x2")     # about 10 s without the limit
    result = timed_analysis(text, AnalysisLimits(max_seconds=1.0, max_nodes=10**8))
    # the limit, not the end of the work, stopped it (how soon after 1 s: make bench, bounded work)
    assert isinstance(result, PlantError) and "--max-seconds" in result.message and result.key == "f"


def test_node_limit_stops_the_derivatives():
    text = chain(12, f_last="sin(x1*x12)*exp(x2*x11) + x3**5*x10**7", h="x1*x2")
    result = timed_analysis(text, AnalysisLimits(max_nodes=100))
    assert isinstance(result, PlantError) and "--max-nodes" in result.message and result.key == "f"


@pytest.mark.parametrize("h", [
    "(x1 + x2 + 1)**64",
    "((x1 + 1)**64 + x2)**64 * 1e-300",
    "sin(" * 99 + "x1*x2" + ")" * 99,
    "(x1**64 + x2**64 + x3**64)**(1/2)",
], ids=["power64", "power64_nested", "sin_nested", "sqrt_of_powers"])
def test_expression_pressure_is_bounded(h):
    text = chain(3, f_last="-x1 + x2**64*x3**63", h=h, extra="operating_point: {x1: 0.5, x2: 0.25, x3: 0.125}\n")
    result = timed_analysis(text)
    assert isinstance(result, PlantError) or result.relative_degree is not None


# ----------------------------------------------------------------------------- found by these tests

def with_g(expression: str, extra: str = "") -> str:
    return MINIMAL.replace("g: [0, 1]", f"g: [0, {flow(expression)}]") + extra


@pytest.mark.parametrize("g", ["((10**64)**64)**2", "x1*((10**64)**64)**2", "1e-300*1e-300", "1e308*1e308",
                               "log((2**64)**64)"], ids=["8193_digits", "times_x1", "tiny", "huge", "log"])
def test_constant_beyond_double_range(g):
    """Found here (fixed): str() of a 8193-digit constant raised ValueError (Python's int-to-text limit) in
    the report, and b = 1e-600 read as 0 gave well_defined False. The reader now refuses every constant
    outside the double range, at its key and line."""
    text = with_g(g)
    with cpu_time_bound(ANALYSIS_SECONDS), pytest.raises(PlantError) as info:
        parse_plant(text, FILE)
    assert_located(info.value, text)
    assert info.value.key == "g[1]" and "outside the range of a double" in info.value.message


@pytest.mark.parametrize("b", ["1 + sqrt(x2)", "1 + x2**(3/2)"], ids=["sqrt", "three_halves"])
def test_fractional_power_at_zero(b):
    """Found by the oracle (fixed): base**p with base = 0, p not whole, was NaN, so b(x0) 'vanished'."""
    analysis = analyze(parse_plant(with_g(b), FILE))
    assert analysis.relative_degree == 2 and analysis.well_defined and analysis.b_at_operating_point == 1.0


def test_nonzero_below_double_resolution():
    analysis = analyze(parse_plant(MINIMAL.replace("g: [0, 1]", "g: [acos(tanh(25)), 1]"), FILE))
    assert analysis.relative_degree == 1


@pytest.mark.parametrize("g", ["acos(tanh(m))", "log(1 + 1e-20)"], ids=["acos_tanh", "log"])
def test_tiny_b_at_the_operating_point(g):
    analysis = analyze(parse_plant(MINIMAL.replace("g: [0, 1]", f"g: [{flow(g)}, 1]") + "parameters: {m: 25}\n", FILE))
    assert analysis.relative_degree == 1 and analysis.well_defined and analysis.b_at_operating_point > 0


@pytest.mark.parametrize("g", ["1 - tanh(25)", "cos(1e-9) - 1"], ids=["tanh", "cos"])
def test_constant_g_below_double_resolution(g):
    result = timed_analysis(MINIMAL.replace("g: [0, 1]", f"g: [{flow(g)}, 1]"))
    assert isinstance(result, PlantError) or result.relative_degree == 1


def test_function_near_its_zero_is_no_proof_of_nonzero():
    """Found here (fixed): the rounding bound of a function value was |value|, so cos(asin(x1) + acos(x1)),
    0 on its whole real domain but 6e-17 in double, 'proved' L_g h nonzero without a warning. SymPy cannot
    prove it zero either, so r = 1 stands, with the warning, and b(x0) is 0 in 60 digits."""
    analysis = analyze(parse_plant(MINIMAL.replace("g: [0, 1]", "g: ['cos(asin(x1) + acos(x1))', 1]"), FILE))
    assert analysis.relative_degree == 1 and any("could not be proven zero" in w for w in analysis.warnings)
    assert not analysis.well_defined and analysis.b_at_operating_point == 0.0


def test_b_vanishing_at_x0():
    """Found by the oracle (fixed): cos(pi/2) = 6e-17 in double was taken for a nonzero b(x0)."""
    text = "name: fuzz\nstates: [x1]\ninputs: [u]\noutputs: [y]\nf: [x1]\ng: [1]\nh: ['x1*cos(m*pi)']\nparameters: {m: 0.5}\n"
    analysis = analyze(parse_plant(text, FILE))
    assert analysis.relative_degree == 1 and not analysis.well_defined and analysis.b_at_operating_point == 0.0


@pytest.mark.parametrize("f", ["atan2(0, 0.5 + sign(x1))"])
def test_atan2_with_zero_first_argument(f):
    """Found here (fixed): SymPy writes atan2(0, x) as pi*Heaviside(-x), which the DAG lacks; the reader
    now writes Heaviside(a) as (1 + sign(a))/2."""
    result = timed_analysis(MINIMAL.replace("f: [x2, -x1]", f"f: [x2, {flow(f)}]"))
    assert result.relative_degree == 2 and result.well_defined


def test_tower_of_exponentials():
    """Found here (fixed): sympy.N overflowed on the operating-point value of an exp tower."""
    result = timed_analysis(chain(3, h="exp(" * 6 + "x1" + ")" * 6, extra="operating_point: {x1: 0.5}\n"))
    assert isinstance(result, PlantError) and result.key == "h[0]"


@pytest.mark.parametrize("g", ["atan2(x1, atan2(x1, x1))", "atan(1/x1)", "atan2(sign(1/x1), x1)"],
                         ids=["atan2_nan", "atan_zoo", "sign_zoo"])
def test_undefined_value_at_the_operating_point(g):
    """Found here (fixed): SymPy's nan and AccumBounds at x0 crashed complex(); 1/0 must not hide in
    atan(1/0) = pi/2, nor atan2(0, 0) (undefined; 0 in C) in a finite value."""
    result = timed_analysis(with_g(g))
    assert isinstance(result, PlantError) and result.key == "g[1]"




@pytest.mark.parametrize("f3, h", [("sqrt(x3)", "x1"), ("x1/x3", "x1"), ("x1", "acos(1/x3)**2"),
                                   ("x1", "cos(atan2((1e3)**64, x3))")],
                         ids=["sqrt", "quotient", "complex", "overflow"])
def test_linearization_not_finite_at_the_operating_point(f3, h):
    g = "[0, 1, 0]" if h == "x1" else "[0, 0, 1]"
    text = (f"name: fuzz\nstates: [x1, x2, x3]\ninputs: [u]\noutputs: [y]\nf: [x2, x1, {flow(f3)}]\n"
            f"g: {g}\nh: [{flow(h)}]\noperating_point: {{x3: {0.5 if 'acos' in h else 0}}}\n")
    result = timed_analysis(text)
    assert isinstance(result, PlantError) or result.zero_dynamics.classification == "inconclusive"


def test_nested_exponentials_are_quick():
    """Found here (fixed): sympy.N computed ln 2 to millions of digits for the operating-point value; h(x0)
    is about exp(4e6), beyond double and beyond the 60-digit evaluation's bound: h[0] is not finite there."""
    result = timed_analysis(chain(3, h="exp(" * 20 + "x1/1000" + ")" * 20, extra="operating_point: {x1: 0.5}\n"))
    assert isinstance(result, PlantError) and result.key == "h[0]" and "not finite" in result.message


def test_printing_is_bounded(monkeypatch):
    """Found here (fixed): printing expanded every expression under 4000 tree nodes, 16 s for this one
    (h written out has POWER_TERMS terms)."""
    text = chain(3, f_last="-x1 + x2**64*x3**63", h="(x1 + x2 + 1)**64",
                 extra="operating_point: {x1: 0.5, x2: 0.25, x3: 0.125}\n")
    analysis = analyze(parse_plant(text, FILE))
    expansions = Expansions(monkeypatch)
    with cpu_time_bound(ANALYSIS_SECONDS):
        expansions.during(analysis_json)(analysis)
    assert max(expansions.terms, default=0) < POWER_TERMS


@pytest.mark.slow
def test_normal_form_of_a_64th_power_is_bounded(monkeypatch):
    """Found here (fixed): the elimination wrote out (x1 + x2 + 1)**64 to test linearity (110 s), and SymPy's
    Matrix.det the Jacobian's 8128-term determinant (4 s). Neither expands anything as large now."""
    expansions = Expansions(monkeypatch)
    monkeypatch.setattr(stage, "_eliminate", expansions.during(stage._eliminate))
    monkeypatch.setattr(stage, "_jacobian_det", expansions.during(stage._jacobian_det))
    result = timed_analysis(chain(3, h="(x1 + x2 + 1)**64", extra="operating_point: {x1: 0.5}\n"),
                            seconds=HANG_SECONDS)
    assert result.relative_degree == 2 and result.well_defined
    assert max(expansions.terms, default=0) < POWER_TERMS


def third_order_with(**design) -> str:
    data = yaml.safe_load((PLANTS / "third_order.yaml").read_text())
    for key, value in design.items():
        section, name = key.split("__") if "__" in key else (None, key)
        (data["design"][section] if section else data["design"])[name] = value
    return yaml.safe_dump(data, sort_keys=False, width=10**9)


@pytest.mark.parametrize("design, key", [
    (dict(tdc__delay=0.251), "design.tdc.delay"),
    (dict(tdo__delay=0.3), "design.tdo.delay"),
    (dict(sample_time=1e-9, tdo__delay=1e-9, tdc__delay=1e-3), "design.tdc.delay"),
], ids=["251_samples", "observer_300_samples", "1e6_samples"])
def test_long_delays_are_refused(design, key):
    """Found here (fixed): the design checks' dense closed-loop matrix grew with the delay (200 samples took
    70 s; 10^6 samples asked numpy for 7.3 TiB). Now delays are bounded to 250 samples."""
    text = third_order_with(**design)
    with cpu_time_bound(ANALYSIS_SECONDS), pytest.raises(PlantError) as info:
        plant = parse_plant(text, FILE)
        generate(plant, analyze(plant), force=True)
    assert_located(info.value, text)
    assert info.value.key == key and "samples" in info.value.message


@pytest.mark.parametrize("precision, change, key", [
    ("float", dict(tdc__b_hat=1e300), "design.tdc.b_hat"), ("float", dict(tdc__b_hat=1e-300), "design.tdc.b_hat"),
    ("float", dict(input_limits=[-1e39, 1e39]), "design.input_limits"), ("float", dict(sample_time=1e-40, tdc__delay=1e-40,
     tdo__delay=1e-40), "design.sample_time"), ("double", dict(tdc__b_hat=1e-300, tdo__alpha=1e-10), "design.tdc.b_hat"),
], ids=["float_b_hat_huge", "float_b_hat_tiny", "float_limits", "float_sample_time", "double_alpha_b_hat"])
def test_design_constant_out_of_range(precision, change, key):
    """Found here (fixed): lower() raised ValueError for a constant a float cannot hold (b_hat = 1e300 gives
    alpha * b_hat = 2e299); now the design refuses it at the key it comes from."""
    text = third_order_with(precision=precision, **change)
    with pytest.raises(PlantError) as info:
        plant = parse_plant(text, FILE)
        generate(plant, analyze(plant), force=True)
    assert_located(info.value, text)
    assert info.value.key == key and f"which a {precision} cannot hold" in info.value.message


# ----------------------------------------------------------------------------- found by review

def test_tiny_scale_does_not_hide_a_zero():
    """Found by review (fixed): the 60-digit threshold 1e-45 * magnitude was computed in double and was 0
    for magnitudes below 5e-279, so this identically zero L_g L_f h (the 1e-200 factors make the magnitude
    1e-400) was called nonzero: r = 2. The magnitude is now carried in mpmath too."""
    tiny = ("name: z\nstates: [x1, x2]\ninputs: [u]\noutputs: [y]\n"
            "f: ['1e-200*x2*(sin(x1)**2 + cos(x1)**2 - 1)', '1']\ng: [0, 1e-200]\nh: [x1]\n")
    analysis = analyze(parse_plant(tiny, FILE))
    assert analysis.relative_degree is None and not analysis.warnings


@pytest.mark.parametrize("key, text", [
    ("g[1]", with_g("2 + abs(sqrt(x1))", "operating_point: {x1: -4}\n")),
    ("f[1]", MINIMAL.replace("f: [x2, -x1]", "f: [x2, 'abs(log(x1))']") + "operating_point: {x1: -1}\n"),
    ("f[0]", MINIMAL.replace("f: [x2, -x1]", "f: ['cos(x1)**(1/x1)', 0]")),
], ids=["abs_of_complex", "abs_of_complex_log", "one_to_the_nan"])
def test_complex_or_undefined_inside_a_real_value(key, text):
    """Found by review (fixed): abs() made a complex 60-digit intermediate real (b(x0) = 4 for
    2 + abs(sqrt(-4))), and numpy's 1**nan = 1 let cos(x1)**(1/x1) at 0 through. Any complex or undefined
    value below a node now makes the node undefined."""
    with pytest.raises(PlantError) as info:
        analyze(parse_plant(text, FILE))
    assert info.value.key == key and "is not defined, not real or not finite" in info.value.message


def test_subnormal_b_at_the_operating_point():
    """Found by review (fixed): a b(x0) of 1e-310 (a subnormal double) was accepted when resolved in double
    and refused when decided in 60 digits; now it is outside the double range either way."""
    analysis = analyze(parse_plant(with_g("1e-300*x1", "operating_point: {x1: 1e-10}\n"), FILE))
    assert analysis.relative_degree == 2 and not analysis.well_defined and analysis.b_at_operating_point is None
    assert any("outside the double range" in w for w in analysis.warnings)


@pytest.mark.parametrize("g, x0, b0", [("asin(x1)", -1, -math.pi / 2), ("asin(cos(x1))", 0, math.pi / 2),
                                       ("acos(cos(x1)) + 1", 0, 1.0), ("sqrt(1 - cos(x1)) + 1", 0, 1.0)],
                         ids=["asin_of_a_state", "asin_of_cos", "acos_of_cos", "sqrt_of_zero"])
def test_infinite_slope(g, x0, b0):
    """Found by make fuzz (fixed): the slope of asin at +-1 (and of sqrt at 0) is infinite, so the rounding
    magnitude was infinite and b(x0) 'undefined'. A state or parameter is the point itself, without rounding;
    and asin, acos and powers 0 < c < 1 move by at most (pi/sqrt 2) sqrt(d), d**c for a change d."""
    text = f"name: fuzz\nstates: [x1]\ninputs: [u]\noutputs: [y]\nf: [x1]\ng: ['{g}']\nh: [x1]\noperating_point: {{x1: {x0}}}\n"
    analysis = analyze(parse_plant(text, FILE))
    assert analysis.relative_degree == 1 and analysis.well_defined and analysis.b_at_operating_point == b0


@pytest.mark.parametrize("f1, g, eta2_dot", [
    ("2", "['1', '0', sinh(1)]", -2 * sp.sinh(1) + sp.pi**64 / 2**64),
    ("pi", "[m, '0', log(2)]", sp.pi**64 / 2**64 - sp.pi * sp.log(2) / sp.Symbol("m", real=True)),
], ids=["constant", "with_a_parameter"])
def test_zero_dynamics_with_a_64th_power_are_not_simplified(monkeypatch, f1, g, eta2_dot):
    """Found by make fuzz (fixed; 10 s 'hangs'): simplify spent seconds in trigsimp on the constant
    eta2' = -2*sinh(1) + pi**64/2**64, and over two minutes on pi**64/2**64 - pi*log(2)/m. Numbers are not
    simplified, and high powers of anything but a name count as swelling: simplify is given neither
    (it is given other, small expressions: the count is not zero)."""
    text = (f"name: fuzz\nstates: [x1, x2, x3]\ninputs: [u]\noutputs: [y]\n"
            f"f: [{f1}, x1, '(atan2(1, x1))**64']\ng: {g}\nh: [x1]\nparameters: {{m: 0.5}}\n")
    given = []
    simplify = sp.simplify
    monkeypatch.setattr(sp, "simplify", lambda expr, *args, **kw: given.append(expr) or simplify(expr, *args, **kw))
    result = timed_analysis(text)
    assert result.relative_degree == 1 and result.zero_dynamics.equations == (0, eta2_dot)
    high_powers = [e for e in given if any(p.exp.is_Number and abs(p.exp) >= 64 and not p.base.is_Symbol
                                           for p in sp.sympify(e).atoms(sp.Pow))]
    assert given and not high_powers
