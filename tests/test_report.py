"""The analysis report (toolchain.report): the whiteboard text and the contract's JSON, in every case the
analysis can end in (no relative degree, not well defined, r = n, internal coordinates unknown, warnings,
expressions too large to spell out)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import sympy as sp

from toolchain.analysis import analysis_json, analyze, print_expressions
from toolchain.analysis_report import analysis_text
from toolchain.normal_form import readable
from toolchain.spec import load_plant, parse_plant

from conftest import MINIMAL, PLANTS


def analysis_of(name: str):
    return analyze(load_plant(PLANTS / f"{name}.yaml"))


def read_back(text: str, names: str) -> sp.Expr:
    """Read an expression string back with the plant's own names (sympify with locals, as documented)."""
    local = {n: sp.Symbol(n, real=True) for n in names.split()}
    return sp.sympify(text, locals=local)


def test_whiteboard_equations_of_the_paper_plant():
    """Lee and Chang Sec. 4 with ERRATA.md: r = 2, b = 3 x2^2 + 1, eta = x2 + x3, eta' = -eta."""
    text = analysis_text(analysis_of("third_order"))
    assert "Relative degree r = 2" in text
    assert "z2' = a(x) + b(x) u" in text
    assert "b(x) = 3*x2**2 + 1" in text
    assert "eta1 = x2 + x3" in text and "(given; checked: L_g eta = 0" in text
    assert "eta1' = -eta1" in text
    assert "eigenvalues -1" in text and "minimum phase" in text


def test_the_json_is_json_and_reads_back_to_the_analysis():
    """Every expression of the JSON is SymPy syntax in the plant's names and equals the analysis' own."""
    analysis = analysis_of("cart_pole")
    out = json.loads(json.dumps(analysis_json(analysis)))
    names = " ".join(s.name for s in (*analysis.plant.states, *analysis.plant.parameters))
    graph = analysis.graph
    for text, node in [*zip(out["output_derivatives"], analysis.output_derivatives),
                       (out["a"], analysis.a), (out["b"], analysis.b)]:
        assert sp.simplify(read_back(text, names) - graph.to_sympy(node)) == 0


def test_no_relative_degree():
    text = MINIMAL.replace("g: [0, 1]", "g: [0, 0]")
    analysis = analyze(parse_plant(text, "p.yaml"))
    out = analysis_json(analysis)
    assert out["relative_degree"] is None and out["well_defined"] is False
    assert out["output_derivatives"] == [] and out["a"] is None and out["b"] is None
    assert "zero_dynamics" not in out
    assert "Relative degree: none. L_g L_f^k h = 0 for k = 0 ... 1" in analysis_text(analysis)


def test_not_well_defined_has_no_eigenvalues():
    """Ball and beam (Hauser, Sastry, Kokotovic 1992): b = 2 beta x1 x4 vanishes at the origin."""
    analysis = analysis_of("ball_and_beam")
    out = analysis_json(analysis)
    assert out["well_defined"] is False and out["b_at_operating_point"] == 0.0
    assert "eigenvalues" not in out["zero_dynamics"]
    text = analysis_text(analysis)
    assert "NOT well defined at the operating point: b(x0) = 0" in text
    assert "linearized at the operating point" not in text
    assert "warning: b = L_g L_f^2 h vanishes at the operating point" in text
    assert out["warnings"] == [line.removeprefix("warning: ") for line in text.splitlines()
                               if line.startswith("warning: ")]


def test_full_relative_degree_has_no_zero_dynamics():
    """Flexible joint (Khalil Ex. 13.3): r = n = 4."""
    analysis = analysis_of("flexible_joint")
    out = analysis_json(analysis)
    assert out["zero_dynamics"] == {"classification": "none"}
    assert "internal_coordinates" not in out and out["internal_coordinates_source"] == "none"
    text = analysis_text(analysis)
    assert "Zero dynamics: none (r = n, the system is fully linearizable)." in text
    assert "  z4 = " in text and "  z4' = a(x) + b(x) u" in text and "z5" not in text and "eta" not in text


def test_unknown_internal_coordinates():
    """Cart and pole (Astrom and Murray): eta not found in closed form, the eigenvalues +-sqrt(g/l) still are."""
    analysis = analysis_of("cart_pole")
    out = analysis_json(analysis)
    assert out["internal_coordinates_source"] == "unknown" and "internal_coordinates" not in out
    assert "equations" not in out["zero_dynamics"]
    text = analysis_text(analysis)
    assert "eta: internal coordinates not known (give internal_coordinates to have them checked)" in text
    assert "equations not found in closed form" in text and "=> non minimum phase" in text


def test_found_internal_coordinates_say_so():
    """Slotine and Li Sec. 6.1.3: eta = x1 - x2 found; eta' = -eta^3."""
    analysis = analysis_of("cubic_internal_dynamics")
    assert analysis_json(analysis)["internal_coordinates_source"] == "found"
    text = analysis_text(analysis)
    assert "eta1 = x1 - x2" in text and "(found: L_g eta = 0, det d(z, eta)/dx = -1)" in text
    assert "eta1' = -eta1**3" in text and "=> inconclusive" in text


def test_readable_expands_only_what_gets_shorter():
    x, y = sp.symbols("x y")
    assert readable((x + 1) * (x - 1) + 1) == x ** 2
    assert readable((x + y) ** 6) == (x + y) ** 6


def test_large_chain_uses_shared_subexpressions():
    n = 9
    states = [f"x{i}" for i in range(1, n + 1)]
    f = [f"x{i + 1} + sin(x{i})*{f'x' + str(i - 1) if i > 1 else 1} - x{i}**3/3" for i in range(1, n)]
    f.append(f"-x{n} + sin(x1)*x{n}**2")
    text = (f"name: chain\nstates: [{', '.join(states)}]\ninputs: [u]\noutputs: [y]\n"
            f"f: [{', '.join(repr(e) for e in f)}]\ng: [{', '.join(['0'] * (n - 1) + ['1'])}]\nh: [x1]\n")
    analysis = analyze(parse_plant(text, "chain.yaml"))
    out = analysis_json(analysis)
    assert out["relative_degree"] == n and out["well_defined"]
    assert out["subexpressions"]
    assert list(print_expressions(analysis).subexpressions) == [tuple(pair) for pair in out["subexpressions"]]
    assert f"Shared subexpressions ({len(out['subexpressions'])};" in analysis_text(analysis)
    # the shared form reads back to the same function: substitute the temporaries and compare numerically
    names = " ".join(states + [name for name, _ in out["subexpressions"]])
    point = {sp.Symbol(s, real=True): 0.1 * (i + 1) for i, s in enumerate(states)}
    env = dict(point)

    def value(text: str) -> float:
        expr = read_back(text, names)
        return float(expr.xreplace({s: sp.Float(env[s], 30) for s in expr.free_symbols}))

    for name, text in out["subexpressions"]:
        env[sp.Symbol(name, real=True)] = value(text)
    a_value = value(out["a"])
    (direct,), _ = analysis.graph.evaluate([analysis.a], {s: np.array(v) for s, v in point.items()})
    assert a_value == pytest.approx(float(direct), rel=1e-9)
