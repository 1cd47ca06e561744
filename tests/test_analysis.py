"""Analysis against published answers (the paper, ERRATA, and the textbooks named in each plant file)."""
from __future__ import annotations

import math
import sys

import numpy as np
import pytest
import sympy as sp

from toolchain.analysis import analysis_json, analyze
from toolchain.analysis_report import analysis_text
from toolchain.dag import Graph
from toolchain.errors import PlantError
from toolchain.normal_form import AnalysisLimits, identically_zero
from toolchain.spec import load_plant, parse_plant

from conftest import MINIMAL, PLANTS, ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))                 # the dense-plant generator of the benchmark


def report(name: str) -> dict:
    return analysis_json(analyze(load_plant(PLANTS / f"{name}.yaml")))


def read_back(text: str, names: str) -> sp.Expr:
    """Read an expression string back with the plant's own names (sympify with locals, as documented)."""
    local = {n: sp.Symbol(n, real=True) for n in names.split()}
    return sp.sympify(text, locals=local)


def same(text: str, expected: str, names: str) -> bool:
    return sp.simplify(read_back(text, names) - read_back(expected, names)) == 0


def test_paper_plant_eq_25_to_28():
    out = report("third_order")
    names = "x1 x2 x3 eta1"
    assert out["relative_degree"] == 2 and out["well_defined"] is True
    assert same(out["output_derivatives"][0], "x1", names)
    assert same(out["output_derivatives"][1], "x3 - x2**3", names)          # Eq. (26)
    assert same(out["a"], "x1**2 + 3*x2**3 - x3", names)                    # Eq. (28)
    assert same(out["b"], "3*x2**2 + 1", names)                             # ERRATA: not 1 + 3 x2**3
    assert out["internal_coordinates"] == ["x2 + x3"]
    assert same(out["jacobian_det"], "-3*x2**2 - 1", names)
    assert same(out["zero_dynamics"]["equations"][0], "-eta1", names)       # ERRATA Eq. (27) on z = 0
    assert out["zero_dynamics"]["eigenvalues"] == [[-1.0, 0.0]]
    assert out["zero_dynamics"]["classification"] == "minimum_phase"


def test_paper_plant_finds_eta_without_being_told(tmp_path):
    text = (PLANTS / "third_order.yaml").read_text().replace("internal_coordinates: [x2 + x3]\n", "")
    out = analysis_json(analyze(parse_plant(text, "p.yaml")))
    assert out["internal_coordinates"] == ["x2 + x3"]          # null space of g^T, x1 rejected (singular)
    assert out["internal_coordinates_source"] == "found"
    assert same(out["zero_dynamics"]["equations"][0], "-eta1", "eta1")


def test_flexible_joint_relative_degree_n_and_builtin_names():
    out = report("flexible_joint")                              # Khalil Ex. 13.3: b = k/(I J)
    assert out["relative_degree"] == 4 and out["well_defined"]
    assert same(out["b"], "S/(I*J)", "S I J")
    assert out["zero_dynamics"]["classification"] == "none"
    assert "internal_coordinates" not in out


def test_ball_and_beam_not_well_defined():
    out = report("ball_and_beam")                               # Hauser, Sastry, Kokotovic 1992
    assert out["relative_degree"] == 3 and out["well_defined"] is False
    assert same(out["b"], "2*beta*x1*x4", "beta x1 x4")
    assert same(out["a"], "beta*(x2*x4**2 - gamma*cos(x3)*x4)", "beta gamma x2 x3 x4")
    assert any("not well defined" in w for w in out["warnings"])


def test_state_dependent_g():
    out = report("slotine_li_state_dependent")                  # Slotine and Li Example 6.2
    assert out["relative_degree"] == 2 and out["well_defined"]
    assert same(out["b"], "a*cos(2*x1)", "a x1")
    assert same(out["output_derivatives"][1], "-2*x1 + a*x2 + sin(x1)", "a x1 x2")


def test_cart_pole_non_minimum_phase():
    out = report("cart_pole")                                   # zeros +-sqrt(g/l) (Astrom and Murray)
    assert out["relative_degree"] == 2
    assert same(out["b"], "1/(M + m*sin(th)**2)", "M m th")
    zeros = sorted(v[0] for v in out["zero_dynamics"]["eigenvalues"])
    expected = math.sqrt(9.81 / 0.5)
    assert zeros == pytest.approx([-expected, expected], rel=1e-12)
    assert out["zero_dynamics"]["classification"] == "non_minimum_phase"


def test_cubic_zero_dynamics_inconclusive():
    out = report("cubic_internal_dynamics")                     # Slotine and Li Sec. 6.1.3: x2' = -x2**3
    assert out["relative_degree"] == 1
    assert out["internal_coordinates"] == ["x1 - x2"]
    assert same(out["zero_dynamics"]["equations"][0], "-eta1**3", "eta1")
    assert out["zero_dynamics"]["eigenvalues"] == [[0.0, 0.0]]
    assert out["zero_dynamics"]["classification"] == "inconclusive"


def test_input_never_reaches_output():
    text = MINIMAL.replace("f: [x2, -x1]", "f: [-x1, -x2]")
    out = analysis_json(analyze(parse_plant(text, "p.yaml")))
    assert out["relative_degree"] is None and out["well_defined"] is False


def test_relative_degree_is_generic_in_parameters():
    # b = (m - 1/2) is zero at the nominal m = 0.5 but not identically: relative degree 1, not well defined
    text = MINIMAL.replace("g: [0, 1]", "g: [m - 0.5, 1]") + "parameters: {m: 0.5}\n"
    out = analysis_json(analyze(parse_plant(text, "p.yaml")))
    assert out["relative_degree"] == 1 and out["well_defined"] is False


def test_hidden_zero_is_recognised():
    # L_g h = (x1 + 1)**2 - x1**2 - 2*x1 - 1 is identically zero although nothing cancels structurally
    text = MINIMAL.replace("g: [0, 1]", "g: [(x2 + 1)**2 - x2**2 - 2*x2 - 1, 1]")
    out = analysis_json(analyze(parse_plant(text, "p.yaml")))
    assert out["relative_degree"] == 2


def test_zero_test_never_calls_tiny_nonzero_zero():
    x = sp.Symbol("x", real=True)
    graph = Graph()
    samples = [{x: v} for v in (0.3, 0.7, 1.1)]
    tiny = graph.from_sympy(sp.Rational(1, 10**30) * x)            # small, but not zero
    assert identically_zero(graph, tiny, samples) == "nonzero"
    hidden = graph.from_sympy(sp.sin(x)**2 + sp.cos(x)**2 - 1)     # zero, rounding says ~1e-16
    assert identically_zero(graph, hidden, samples) == "zero"
    assert identically_zero(graph, graph.zero, samples) == "zero"


def test_bad_internal_coordinates_are_errors():
    path_text = (PLANTS / "third_order.yaml").read_text()
    with pytest.raises(PlantError, match="L_g eta1") as info:
        analyze(parse_plant(path_text.replace("[x2 + x3]", "[x2]"), "p.yaml"))
    assert info.value.key == "internal_coordinates[0]" and info.value.line is not None
    with pytest.raises(PlantError, match="singular"):
        analyze(parse_plant(path_text.replace("[x2 + x3]", "[x1]"), "p.yaml"))
    with pytest.raises(PlantError, match="n - r"):
        analyze(parse_plant(path_text.replace("[x2 + x3]", "[x2 + x3, x1]"), "p.yaml"))


def test_non_equilibrium_operating_point_warns():
    text = (PLANTS / "third_order.yaml").read_text().replace("internal_coordinates", "operating_point: {x1: 1}\ninternal_coordinates")
    out = analysis_json(analyze(parse_plant(text, "p.yaml")))
    assert any("not an equilibrium" in w for w in out["warnings"])


def test_b_function_matches_expression():
    analysis = analyze(load_plant(PLANTS / "third_order.yaml"))
    points = np.array([[0.0, 0.5, 1.0], [1.0, -2.0, 0.0]])
    assert analysis.b_function()(points) == pytest.approx(3 * points[:, 1] ** 2 + 1, rel=1e-15)


def test_undefined_at_operating_point_is_an_error():
    text = MINIMAL.replace("f: [x2, -x1]", "f: [x2, log(x1)]")
    with pytest.raises(PlantError, match="not defined") as info:
        analyze(parse_plant(text, "p.yaml"))
    assert info.value.key == "f[1]" and info.value.line == 5
    analyze(parse_plant(text + "operating_point: {x1: 1}\n", "p.yaml"))


def test_analysis_time_is_bounded():
    from toolchain.analysis import AnalysisLimits
    n = 40
    states = [f"x{i}" for i in range(1, n + 1)]
    f = [f"x{i + 1}*sin(x{i}) + x{i}**5" for i in range(1, n)] + [f"x{n}**5"]
    text = (f"name: big\nstates: [{', '.join(states)}]\ninputs: [u]\noutputs: [y]\n"
            f"f: [{', '.join(f)}]\ng: [{', '.join(['0'] * (n - 1) + ['1'])}]\nh: [x1]\n")
    with pytest.raises(PlantError, match="--max-seconds|--max-nodes"):
        analyze(parse_plant(text, "big.yaml"), AnalysisLimits(max_seconds=0.5))


def test_time_limit_survives_a_swallowed_alarm(monkeypatch):
    """A library's bare `except:` may eat the first alarm (mpmath has some): the alarm repeats until the
    analysis stops, and afterwards the timer is off and the previous SIGALRM handler is back."""
    import signal
    import time
    from toolchain import analysis as stage
    swallowed, finished = [], []

    def stubborn(*arguments):
        start = time.perf_counter()
        try:
            while time.perf_counter() < start + 5.0:
                pass
        except BaseException:     # noqa: B036 (what a bare except does)
            swallowed.append(True)
        while time.perf_counter() < start + 5.0:     # bounds the stand-in's work should the alarm not repeat
            pass
        finished.append(True)
        return "finished"

    monkeypatch.setattr(stage, "_analyze", stubborn)
    handler = signal.getsignal(signal.SIGALRM)
    with pytest.raises(PlantError, match="--max-seconds"):
        stage.analyze(parse_plant(MINIMAL, "demo.yaml"), stage.AnalysisLimits(max_seconds=0.2))
    assert swallowed and not finished              # the repeated alarm stopped the loop after the swallowed one
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0) and signal.getsignal(signal.SIGALRM) is handler


def test_time_limit_leaves_no_alarm_behind():
    """Found by review (fixed): with --max-seconds 1e-6 the first alarm came before the try block, so the
    repeating timer stayed armed and raised later, outside the analysis."""
    import signal
    import time
    from toolchain.analysis import AnalysisLimits
    handler = signal.getsignal(signal.SIGALRM)
    for _ in range(20):
        try:
            analyze(parse_plant(MINIMAL, "demo.yaml"), AnalysisLimits(max_seconds=1e-6))
        except PlantError as err:
            assert "--max-seconds" in err.message
        assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0) and signal.getsignal(signal.SIGALRM) is handler
    time.sleep(0.3)           # a stray alarm would raise here


def test_zero_test_with_a_high_power_is_not_fooled_by_its_magnitude():
    # found by fuzzing: L_g h = -1000 (x1**4096 - 1/sinh(3)) / (1e6 + (x1 + x2)**2) overflows at some
    # sample points and is ~1e-4 at others; it was called zero (the rounding bound of x**c was too loose)
    x1, x2 = sp.symbols("x1 x2", real=True)
    graph = Graph()
    expr = -1000 * (x1 ** 4096 - 1 / sp.sinh(3)) / (10 ** 6 + (x1 + x2) ** 2)
    samples = [{x1: v, x2: 0.0} for v in (0.15, 0.38, 1.02, -0.48, 1.12, 1.07)]
    assert identically_zero(graph, graph.from_sympy(expr), samples) == "nonzero"


# ----------------------------------------------------------------------------- kinks: sign and abs at 0

COULOMB_MOTOR = """\
name: coulomb_motor
description: a mass with Coulomb friction -c*sign(v), driven by a motor with current i; at rest
states: [p, v, i]
inputs: [u]
outputs: [y]
parameters: {c: 0.5, m: 2, k: 1}
f: [v, (k*i - c*sign(v))/m, -i]
g: [0, 0, 1]
h: [v]
"""


def test_coulomb_friction_at_rest():
    """Issue 13 item 6 (fixed): d sign(v)/dv reached a float conversion as DiracDelta(0) and crashed the
    analysis. Derivatives come from the DAG, where sign has derivative 0 and abs the derivative sign; at the
    kink the report says so. The position is an integrator the velocity does not see: eta = p, eta' = v = 0 on
    z = 0, eigenvalue 0."""
    analysis = analyze(parse_plant(COULOMB_MOTOR, "coulomb.yaml"))
    out = analysis_json(analysis)
    names = "p v i c m k eta1"
    assert out["relative_degree"] == 2 and out["well_defined"] and analysis.b_at_operating_point == 0.5
    assert same(out["output_derivatives"][1], "(k*i - c*sign(v))/m", names)
    assert same(out["b"], "k/m", names) and same(out["a"], "-k*i/m", names)     # the derivative of sign(v) is 0
    assert out["internal_coordinates"] == ["p"] and same(out["jacobian_det"], "k/m", names)
    assert same(out["zero_dynamics"]["equations"][0], "0", names)
    assert out["zero_dynamics"]["eigenvalues"] == [[0.0, 0.0]] and out["zero_dynamics"]["classification"] == "inconclusive"
    assert [w for w in out["warnings"] if w.startswith("sign(v) is at the kink")]
    assert "Dirac" not in str(out) + analysis_text(analysis)


def test_coulomb_friction_of_a_driven_mass():
    """The mass alone, F = -c*sign(v) + u, at rest: r = n = 2, a = -c*sign(v)/m, no zero dynamics."""
    text = COULOMB_MOTOR.replace("[p, v, i]", "[p, v]").replace("f: [v, (k*i - c*sign(v))/m, -i]", "f: [v, -c*sign(v)/m]")
    out = analysis_json(analyze(parse_plant(text.replace("g: [0, 0, 1]", "g: [0, 1/m]").replace("h: [v]", "h: [p]"), "c.yaml")))
    assert out["relative_degree"] == 2 and same(out["a"], "-c*sign(v)/m", "c m v") and same(out["b"], "1/m", "m")
    assert out["zero_dynamics"]["classification"] == "none" and not out["warnings"]


def test_graph_derivatives_of_sign_and_abs():
    """sign' = 0 and abs' = sign everywhere but at the kink, where `kinks` names the node; never DiracDelta."""
    x, y = sp.symbols("x y", real=True)
    graph = Graph()
    node = graph.from_sympy(sp.sign(x) * y + sp.Abs(x - 1))
    (dx, dy), = graph.jacobian([node], [x, y])
    assert graph.to_sympy(dx) == sp.sign(x - 1) and graph.to_sympy(dy) == sp.sign(x)
    assert [graph.to_sympy(k) for k in graph.kinks([node], {x: 0.0, y: 2.0})] == [sp.sign(x)]
    assert [graph.to_sympy(k) for k in graph.kinks([node], {x: 1.0, y: 2.0})] == [sp.Abs(x - 1)]
    assert graph.kinks([node], {x: 0.5, y: 2.0}) == []


# ----------------------------------------------------------------------------- the zero dynamics' output value

HELD_OUTPUT = """\
name: held_output
description: the internal state grows where y > 1 and decays where y < 1
states: [x1, x2]
inputs: [u]
outputs: [y]
f: [0, (x1 - 1)*x2]
g: [1, 0]
h: [x1]
"""


def test_zero_dynamics_at_the_operating_points_output():
    """Issue 12 item 8 (fixed): with y(x0) = 2 the equation was taken on y = 0 (eta1' = -eta1) and the eigenvalue
    at x0 (1: non minimum phase). Now both hold y at y(x0) = 2: eta1' = (2 - 1) eta1 = eta1, whose derivative at
    eta1 = x2(x0) = 0 is the eigenvalue."""
    analysis = analyze(parse_plant(HELD_OUTPUT + "operating_point: {x1: 2}\n", "held.yaml"))
    out = analysis_json(analysis)
    zd = out["zero_dynamics"]
    equation = read_back(zd["equations"][0], "eta1")
    assert sp.simplify(equation - sp.Symbol("eta1", real=True)) == 0
    slope = float(sp.diff(equation, sp.Symbol("eta1", real=True)).subs(sp.Symbol("eta1", real=True), 0))
    assert zd["eigenvalues"] == [[slope, 0.0]] == [[1.0, 0.0]] and zd["classification"] == "non_minimum_phase"
    assert zd["output_value"] == 2.0
    text = analysis_text(analysis)
    assert "Zero dynamics (z = 2: y held at its operating-point value y(x0) = 2):\n  eta1' = eta1\n" in text


def test_zero_dynamics_with_y_zero_at_the_operating_point_keep_z_zero():
    analysis = analyze(parse_plant(HELD_OUTPUT, "held.yaml"))
    zd = analysis_json(analysis)["zero_dynamics"]
    assert same(zd["equations"][0], "-eta1", "eta1") and zd["eigenvalues"] == [[-1.0, 0.0]]
    assert "output_value" not in zd and "Zero dynamics (z = 0):\n" in analysis_text(analysis)


def test_no_output_value_without_zero_dynamics():
    """r = n: nothing is held, the report is as it was whatever y(x0) is."""
    out = analysis_json(analyze(parse_plant(MINIMAL + "operating_point: {x1: 2}\n", "p.yaml")))
    assert out["relative_degree"] == 2 and out["zero_dynamics"] == {"classification": "none"}


def test_output_value_in_the_parameters():
    """y(x0) = m + 1 stays symbolic in the equations (parameters are symbolic) and is 2 at m = 1; r = 2."""
    text = (HELD_OUTPUT.replace("[x1, x2]", "[x1, x3, x2]").replace("f: [0, (x1 - 1)*x2]", "f: [x3, 0, (x1 - m)*x2]")
            .replace("g: [1, 0]", "g: [0, 1, 0]").replace("h: [x1]", "h: [x1 + m]") + "parameters: {m: 1}\n"
            "operating_point: {x1: 1}\n")
    analysis = analyze(parse_plant(text, "held.yaml"))
    zd = analysis_json(analysis)["zero_dynamics"]
    assert same(zd["equations"][0], "(1 - m)*eta1", "m eta1") and zd["output_value"] == 2.0
    assert "(z = (m + 1, 0): y held at its operating-point value y(x0) = m + 1 = 2 at the nominal parameters)" \
        in analysis_text(analysis)


# ----------------------------------------------------------------------------- what comes first: budgets

def test_symbolic_budget_leaves_the_numbers():
    """Issue 13 item 9: the symbolic normal form has a budget of expression nodes of its own; past it the
    fields are left out and named, and everything else is the same as with the full budget."""
    plant = load_plant(PLANTS / "third_order.yaml")
    full = analysis_json(analyze(plant))
    assert "not_found_within" not in full
    missing_before: set = {"jacobian_det", "zero_dynamics.equations"}
    for budget in (0, 5, 20, 40, 80, 160, 320, 640):
        out = analysis_json(analyze(plant, AnalysisLimits(max_symbolic_nodes=budget)))
        missing = set(out.get("not_found_within", {}))
        assert missing <= missing_before                      # a larger budget finds at least as much
        missing_before = missing
        assert ("jacobian_det" in out) == ("jacobian_det" not in missing)
        assert ("equations" in out["zero_dynamics"]) == ("zero_dynamics.equations" not in missing)
        for key in ("relative_degree", "well_defined", "output_derivatives", "a", "b", "internal_coordinates"):
            assert out[key] == full[key]
        assert out["zero_dynamics"]["eigenvalues"] == full["zero_dynamics"]["eigenvalues"]
        assert out["zero_dynamics"]["classification"] == full["zero_dynamics"]["classification"]
        if missing:
            assert all(v == f"the symbolic budget of {budget} expression nodes (raise it with --max-symbolic-nodes)"
                       for v in out["not_found_within"].values())
            assert any("not found within the symbolic budget" in w for w in out["warnings"])
    assert missing_before == set()
    analysis = analyze(plant, AnalysisLimits(max_symbolic_nodes=0))
    text = analysis_text(analysis)
    assert "det d(z, eta)/dx not found within the symbolic budget of 0 expression nodes" in text
    assert "  equations not found within the symbolic budget of 0 expression nodes" in text
    assert "eigenvalues -1\n  => minimum phase" in text


def test_dense_plant_reports_the_numbers():
    """Issue 13 item 9: 12 densely coupled states, r = 2 (benchmarks/dense_analysis.py). The zero-dynamics
    equations are quadratic in x2 and not found, quickly; the eigenvalues are those of the linearization's
    zero dynamics, computed here from SymPy's Jacobian as A - B (CAB)^-1 CA^2 on ker [C; CA] (Isidori 4.3)."""
    from dense_analysis import dense_plant_text
    plant = parse_plant(dense_plant_text(12), "dense.yaml")
    out = analysis_json(analyze(plant))
    assert out["relative_degree"] == 2 and out["well_defined"]
    assert "equations" not in out["zero_dynamics"] and "not_found_within" not in out
    at_zero = {x: 0 for x in plant.states}
    A = np.array(sp.Matrix(plant.f).jacobian(plant.states).subs(at_zero), dtype=float)
    B = np.array(sp.Matrix(plant.g).subs(at_zero), dtype=float)
    C = np.eye(1, len(plant.states))
    closed = A - B @ (C @ A @ A) / (C @ A @ B).item()
    _, _, vt = np.linalg.svd(np.vstack([C, C @ A]))
    basis = vt[2:].T                                          # ker [C; CA], invariant under the closed loop
    expected = np.sort_complex(np.linalg.eigvals(basis.T @ closed @ basis))
    reported = np.sort_complex(np.array([complex(*pair) for pair in out["zero_dynamics"]["eigenvalues"]]))
    assert np.allclose(reported, expected, rtol=1e-9, atol=1e-12)
    assert out["zero_dynamics"]["classification"] == ("minimum_phase" if np.all(expected.real < 0) else "non_minimum_phase")


# ----------------------------------------------------------------------------- the time limit in any thread

def in_a_thread(job):
    """Run job() in a threading.Thread; its result, or the exception it raised."""
    import threading
    result = []

    def run():
        try:
            result.append(job())
        except BaseException as exc:          # noqa: B036 (handed back to the test)
            result.append(exc)

    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    return result[0]


def test_analysis_in_a_thread():
    """Issue 11: analyze installed a SIGALRM handler and worked in the main thread only."""
    plant = load_plant(PLANTS / "third_order.yaml")
    assert in_a_thread(lambda: analysis_json(analyze(plant))) == analysis_json(analyze(plant))


@pytest.mark.parametrize("where", ["thread", "main"])
def test_time_limit_is_checked_at_the_loop_points(monkeypatch, where):
    """The deadline is checked cooperatively (in every thread): with a clock that advances one second per
    reading, a 40-state chain (40 Lie derivatives, each checked) stops at the first check past 10 s."""
    import itertools
    from toolchain import normal_form as stage
    readings = itertools.count()
    monkeypatch.setattr(stage, "_clock", lambda: next(readings))
    n = 40
    text = (f"name: big\nstates: [{', '.join(f'x{i}' for i in range(1, n + 1))}]\ninputs: [u]\noutputs: [y]\n"
            f"f: [{', '.join([f'x{i + 1}' for i in range(1, n)] + ['-x1'])}]\ng: [{', '.join(['0'] * (n - 1) + ['1'])}]\n"
            f"h: [x1]\n")
    plant = parse_plant(text, "big.yaml")
    job = lambda: analyze(plant, AnalysisLimits(max_seconds=10))    # noqa: E731
    result = in_a_thread(job) if where == "thread" else pytest.raises(PlantError, job).value
    assert isinstance(result, PlantError) and "took longer than 10 s" in result.message
    assert next(readings) == 12                  # the start, ten checks within the limit, the one past it


def test_time_limit_in_the_symbolic_part_leaves_the_numbers(monkeypatch):
    """Time running out in the symbolic normal form ends only that part: the report names what is missing."""
    import itertools
    from toolchain import normal_form as stage
    readings = itertools.count()
    late = iter([])
    monkeypatch.setattr(stage, "_clock", lambda: next(late, None) or next(readings))
    original = stage._jacobian_det

    def slow_det(*arguments):
        nonlocal late
        late = itertools.repeat(10**6)           # from here on the clock reads far past the limit
        return original(*arguments)

    monkeypatch.setattr(stage, "_jacobian_det", slow_det)
    out = in_a_thread(lambda: analysis_json(analyze(load_plant(PLANTS / "third_order.yaml"), AnalysisLimits(max_seconds=100))))
    assert out["not_found_within"] == {key: "the time limit of 100 s (raise it with --max-seconds)"
                                       for key in ("jacobian_det", "zero_dynamics.equations")}
    assert out["zero_dynamics"]["eigenvalues"] == [[-1.0, 0.0]] and out["zero_dynamics"]["classification"] == "minimum_phase"


# ----------------------------------------------------------------------------- one evaluation, two arithmetics

def test_double_and_60_digit_evaluation_agree():
    """Graph.evaluate (numpy doubles) and Graph.evaluate_precise (mpmath) run the same code: same values,
    and rounding magnitudes that agree where no function's slope is near a singularity."""
    x, m = sp.symbols("x m", real=True)
    graph = Graph()
    node = graph.from_sympy(sp.sin(x) ** 2 * m + sp.exp(x) / (1 + x ** 2) - sp.atan2(x, m) + sp.Abs(x - m) ** sp.Rational(3, 2))
    point = {x: 0.3, m: -1.7}
    (value,), (magnitude,) = graph.evaluate([node], {s: np.array([v]) for s, v in point.items()})
    precise, precise_magnitude = graph.evaluate_precise(node, point)
    assert float(precise) == pytest.approx(float(value[0]), rel=1e-14)
    assert float(precise_magnitude) == pytest.approx(float(magnitude[0]), rel=1e-12)


def test_determinant_without_expansion():
    """analysis.determinant eliminates rational rows exactly and takes cofactors of the rest: the same
    polynomial as SymPy's det on random matrices; for the Jacobian of (z, eta) of h = (x1 + x2 + 1)**64 it
    writes no expansion (SymPy's det wrote 8128 terms)."""
    import random
    from toolchain.normal_form import determinant
    x, y, m = sp.symbols("x y m", real=True)
    rng = random.Random(7)
    for _ in range(80):
        n = rng.randint(1, 4)
        matrix = sp.Matrix([[sp.Rational(rng.randint(-3, 3), rng.randint(1, 3)) for _ in range(n)] if rng.random() < 0.5
                            else [rng.choice([x, y, m * x, sp.sin(y), x * y, sp.Integer(0)]) + rng.randint(-2, 2)
                                  for _ in range(n)] for _ in range(n)])
        assert sp.expand(determinant(matrix) - matrix.det()) == 0, matrix
    x1, x2, x3 = sp.symbols("x1 x2 x3", real=True)
    z = [(x1 + x2 + 1) ** 64, sp.diff((x1 + x2 + 1) ** 64, x1) * x2 + sp.diff((x1 + x2 + 1) ** 64, x2) * x3]
    jacobian = sp.Matrix([*z, x1]).jacobian([x1, x2, x3])
    assert determinant(jacobian) == 4096 * (x1 + x2 + 1) ** 126
