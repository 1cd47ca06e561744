"""Analysis against published answers (the paper, ERRATA, and the textbooks named in each plant file)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import sympy as sp

from toolchain.analysis import analyze, identically_zero
from toolchain.dag import Graph
from toolchain.errors import PlantError
from toolchain.report import analysis_json
from toolchain.spec import load_plant, parse_plant

from conftest import MINIMAL, PLANTS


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
    swallowed = []

    def stubborn(plant, graph):
        start = time.perf_counter()
        try:
            while time.perf_counter() < start + 5.0:
                pass
        except BaseException:     # noqa: B036 (what a bare except does)
            swallowed.append(True)
        while time.perf_counter() < start + 5.0:
            pass
        return "finished"

    monkeypatch.setattr(stage, "_analyze", stubborn)
    handler = signal.getsignal(signal.SIGALRM)
    start = time.perf_counter()
    with pytest.raises(PlantError, match="--max-seconds"):
        stage.analyze(parse_plant(MINIMAL, "demo.yaml"), stage.AnalysisLimits(max_seconds=0.2))
    assert swallowed and time.perf_counter() - start < 1.0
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
