"""The CasADi reference: SymPy translation, plant integrator, discrete law, reference model."""
from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
import sympy as sp

from toolchain.design import Design
from toolchain.errors import PlantError
from toolchain.expr import FUNCTIONS, parse_expression
from toolchain.plant_model import make_integrator, output_function, plant_function, sympy_to_casadi
from toolchain.reference import law_state_layout, reference_law, reference_model_response
from toolchain.spec import load_plant, parse_plant
from conftest import paper_design

PAPER_PLANT = "plants/third_order.yaml"
RNG = np.random.default_rng(20240611)




# ---------------------------------------------------------------- sympy_to_casadi

a, b, c = sp.symbols("a b c", real=True)
# (expression, sampler of (a, b, c)) -- c > 0, |b| < 1 keep every function in its real domain
EXPRESSIONS = [
    sp.sin(a), sp.cos(a), sp.tan(a), sp.asin(b), sp.acos(b), sp.atan(a), sp.atan2(a, b),
    sp.sinh(a), sp.cosh(a), sp.tanh(a), sp.exp(a), sp.log(c), sp.sqrt(c), sp.Abs(a), sp.sign(a),
    a ** 3, a ** -2, 1 / a, c ** sp.Rational(1, 3), c ** sp.Rational(-1, 2), c ** sp.Rational(5, 2),
    c ** a, a * b + 2 * sp.pi, sp.Rational(3, 7) * a - sp.Float("1.5e-3") * b, sp.E * a,
    sp.exp(1) + sp.pi ** 2, sp.Integer(7),
    (a ** 2 + sp.sin(b) * sp.exp(-c)) / (1 + c ** 2) - sp.atan2(sp.cos(a), c) * sp.sqrt(c + a ** 2),
]


def _points(count: int) -> list[tuple[float, float, float]]:
    return [(RNG.uniform(-3, 3), RNG.uniform(-0.99, 0.99), RNG.uniform(0.01, 5)) for _ in range(count)]


@pytest.mark.parametrize("expr", EXPRESSIONS, ids=str)
def test_sympy_to_casadi_matches_sympy_numerics(expr):
    x = ca.SX.sym("x", 3)
    value = sympy_to_casadi(expr, {a: x[0], b: x[1], c: x[2]})
    function = ca.Function("f", [x], [value])
    for point in _points(20):
        expected = float(expr.subs(dict(zip((a, b, c), point))).evalf(30))
        assert float(function(point)) == pytest.approx(expected, rel=1e-13, abs=1e-13)


def test_sympy_to_casadi_accepts_mx_and_returns_floats_for_constants():
    x = ca.MX.sym("x")
    function = ca.Function("f", [x], [sympy_to_casadi(sp.sin(a) * a ** 2, {a: x})])
    assert float(function(0.7)) == pytest.approx(math.sin(0.7) * 0.49, rel=1e-15)
    assert sympy_to_casadi(sp.pi / 4, {}) == pytest.approx(math.pi / 4, rel=1e-16)


@pytest.mark.parametrize("name", sorted(FUNCTIONS))
def test_every_function_of_the_plant_syntax_translates(name):
    """What the safe parser can produce, the walker can translate (the plant file's function list)."""
    symbols = {"p": sp.Symbol("p", real=True), "q": sp.Symbol("q", real=True)}
    arity, _ = FUNCTIONS[name]
    text = f"{name}(p, q) * 2 - pi" if arity == 2 else f"{name}(q) / 3 + p**2"
    expr = parse_expression(text, symbols)
    x = ca.SX.sym("x", 2)
    function = ca.Function("f", [x], [sympy_to_casadi(expr, {symbols["p"]: x[0], symbols["q"]: x[1]})])
    for _ in range(10):
        point = (RNG.uniform(-2, 2), RNG.uniform(0.05, 0.95))
        expected = float(expr.subs({symbols["p"]: point[0], symbols["q"]: point[1]}).evalf(30))
        assert float(function(point)) == pytest.approx(expected, rel=1e-13, abs=1e-13)


@pytest.mark.parametrize("expr", [sp.floor(a), sp.Function("unknown")(a), sp.I * a, sp.besselj(0, a)], ids=str)
def test_sympy_to_casadi_rejects_what_it_does_not_know(expr):
    with pytest.raises(PlantError, match="cannot translate"):
        sympy_to_casadi(expr, {a: ca.SX.sym("a")})


def test_sympy_to_casadi_names_a_missing_symbol():
    with pytest.raises(PlantError, match="no value for the symbol b"):
        sympy_to_casadi(a + b, {a: ca.SX.sym("a")})


def test_sympy_to_casadi_rejects_strings():
    with pytest.raises(TypeError):
        sympy_to_casadi("a + 1", {a: ca.SX.sym("a")})


# ---------------------------------------------------------------- the plant

def test_plant_function_is_the_papers_eq_25():
    plant = load_plant(PAPER_PLANT)
    xdot, output = plant_function(plant), output_function(plant)
    for _ in range(20):
        x1, x2, x3, u = RNG.uniform(-2, 2, 4)
        expected = [x3 - x2 ** 3, -x2 - u, x1 ** 2 - x3 + u]
        np.testing.assert_allclose(np.array(xdot([x1, x2, x3], u)).ravel(), expected, rtol=1e-15, atol=1e-15)
        assert float(output([x1, x2, x3])) == x1


PARAMETRIC = """
name: lag
states: [x]
inputs: [u]
outputs: [y]
parameters: {k: 2.0, gain: 0.5}
f: [-k * x]
g: [gain]
h: [3 * x]
"""


def test_parameters_take_nominal_or_overridden_values():
    plant = parse_plant(PARAMETRIC, "lag.yaml")
    assert float(plant_function(plant)(1.5, 4.0)) == pytest.approx(-2.0 * 1.5 + 0.5 * 4.0, rel=1e-15)
    assert float(plant_function(plant, {"k": 1.0})(1.5, 4.0)) == pytest.approx(-1.5 + 2.0, rel=1e-15)
    assert float(output_function(plant, {"gain": 9.0})(1.5)) == pytest.approx(4.5, rel=1e-15)
    with pytest.raises(PlantError) as info:
        plant_function(plant, {"mass": 1.0})
    assert info.value.key == "parameters" and "mass" in info.value.message and info.value.line == 6


FIRST_ORDER = PARAMETRIC.replace("parameters: {k: 2.0, gain: 0.5}\n", "").replace("-k * x", "-x") \
    .replace("[gain]", "[1]").replace("3 * x", "x")
DOUBLE_INTEGRATOR = """
name: double_integrator
states: [p, v]
inputs: [u]
outputs: [y]
f: [v, 0]
g: [0, 1]
h: [p]
"""


# Error allowed per sample, relative to max(1, |x|): CVODES runs at reltol 1e-10 (its global error
# over one sample may exceed the local tolerance a few times); RK4 with substeps is exact for the
# double integrator (a cubic in time) and within rounding of the exponential for the lag.
PER_SAMPLE_TOLERANCE = {"cvodes": 1e-9, "rk4": 1e-13}


def _lag_exact(x: float, u: float, sample_time: float) -> np.ndarray:
    decay = math.exp(-sample_time)
    return np.array([decay * x + (1 - decay) * u])


def _double_integrator_exact(state: np.ndarray, u: float, sample_time: float) -> np.ndarray:
    p, v = state
    return np.array([p + v * sample_time + u * sample_time ** 2 / 2, v + u * sample_time])


CLOSED_FORMS = {
    "lag": (FIRST_ORDER, 1, 0.01, 10, lambda x, u, ts: _lag_exact(x[0], u, ts)),
    "double_integrator": (DOUBLE_INTEGRATOR, 2, 0.05, 4, _double_integrator_exact),
}


@pytest.mark.parametrize("method", ["cvodes", "rk4"])
@pytest.mark.parametrize("case", sorted(CLOSED_FORMS))
def test_integrator_one_sample_matches_closed_form(case, method):
    """x' = -x + u and p' = v, v' = u with u held over the sample, from random states."""
    text, n, sample_time, substeps, exact = CLOSED_FORMS[case]
    step = make_integrator(parse_plant(text), sample_time, method, substeps)
    for _ in range(100):
        x, u = RNG.uniform(-5, 5, n), RNG.uniform(-5, 5)
        error = np.abs(np.array(step(x, u)).ravel() - exact(x, u, sample_time))
        assert np.all(error <= PER_SAMPLE_TOLERANCE[method] * np.maximum(1.0, np.abs(x)))


@pytest.mark.parametrize("case", sorted(CLOSED_FORMS))
def test_rk4_trajectory_matches_closed_form_to_1e_9(case):
    text, n, sample_time, substeps, exact = CLOSED_FORMS[case]
    step = make_integrator(parse_plant(text), sample_time, "rk4", substeps)
    numeric = exact_state = np.full(n, 0.7)
    for u in RNG.uniform(-2, 2, 200):
        numeric = np.array(step(numeric, u)).ravel()
        exact_state = exact(exact_state, u, sample_time)
        assert np.all(np.abs(numeric - exact_state) < 1e-9)


def test_integrator_rejects_unknown_method():
    with pytest.raises(ValueError, match="cvodes"):
        make_integrator(parse_plant(FIRST_ORDER), 0.01, "euler")


# ---------------------------------------------------------------- the discrete law

class ErrataLaw:
    """ERRATA.md written out independently: histories indexed by sample number, 0 before the start."""

    def __init__(self, design: Design):
        self.design = design
        self.zhat = [0.0] * design.relative_degree
        self.u: dict[int, float] = {}
        self.w: dict[int, float] = {}
        self.k = 0                     # samples accepted so far (a rejected sample does not count)

    def step(self, y: float, r: float) -> float:
        if not (math.isfinite(y) and math.isfinite(r)):
            return self.u.get(self.k - 1, 0.0)
        D, k = self.design, self.k
        d, ds = D.tdc_delay_samples, D.tdo_delay_samples
        e = self.zhat[0] - y
        u = self.u.get(k - d, 0.0) + (1 / D.b_hat) * (
            -self.w.get(k - d, 0.0)
            + sum(D.reference_coefficients[i] * self.zhat[i] for i in range(D.relative_degree))
            + D.reference_gain * r)
        if D.input_limits is not None:
            u = min(max(u, D.input_limits[0]), D.input_limits[1])
        w = D.alpha * (self.w.get(k - ds, 0.0) - D.b_hat * self.u.get(k - ds, 0.0) + D.b_hat * u) \
            + D.tdo_gains[-1] * e
        n = D.relative_degree
        self.zhat = [self.zhat[i] + D.sample_time * (self.zhat[i + 1] + D.tdo_gains[i] * e) for i in range(n - 1)] \
            + [self.zhat[n - 1] + D.sample_time * w]
        self.u[k], self.w[k] = u, w
        self.k += 1
        return u


LAW_DESIGNS = {
    "paper": paper_design(),
    "r3_ds_longer_than_d_clipped": paper_design(
        relative_degree=3, reference_coefficients=(-6.0, -11.0, -6.0), reference_gain=6.0, b_hat=2.5,
        tdc_delay_samples=3, tdo_gains=(-30.0, -300.0, -1000.0), alpha=0.7, tdo_delay_samples=5,
        input_limits=(-0.4, 0.6), sample_time=0.002),
    "r1_equal_delays": paper_design(
        relative_degree=1, reference_coefficients=(-3.0,), reference_gain=3.0, tdc_delay_samples=2,
        tdo_gains=(-50.0,), tdo_delay_samples=2, input_limits=(-1.0, 1.0)),
}


@pytest.mark.parametrize("name", sorted(LAW_DESIGNS))
def test_reference_law_matches_an_independent_errata_implementation(name):
    design = LAW_DESIGNS[name]
    law = reference_law(design)
    layout = law_state_layout(design)
    independent = ErrataLaw(design)
    state = np.zeros(layout.size)
    ys = RNG.uniform(-1, 1, 400)
    rs = np.where(np.arange(400) < 200, 1.0, -0.5)
    ys[[37, 38, 150]] = [math.nan, math.inf, -math.inf]
    rs[[90, 300]] = [math.nan, math.inf]
    us = []
    for y, r in zip(ys, rs):
        u, state = law(state, y, r)
        u, state = float(u), np.array(state).ravel()
        expected = independent.step(y, r)
        assert abs(u - expected) <= 1e-12 * max(1.0, abs(expected))
        np.testing.assert_allclose(state[layout.zhat], independent.zhat, rtol=1e-12, atol=1e-12)
        assert state[layout.last_input] == u
        us.append(u)
    us = np.array(us)
    assert np.all(np.isfinite(us))
    for k in (37, 38, 90, 150, 300):              # a non-finite sample repeats the last input
        assert us[k] == us[k - 1]
    if design.input_limits is not None:           # the limits were really exercised
        assert np.isclose(us, design.input_limits[0]).sum() > 5
        assert np.isclose(us, design.input_limits[1]).sum() > 5
        assert us.min() >= design.input_limits[0] and us.max() <= design.input_limits[1]


def test_reference_law_state_is_unchanged_by_a_non_finite_sample():
    design = paper_design()
    law = reference_law(design)
    state = np.zeros(law_state_layout(design).size)
    for y in (0.1, 0.2, 0.3):
        _, state = law(state, y, 1.0)
    before = np.array(state).ravel()
    u, after = law(before, math.nan, 1.0)
    np.testing.assert_array_equal(np.array(after).ravel(), before)
    assert float(u) == before[law_state_layout(design).last_input]



def test_a_sample_whose_unclipped_input_overflows_is_dropped():
    """r = 1e308 makes b_m r = 4e308 = inf: the unclipped u is not finite, so the sample is dropped (state kept, the
    last applied u returned), as the generated code's guard does; clipping must not turn the overflow into an
    input at its limit."""
    design = paper_design(input_limits=(-3.0, 3.0))
    law = reference_law(design)
    state = np.zeros(law_state_layout(design).size)
    for y in (0.1, 0.2, 0.3):
        _, state = law(state, y, 1.0)
    before = np.array(state).ravel()
    u, after = law(before, 0.3, 1e308)
    np.testing.assert_array_equal(np.array(after).ravel(), before)
    assert float(u) == before[law_state_layout(design).last_input]

# ---------------------------------------------------------------- the reference model

@pytest.mark.parametrize("sample_time", [0.001, 0.5])
def test_reference_model_second_order_closed_form(sample_time):
    """y'' = -4 y - 2 y' + 4 r: wn = 2, zeta = 1/2; r steps 1 -> -0.5 at t = 1 (superposition)."""
    design = paper_design(sample_time=sample_time)
    t = np.arange(int(round(4.0 / sample_time))) * sample_time
    r = np.where(t < 1.0 - 1e-9, 1.0, -0.5)
    y0 = 0.3
    root3 = math.sqrt(3.0)

    def free(time):                    # from y0 with zero velocity, no input
        return np.exp(-time) * (np.cos(root3 * time) + np.sin(root3 * time) / root3)

    def unit_step(time):               # from rest, r = 1 (unit DC gain since b_m = -a_m1)
        return np.where(time >= 0, 1.0 - free(np.maximum(time, 0.0)), 0.0)

    expected = y0 * free(t) + unit_step(t) - 1.5 * unit_step(t - 1.0)
    np.testing.assert_allclose(reference_model_response(design, r, y0), expected, rtol=0, atol=1e-12)


def test_reference_model_first_order_closed_form():
    design = paper_design(relative_degree=1, reference_coefficients=(-5.0,), reference_gain=10.0, tdo_gains=(-50.0,))
    t = np.arange(3000) * design.sample_time
    expected = 2.0 + (-1.0 - 2.0) * np.exp(-5.0 * t)
    np.testing.assert_allclose(reference_model_response(design, np.ones(3000), -1.0), expected, rtol=0, atol=1e-12)
