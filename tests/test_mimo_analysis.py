"""MIMO analysis (vector relative degree, decoupling matrix, zero dynamics) against independent SymPy computations
(Lie derivatives from sympy.Matrix.jacobian, not the DAG), a textbook arm and derivations by hand."""
from __future__ import annotations

import dataclasses
import json

import mpmath
import numpy as np
import pytest
import sympy as sp

from toolchain.analysis import Analysis, analysis_json, analyze
from toolchain.cli import main
from toolchain.errors import PlantError
from toolchain.mimo.analysis import MimoAnalysis, _analyze_mimo
from toolchain.mimo.analysis_report import mimo_analysis_text
from toolchain.normal_form import AnalysisLimits, within_limits
from toolchain.spec import PlantSpec, load_plant

from conftest import PLANTS


def mimo_plant(name: str, states: str, inputs: str, f: list[str], g: dict[str, list[str]], h: list[str],
               parameters: dict[str, float] | None = None, x0: dict[str, float] | None = None,
               internal: list[str] | None = None) -> PlantSpec:
    """A MIMO PlantSpec written by hand, as the reader builds it (real symbols, g one column per input)."""
    names = {s: sp.Symbol(s, real=True) for s in [*states.split(), *inputs.split(), *(parameters or {})]}
    read = lambda text: sp.sympify(text, locals=names)  # noqa: E731
    xs = tuple(names[s] for s in states.split())
    return PlantSpec(
        file=f"{name}.yaml", name=name, description="", states=xs, inputs=tuple(names[u] for u in inputs.split()),
        outputs=tuple(f"y{i + 1}" for i in range(len(h))),
        parameters={names[p]: v for p, v in (parameters or {}).items()}, f=tuple(read(e) for e in f), g=(),
        h=tuple(read(e) for e in h), operating_point={x: (x0 or {}).get(str(x), 0.0) for x in xs},
        internal_coordinates=tuple(read(e) for e in internal) if internal is not None else None,
        design=None, simulation=None, lines={},
        g_columns=tuple(tuple(read(e) for e in g[u]) for u in inputs.split()))


def lie(expr: sp.Expr, field: sp.Matrix, states) -> sp.Expr:
    return (sp.Matrix([expr]).jacobian(list(states)) * field)[0]


def sympy_zero(expr: sp.Expr, plant: PlantSpec) -> bool:
    """Zero by simplify, asked only where a random point does not already show a nonzero value."""
    point = dict(zip([*plant.states, *plant.parameters], np.random.default_rng(5).uniform(0.5, 1.5, size=99)))
    return abs(complex(sp.sympify(expr).evalf(subs=point))) < 1e-12 and sp.simplify(expr) == 0


def sympy_normal_form(plant: PlantSpec):
    """(r_i, b rows, a) from SymPy alone: L_gj L_f^k h_i by Matrix.jacobian, zero by simplify."""
    f = sp.Matrix(plant.f)
    columns = [sp.Matrix(c) for c in plant.g_columns]
    degrees, b, a = [], [], []
    for h in plant.h:
        d = h
        for k in range(len(plant.states)):
            row = [lie(d, g, plant.states) for g in columns]
            if not all(sympy_zero(e, plant) for e in row):
                degrees.append(k + 1)
                b.append(row)
                a.append(lie(d, f, plant.states))
                break
            d = lie(d, f, plant.states)
        else:
            degrees.append(None)
    return degrees, b, a


def read_back(text: str, plant: PlantSpec) -> sp.Expr:
    names = {str(s): s for s in (*plant.states, *plant.parameters)}
    return sp.sympify(text, locals=names)


def nominal(plant: PlantSpec, expr: sp.Expr, point) -> float:
    return float(expr.subs(dict(zip(plant.states, point))).subs(plant.parameters))


def assert_matches_sympy(plant: PlantSpec, out: dict) -> None:
    """The printed b and a equal SymPy's at 8 random states and parameter values (to 1e-11 of their size)."""
    degrees, b, a = sympy_normal_form(plant)
    assert out["relative_degree"] == degrees
    printed = [read_back(t, plant) for t in [*(t for row in out["b"] for t in row), *out["a"]]]
    expected = [*(e for row in b for e in row), *a]
    symbols = [*plant.states, *plant.parameters]
    rng = np.random.default_rng(11)
    for point in rng.uniform(0.5, 1.5, size=(8, len(symbols))):
        values = dict(zip(symbols, point))
        for text, value in zip(printed, expected):
            x, y = float(text.evalf(subs=values)), float(sp.sympify(value).evalf(subs=values))
            assert x == pytest.approx(y, rel=1e-11, abs=1e-11), (text, value)


# ------------------------------------------------------------------ the two-link arm: b(x) = M(q)^-1

ARM_PARAMETERS = {"m1": 1.2, "m2": 0.8, "l1": 0.5, "lc1": 0.25, "lc2": 0.2, "I1": 0.03, "I2": 0.02,
                  "g0": 9.81, "b1": 0.1, "b2": 0.05}


def arm_matrices(q1, q2, dq1, dq2, m1, m2, l1, lc1, lc2, I1, I2, g0, b1, b2, cos=sp.cos, sin=sp.sin):
    """Spong, Hutchinson and Vidyasagar, Robot Modeling and Control (2006), Sec. 7.4.2 (planar elbow arm):
    D(q) q'' + C(q, q') q' + phi(q) = tau, plus viscous friction diag(b1, b2) q'."""
    d11 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * cos(q2)) + I1 + I2
    d12 = m2 * (lc2**2 + l1 * lc2 * cos(q2)) + I2
    d22 = m2 * lc2**2 + I2
    h = -m2 * l1 * lc2 * sin(q2)
    c_dq = [h * dq2 * dq1 + h * (dq1 + dq2) * dq2, -h * dq1**2]
    phi = [(m1 * lc1 + m2 * l1) * g0 * cos(q1) + m2 * lc2 * g0 * cos(q1 + q2), m2 * lc2 * g0 * cos(q1 + q2)]
    rest = [c_dq[0] + phi[0] + b1 * dq1, c_dq[1] + phi[1] + b2 * dq2]
    return [[d11, d12], [d12, d22]], rest


def two_link_arm() -> PlantSpec:
    names = {s: sp.Symbol(s, real=True) for s in ["q1", "q2", "dq1", "dq2", *ARM_PARAMETERS]}
    d, rest = arm_matrices(*names.values())
    d_inverse = sp.Matrix(d).inv()
    acceleration = d_inverse * -sp.Matrix(rest)
    return mimo_plant("two_link_arm", "q1 q2 dq1 dq2", "tau1 tau2", ["dq1", "dq2", *map(str, acceleration)],
                      {u: ["0", "0", str(d_inverse[0, j]), str(d_inverse[1, j])] for j, u in enumerate(["tau1", "tau2"])},
                      ["q1", "q2"], ARM_PARAMETERS, {"q1": -1.2, "q2": 0.6})


def test_two_link_arm_decoupling_matrix_is_the_inverse_inertia_matrix():
    plant = two_link_arm()
    analysis = analyze(plant)
    assert isinstance(analysis, MimoAnalysis)
    out = analysis.to_json()
    assert out["relative_degree"] == [2, 2] and out["well_defined"] is True
    assert out["output_derivatives"] == [["q1", "dq1"], ["q2", "dq2"]]
    assert out["zero_dynamics"] == {"eigenvalues": [], "classification": "none"}
    assert_matches_sympy(plant, out)
    rng = np.random.default_rng(7)
    points = rng.uniform(-3, 3, size=(20, 4))
    b = analysis.b_function()(points)
    assert b.shape == (20, 2, 2)
    for point, b_x in zip(points, b):                # numpy's inverse of D(q) at each point, not SymPy's
        d, _ = arm_matrices(*point, *ARM_PARAMETERS.values(), cos=np.cos, sin=np.sin)
        assert np.allclose(b_x, np.linalg.inv(np.array(d, dtype=float)), rtol=1e-12, atol=0)
    d0, _ = arm_matrices(-1.2, 0.6, 0, 0, *ARM_PARAMETERS.values(), cos=np.cos, sin=np.sin)
    assert out["det_b_at_operating_point"] == pytest.approx(1 / np.linalg.det(np.array(d0)), rel=1e-12)
    assert np.allclose(out["b_at_operating_point"], np.linalg.inv(np.array(d0)), rtol=1e-12, atol=0)


def test_two_link_arm_text_shows_the_decoupling_matrix_and_normal_form():
    text = mimo_analysis_text(analyze(two_link_arm()))
    assert "Vector relative degree (r1, r2) = (2, 2), sum 4 of n = 4" in text
    assert "well defined at the operating point, det b(x0) = " in text
    assert "  b12(x) = " in text and "  z2_2' = a2(x) + b21(x) tau1 + b22(x) tau2" in text
    assert "Zero dynamics: none (sum r_i = n" in text


# ------------------------------------------------------------------ vector relative degree (1, 2)

def test_relative_degree_one_and_two_with_a_coupled_decoupling_matrix():
    plant = mimo_plant("mixed", "x1 x2 x3", "u1 u2",
                       ["x2 + sin(x3)", "x3 - x1", "-x1*x2"],
                       {"u1": ["1", "0", "x2"], "u2": ["0", "0", "1 + x1**2"]},
                       ["x1", "x2"], x0={"x1": 0.5, "x2": -0.3})
    out = analyze(plant).to_json()
    assert out["relative_degree"] == [1, 2]
    assert_matches_sympy(plant, out)
    b0 = np.array(out["b_at_operating_point"])
    assert np.array_equal(b0, [[1.0, 0.0], [-1.3, 1.25]])    # by hand: y2'' = x3' - x1', b = [[1, 0], [x2 - 1, 1 + x1^2]]
    assert out["det_b_at_operating_point"] == 1.25
    assert out["zero_dynamics"]["classification"] == "none"


# ------------------------------------------------------------------ internal dynamics: n - sum r = 1

def internal_plant(c: float, internal=None, x0=None) -> PlantSpec:
    """x1' = x3 + u1, x2' = -x2 + x1 x3 + u2, x3' = -c x3 + x1 + x2^2 + x1 u1; y = (x1, x2).
    By hand: r = (1, 1); on y = 0, y' = 0: u1 = -x3, u2 = 0, so x3' = -c x3 and eta = x3 - x1^2/2
    (L_g eta = 0) moves with eta' = -c eta: one eigenvalue -c."""
    return mimo_plant("internal", "x1 x2 x3", "u1 u2", ["x3", "-x2 + x1*x3", "-c*x3 + x1 + x2**2"],
                      {"u1": ["1", "0", "x1"], "u2": ["0", "1", "0"]}, ["x1", "x2"], {"c": c},
                      x0=x0, internal=internal)


def test_zero_dynamics_with_given_internal_coordinate_against_the_hand_derivation():
    out = analyze(internal_plant(2.0, internal=["x3 - x1**2/2"])).to_json()
    assert out["relative_degree"] == [1, 1] and out["well_defined"]
    assert out["internal_coordinates"] == ["-x1**2/2 + x3"] and out["internal_coordinates_source"] == "given"
    c, eta1 = sp.Symbol("c", real=True), sp.Symbol("eta1", real=True)
    assert sp.simplify(sp.sympify(out["zero_dynamics"]["equations"][0], locals={"c": c, "eta1": eta1}) + c * eta1) == 0
    assert out["zero_dynamics"]["eigenvalues"] == [[pytest.approx(-2.0, abs=1e-12), 0.0]]
    assert out["zero_dynamics"]["classification"] == "minimum_phase"
    assert out["jacobian_det"] == "1"


def test_zero_dynamics_without_coordinates_still_classified_and_unstable_for_negative_c():
    analysis = analyze(internal_plant(-0.5))     # g depends on x1: no constant null-space coordinate exists
    assert analysis.internal_coordinates_source == "unknown"
    assert analysis.zero_dynamics.eigenvalues == (pytest.approx(0.5, abs=1e-12),)
    assert analysis.zero_dynamics.classification == "non_minimum_phase"
    assert "eta: internal coordinates not known" in mimo_analysis_text(analysis)


def test_internal_coordinate_that_sees_an_input_is_an_error_at_the_key():
    with pytest.raises(PlantError) as caught:
        analyze(internal_plant(2.0, internal=["x3"]))            # L_g(u1) x3 = x1
    assert caught.value.key == "internal_coordinates[0]" and "L_g(u1) eta1 = x1" in str(caught.value)


def test_zero_dynamics_with_the_outputs_held_at_nonzero_values():
    """Held at y = (1, 1/2): by hand u1 = -x3 - 0 ... x3' = -c x3 + 1 + 1/4 + x1 u1 with x1 u1 = -x3 (y1' = 0),
    so with eta = x3 - x1^2/2 = x3 - 1/2: eta' = -(c + 1)(eta + 1/2) + 5/4, eigenvalue -(c + 1)."""
    plant = mimo_plant("held", "x1 x2 x3", "u1 u2", ["x3", "-x2 + x1*x3", "-c*x3 + x1 + x2**2"],
                       {"u1": ["1", "0", "x1"], "u2": ["0", "1", "0"]}, ["x1", "x2"], {"c": 2.0},
                       x0={"x1": 1.0, "x2": 0.5}, internal=["x3 - x1**2/2"])
    out = analyze(plant).to_json()
    c, eta1 = sp.Symbol("c", real=True), sp.Symbol("eta1", real=True)
    expected = -(c + 1) * (eta1 + sp.Rational(1, 2)) + sp.Rational(5, 4)
    assert sp.simplify(sp.sympify(out["zero_dynamics"]["equations"][0], locals={"c": c, "eta1": eta1}) - expected) == 0
    assert out["zero_dynamics"]["eigenvalues"] == [[pytest.approx(-3.0, abs=1e-12), 0.0]]
    assert out["zero_dynamics"]["output_value"] == [1.0, 0.5]
    assert "outputs held at their operating-point values y1 = 1, y2 = 1/2" in mimo_analysis_text(analyze(plant))


def test_internal_coordinate_found_from_the_null_space_of_constant_columns():
    """g1 = e1, g2 = e2 (constant): eta = x3 is found; x3' = x1 x2 - x3 on y = 0 gives eta' = -eta."""
    plant = mimo_plant("found", "x1 x2 x3", "u1 u2", ["x2*x3", "sin(x3)", "x1*x2 - x3"],
                       {"u1": ["1", "0", "0"], "u2": ["0", "1", "0"]}, ["x1", "x2"])
    out = analyze(plant).to_json()
    assert out["internal_coordinates"] == ["x3"] and out["internal_coordinates_source"] == "found"
    assert out["zero_dynamics"]["equations"] == ["-eta1"]
    assert out["zero_dynamics"]["eigenvalues"] == [[-1.0, 0.0]]


# ------------------------------------------------------------------ not well defined, no relative degree

def unicycle() -> PlantSpec:
    return mimo_plant("unicycle", "px py th", "v w", ["0", "0", "0"],
                      {"v": ["cos(th)", "sin(th)", "0"], "w": ["0", "0", "1"]}, ["px", "py"], x0={"th": 0.3})


def test_unicycle_with_position_outputs_is_not_well_defined_with_the_reason():
    analysis = analyze(unicycle())
    out = analysis.to_json()
    assert out["relative_degree"] == [1, 1] and out["well_defined"] is False
    assert out["b"] == [["cos(th)", "0"], ["sin(th)", "0"]]
    assert out["det_b_at_operating_point"] == 0.0
    assert "singular at the operating point and at every other x" in analysis.reason
    assert analysis.reason in out["warnings"]
    text = mimo_analysis_text(analysis)
    assert f"NOT well defined: {analysis.reason}" in text
    assert "eigenvalues" not in out["zero_dynamics"] and out["zero_dynamics"]["classification"] == "inconclusive"


def test_an_output_that_never_sees_an_input_has_no_relative_degree():
    plant = mimo_plant("blind", "x1 x2 x3", "u1 u2", ["x2", "-x1", "-x3"],
                       {"u1": ["0", "1", "0"], "u2": ["1", "0", "0"]}, ["x1", "x3"])
    analysis = analyze(plant)
    out = analysis.to_json()
    assert out["relative_degree"] is None and out["well_defined"] is False and out["b"] is None
    assert analysis.output_relative_degrees == (1, None)
    assert "y2 = x3 never sees an input" in analysis.reason
    assert "Vector relative degree: none (r1 = 1, r2 = none)" in mimo_analysis_text(analysis)
    with pytest.raises(ValueError, match="no decoupling matrix"):
        analysis.b_function()


def test_det_b_near_zero_is_decided_in_60_digits():
    """b = [[1 + x3, 1], [1, 1]]: det b = x3, 1e-20 at the operating point: 0 in double, resolved in 60 digits."""
    def plant(x3):
        return mimo_plant("tiny", "x1 x2 x3", "u1 u2", ["0", "0", "-x3"],
                          {"u1": ["1 + x3", "1", "0"], "u2": ["1", "1", "0"]}, ["x1", "x2"], x0={"x3": x3})
    analysis = analyze(plant(1e-20))
    assert analysis.well_defined and analysis.det_b_at_operating_point == pytest.approx(float(mpmath.mpf(1e-20)), rel=1e-12)
    assert analysis.zero_dynamics.eigenvalues == (pytest.approx(-1.0),)
    singular = analyze(plant(0.0))
    assert not singular.well_defined and singular.det_b_at_operating_point == 0.0
    assert singular.reason.startswith("det b(x0) = 0: the decoupling matrix is singular at the operating point")


# ------------------------------------------------------------------ SISO: the same answers by both paths

@pytest.mark.parametrize("name", ["third_order", "motor_shaft", "pneumatic_servo", "flexible_joint"])
def test_the_mimo_path_on_a_siso_plant_agrees_with_the_siso_analysis(name):
    plant = load_plant(PLANTS / f"{name}.yaml")
    siso = analyze(plant)
    assert isinstance(siso, Analysis)
    mimo = within_limits(plant, AnalysisLimits(), _analyze_mimo)     # g_columns = (g,) for a SISO plant
    siso_out, mimo_out = analysis_json(siso), mimo.to_json()
    assert mimo_out["relative_degree"] == [siso_out["relative_degree"]]
    assert mimo_out["output_derivatives"] == [siso_out["output_derivatives"]]
    assert mimo_out["a"] == [siso_out["a"]] and mimo_out["b"] == [[siso_out["b"]]]
    assert mimo_out["det_b_at_operating_point"] == siso_out["b_at_operating_point"]
    for key in ("internal_coordinates", "jacobian_det", "internal_coordinates_source"):
        assert mimo_out.get(key) == siso_out.get(key)
    assert mimo_out["zero_dynamics"].get("equations") == siso_out["zero_dynamics"].get("equations")
    assert mimo.zero_dynamics.eigenvalues == siso.zero_dynamics.eigenvalues
    assert mimo.zero_dynamics.classification == siso.zero_dynamics.classification


# ------------------------------------------------------------------ the plant files of plants/

def test_the_arm_file_decoupling_matrix_is_the_inverse_of_spongs_inertia_matrix():
    plant = load_plant(PLANTS / "two_link_arm.yaml")
    analysis = analyze(plant)
    assert analysis.relative_degree == (2, 2) and analysis.well_defined
    values = {str(p): v for p, v in plant.parameters.items()}
    arguments = [values[k] for k in ARM_PARAMETERS]
    points = np.random.default_rng(3).uniform(-3, 3, size=(20, 4))
    for point, b_x in zip(points, analysis.b_function()(points)):
        d, _ = arm_matrices(*point, *arguments, cos=np.cos, sin=np.sin)
        assert np.allclose(b_x, np.linalg.inv(np.array(d, dtype=float)), rtol=1e-12, atol=0)


def quadruple_tank_zeros(plant: PlantSpec) -> np.ndarray:
    """Johansson (2000), Sec. III: det G(s) = 0 where (1 + s T3)(1 + s T4) = (1 - gamma1)(1 - gamma2)/(gamma1 gamma2),
    T_i = A_i / a_i sqrt(2 h_i / g) at the operating point."""
    p = {str(k): v for k, v in plant.parameters.items()}
    x0 = {str(k): v for k, v in plant.operating_point.items()}
    t3, t4 = (p[f"A{i}"] / p[f"a{i}"] * np.sqrt(2 * x0[f"h{i}"] / p["g0"]) for i in (3, 4))
    ratio = (1 - p["gamma1"]) * (1 - p["gamma2"]) / (p["gamma1"] * p["gamma2"])
    return np.sort(np.roots([t3 * t4, t3 + t4, 1 - ratio]))


@pytest.mark.parametrize("gammas, classification", [((0.70, 0.60), "minimum_phase"),      # P- of the file
                                                     ((0.43, 0.34), "non_minimum_phase")])  # Johansson's P+
def test_quadruple_tank_zero_dynamics_are_johanssons_transmission_zeros(gammas, classification):
    plant = load_plant(PLANTS / "quadruple_tank.yaml")
    names = {str(p): p for p in plant.parameters}
    plant = dataclasses.replace(plant, parameters={**plant.parameters, names["gamma1"]: gammas[0],
                                                   names["gamma2"]: gammas[1]})
    analysis = analyze(plant)
    assert analysis.relative_degree == (1, 1) and analysis.well_defined
    assert analysis.internal_coordinates_source == "given" and len(analysis.zero_dynamics.equations) == 2
    eigenvalues = np.array([v.real for v in analysis.zero_dynamics.eigenvalues])
    assert all(v.imag == 0 for v in analysis.zero_dynamics.eigenvalues)
    assert np.allclose(eigenvalues, quadruple_tank_zeros(plant), rtol=1e-9, atol=0)
    assert analysis.zero_dynamics.classification == classification


def test_analyze_command_on_the_unicycle_reports_not_well_defined(capsys):
    path = str(PLANTS / "unicycle.yaml")
    assert main(["analyze", path, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["relative_degree"] == [1, 1] and out["well_defined"] is False
    assert main(["analyze", path]) == 0
    assert capsys.readouterr().out == mimo_analysis_text(analyze(load_plant(path)))


# ------------------------------------------------------------------ random plants against SymPy

def random_plant(rng: np.random.Generator, index: int) -> PlantSpec:
    """3 states, 2 inputs: polynomial and sine terms, many zero entries in g (so r_i > 1 and blind outputs occur)."""
    terms = ["x1", "x2", "x3", "x1*x2", "x3**2", "sin(x1)", "cos(x2)*x3", "1"]

    def expression(zero_share: float) -> str:
        if rng.random() < zero_share:
            return "0"
        chosen = rng.choice(terms, size=rng.integers(1, 3), replace=False)
        return " + ".join(f"{rng.integers(-3, 4) or 1}*{t}" for t in chosen)

    f = [expression(0.2) for _ in range(3)]
    g = {u: [expression(0.7) for _ in range(3)] for u in ("u1", "u2")}
    h = [str(s) for s in rng.choice(["x1", "x2", "x3", "x1 + x2", "x2*x3"], size=2, replace=False)]
    x0 = {f"x{i}": float(v) for i, v in enumerate(rng.uniform(-1, 1, size=3).round(2), start=1)}
    return mimo_plant(f"random{index}", "x1 x2 x3", "u1 u2", f, g, h, x0=x0)


def closed_loop_jacobian(plant: PlantSpec, b, a) -> np.ndarray:
    """d/dx of f + sum_j g_j u*_j, u* = -b^-1 a (SymPy), at the operating point."""
    u = -sp.Matrix(b).inv() * sp.Matrix(a)
    closed = sp.Matrix(plant.f) + sum((sp.Matrix(c) * u[j] for j, c in enumerate(plant.g_columns)), sp.zeros(3, 1))
    return np.array(closed.jacobian(list(plant.states)).subs(plant.operating_point), dtype=float)


def test_random_plants_relative_degree_and_decoupling_matrix_against_sympy():
    rng = np.random.default_rng(20261216)
    kinds = set()
    for index in range(12):
        plant = random_plant(rng, index)
        analysis = analyze(plant)
        degrees, b, _ = sympy_normal_form(plant)
        assert analysis.output_relative_degrees == tuple(degrees), plant
        if None in degrees:
            assert analysis.relative_degree is None and not analysis.well_defined
            kinds.add("blind")
            continue
        assert_matches_sympy(plant, analysis.to_json())
        at_x0 = sp.Matrix(b).subs({x: sp.Rational(repr(v)) for x, v in plant.operating_point.items()})   # exact
        assert np.allclose(np.array(analysis.b_at_operating_point, dtype=float), np.array(at_x0, dtype=float),
                           rtol=1e-12, atol=1e-15)
        det0 = sp.simplify(at_x0.det())
        assert analysis.well_defined == (det0 != 0)
        assert analysis.det_b_at_operating_point == pytest.approx(float(det0), rel=1e-12, abs=0)
        if analysis.well_defined and sum(degrees) < 3:
            # the closed loop under u* = -b^-1 a keeps z' = (z2, ..., 0): its Jacobian has sum r_i zero eigenvalues
            # on dz/dx, and the others are the zero dynamics' (same characteristic polynomial)
            jacobian = closed_loop_jacobian(plant, b, sympy_normal_form(plant)[2])
            expected = np.poly(np.linalg.eigvals(jacobian))
            found = np.poly([*analysis.zero_dynamics.eigenvalues, *[0.0] * sum(degrees)])
            assert np.allclose(found, expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())
            kinds.add("zero dynamics")
        kinds.add((tuple(degrees), analysis.well_defined))
    assert {"blind", "zero dynamics", ((1, 1), False), ((2, 1), False)} <= kinds   # what the draws cover


def test_the_analysis_bounds_hold_for_a_mimo_plant():
    with pytest.raises(PlantError) as caught:
        analyze(load_plant(PLANTS / "two_link_arm.yaml"), AnalysisLimits(max_nodes=50))
    assert caught.value.key == "f" and "more than 50 expression nodes" in str(caught.value)
