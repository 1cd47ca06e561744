"""Survivors of make mutate on toolchain/analysis.py (docs/benchmarks.md, mutation testing): each test names the
mutant it kills and was run against it (it fails there)."""
from __future__ import annotations

import math

import pytest
import sympy as sp

from toolchain.analysis import NOT_AN_EQUILIBRIUM, AnalysisLimits, analyze, not_found_warning
from toolchain.errors import PlantError
from toolchain.expr import Limits
from toolchain.spec import parse_plant

from conftest import MINIMAL, PLANTS

UNPROVEN = "L_g L_f^0 h looks zero at every sample point but could not be proven zero; it is treated as nonzero"


def plant(f: str, g: str, h: str, extra: str = "", states: int = 3):
    names = ", ".join(f"x{i + 1}" for i in range(states))
    return parse_plant(f"name: p\nstates: [{names}]\ninputs: [u]\noutputs: [y]\nf: {f}\ng: {g}\nh: [{h}]\n{extra}",
                       "p.yaml")


# ---------------------------------------------------------------- wrong answers

def test_an_operating_point_held_by_a_nonzero_input_is_an_equilibrium():
    """x1 = 1 on the harmonic oscillator: f(x0) = (0, -1), held by u = 1 (f + g u = 0). Mutant: the least squares
    solved for +f(x0) (u = -1), where every other test's f(x0) = 0 hides the sign; it warned of no equilibrium."""
    analysis = analyze(parse_plant(MINIMAL + "operating_point: {x1: 1}\n", "p.yaml"))
    assert NOT_AN_EQUILIBRIUM not in analysis.warnings and analysis.warnings == ()
    off = analyze(parse_plant(MINIMAL.replace("f: [x2, -x1]", "f: [x2 + 1, -x1]"), "p.yaml"))   # no u holds x1' = 1
    assert off.warnings == (NOT_AN_EQUILIBRIUM,)


def test_zero_dynamics_eigenvalues_on_the_imaginary_axis_have_real_part_zero():
    """y = 0.3 x2 + 0.7 x4 on a chain: zeros of 0.7 s^3 + 0.3 s, i.e. 0 and +-i sqrt(3/7). The change to the
    (z, eta) coordinates leaves real parts of 1e-16; they are rounding noise and read 0 exactly. Mutant: the
    snapping made unconditional-off (`or True`): -1.5e-16 was reported."""
    analysis = analyze(plant("[x2, x3, x4, -x1 - 2*x2 - 3*x3 - x4]", "[0, 0, 0, 1]", "0.3*x2 + 0.7*x4", states=4))
    w = math.sqrt(3 / 7)
    eigenvalues = analysis.zero_dynamics.eigenvalues
    assert [v.real for v in eigenvalues] == [0.0, 0.0, 0.0]
    assert [v.imag for v in eigenvalues] == pytest.approx([-w, 0.0, w], rel=1e-14, abs=1e-300)
    assert analysis.zero_dynamics.classification == "inconclusive"


def test_without_a_relative_degree_the_internal_coordinates_source_is_none():
    """Mutant: "none" written "NONE" in the analysis where the input never reaches the output."""
    analysis = analyze(parse_plant(MINIMAL.replace("f: [x2, -x1]", "f: [-x1, -x2]"), "p.yaml"))
    assert analysis.relative_degree is None
    assert analysis.internal_coordinates_source == "none" and analysis.to_json()["internal_coordinates_source"] == "none"


def test_an_expression_with_a_power_past_64_is_printed_as_written():
    """h = x1^65 ((x2 + 1)^2 - x2^2 - 2 x2) + x1 is x1^65 + x1 expanded, but a name to a power past 64 swells:
    it is not expanded, and printed as written; to the 64th it is (read with --max-exponent 65). Mutant: swells'
    bound 64 made 65."""
    def printed(power):
        text = MINIMAL.replace("h: [x1]", f"h: [x1**{power}*((x2 + 1)**2 - x2**2 - 2*x2) + x1]")
        return analyze(parse_plant(text, "p.yaml", Limits(max_exponent=65))).to_json()["output_derivatives"][0]
    assert printed(64) == "x1**64 + x1"
    assert printed(65) == "x1**65*(-x2**2 - 2*x2 + (x2 + 1)**2) + x1"


def test_zero_dynamics_with_no_equation_in_one_unknown_are_solved():
    """A chain with y = x1 + x2 (r = 3) and the given eta = x1 - x2: every equation x1 + x2 = 0, x2 + x3 = 0,
    x3 + x4 = 0, x1 - x2 = eta1 has two unknowns, so one is solved for x1 and put into the others; then
    x1 = eta1/2, x2 = -eta1/2, x3 = eta1/2 and eta1' = x2 - x3 = -eta1. Mutant: put into itself alone (`j == i`):
    the equations were not found (None)."""
    analysis = analyze(plant("[x2, x3, x4, -x1 - 2*x2 - 3*x3 - x4]", "[0, 0, 0, 1]", "x1 + x2",
                             "internal_coordinates: [x1 - x2]\n", states=4))
    eta1 = sp.Symbol("eta1", real=True)
    assert analysis.relative_degree == 3 and analysis.zero_dynamics.equations == (-eta1,)
    assert analysis.zero_dynamics.eigenvalues == (-1 + 0j,)


def test_found_internal_coordinates_of_a_state_dependent_g_are_the_states_it_does_not_drive():
    """g = (0, 1 + x1^2, 0) drives x2 only: the candidates are x1 and x3 (rows of g that are zero); x1 is z's,
    so eta = x3 with eta' = -eta1. Mutant: the unit directions inverted (`i != j`: x2 + x3 and x1 + x2), which
    gave eta = x2 + x3, not an internal coordinate (L_g eta != 0), and eta' = 0."""
    analysis = analyze(plant("[x2, -x1 + x3, -x3]", "[0, 1 + x1**2, 0]", "x1"))
    assert analysis.internal_coordinates == (sp.Symbol("x3", real=True),)
    assert analysis.internal_coordinates_source == "found"
    assert analysis.zero_dynamics.equations == (-sp.Symbol("eta1", real=True),)


def test_the_zero_dynamics_equations_are_in_real_eta_symbols():
    """The equations' eta symbols are real like the states (SymPy then writes sqrt(eta1**2) as Abs(eta1), and a
    user's real eta1 is the same symbol). Mutant: real=True dropped."""
    analysis = analyze(plant("[x2, x3, x4, -x1 - 2*x2 - 3*x3 - x4]", "[0, 0, 0, 1]", "0.3*x2 + 0.7*x4", states=4))
    eta2 = sp.Symbol("eta2", real=True)
    assert analysis.zero_dynamics.equations == (sp.Symbol("eta2", real=True), sp.Symbol("eta3", real=True),
                                                -3 * eta2 / 7)
    assert all(s.is_real for e in analysis.zero_dynamics.equations for s in e.free_symbols)


def test_an_input_gain_undefined_at_every_sample_that_sympy_cannot_simplify_is_unproven():
    """g1 = asin(1 + x1^2) is pi/2 at x0 but not real at the sample points off x1 = 0: neither double nor 60 digits
    decide, and SymPy (it is small) does not prove it zero: unproven, so r = 1 with the warning. Mutant:
    `small and simplify(...) == 0` made `or`: every small expression was zero (r = 2, no warning)."""
    analysis = analyze(parse_plant(MINIMAL.replace("g: [0, 1]", "g: [asin(1 + x1**2), 1]"), "p.yaml"))
    assert analysis.relative_degree == 1 and UNPROVEN in analysis.warnings


def test_only_an_expression_of_at_most_simplify_ops_operations_is_handed_to_simplify():
    """g1 = sin^2 x1 + cos^2 x1 - 1 is zero to rounding at every sample; SymPy's simplify proves it (8 operations):
    r = 2. Times a polynomial in x2 of more than SIMPLIFY_OPS = 60 operations, simplify is not asked (it is slow
    on all but small expressions), so it is unproven and treated as nonzero, with the warning: r = 1 (and b,
    zero, vanishes at x0). Mutant:
    sp.count_ops(None) (0) for the count: simplify was asked, r = 2."""
    identity = "sin(x1)**2 + cos(x1)**2 - 1"
    small = analyze(parse_plant(MINIMAL.replace("g: [0, 1]", f"g: [{identity}, 1]"), "p.yaml"))
    assert small.relative_degree == 2 and small.warnings == ()
    polynomial = " + ".join(f"{k + 1}*x2**{k}" for k in range(1, 21))
    large = analyze(parse_plant(MINIMAL.replace("g: [0, 1]", f"g: [({identity})*({polynomial}), 1]"), "p.yaml"))
    assert large.relative_degree == 1 and large.warnings == (UNPROVEN, "b = L_g L_f^0 h vanishes at the operating "
                                                             "point: the relative degree 1 is the generic one, not "
                                                             "well defined there")


def test_b_undefined_at_the_operating_point_in_double_and_60_digits_is_tried_simplified():
    """h = x1 + sqrt(x2) sqrt(x2^3): b = dh/dx2 is 0/0 at x2 = 0 in double and in 60 digits, so its simplified
    form is evaluated too (undefined as well): b(x0) is None, with the warning that says so. Mutants: the
    fallback's `not np.isfinite(value)` as `np.isfinite(None)` and its simplified form as None (both crashed)."""
    analysis = analyze(plant("[x2, -x1]", "[0, 1]", "x1 + sqrt(x2)*sqrt(x2**3)", states=2))
    assert analysis.relative_degree == 1 and analysis.b_at_operating_point is None and not analysis.well_defined
    assert analysis.warnings == ("b = L_g L_f^0 h is undefined, not resolved in 60 digits, or outside the double "
                                 "range at the operating point: the relative degree 1 is the generic one, not well "
                                 "defined there",)


# ---------------------------------------------------------------- messages and keys

def test_b_vanishing_at_the_operating_point_is_said_so():
    """Mutant: "vanishes" and "is undefined ..." swapped (the test above holds the other side)."""
    analysis = analyze(plant("[x2, -x1]", "[0, 1]", "x1 + sqrt(x2**3)*sqrt(x2**3)", states=2))
    assert analysis.b_at_operating_point == 0.0
    assert analysis.warnings == ("b = L_g L_f^0 h vanishes at the operating point: the relative degree 1 is the "
                                 "generic one, not well defined there",)


def test_a_linearization_that_is_not_finite_leaves_the_zero_dynamics_unclassified_with_a_warning():
    """f3 = -sqrt(x3) at x3 = 0: defined, with an infinite slope. Mutant: the warning made None."""
    analysis = analyze(plant("[x2, -x1, -sqrt(x3)]", "[0, 1, 0]", "x1"))
    assert analysis.well_defined and analysis.zero_dynamics.classification == "inconclusive"
    assert analysis.zero_dynamics.eigenvalues == ()
    assert analysis.warnings == ("the linearization at the operating point is not finite in double precision "
                                 "(b(x0) is tiny or a derivative is undefined there): the zero dynamics are not "
                                 "classified",)


def test_internal_coordinates_of_the_wrong_count_are_an_error_at_their_key():
    """Mutant: the error's key None."""
    text = (PLANTS / "third_order.yaml").read_text().replace("[x2 + x3]", "[x2 + x3, x1]")
    with pytest.raises(PlantError) as caught:
        analyze(parse_plant(text, "p.yaml"))
    assert caught.value.key == "internal_coordinates"
    assert caught.value.message == "needs n - r = 3 - 2 = 1 expressions, got 2"


def test_an_internal_coordinate_whose_input_derivative_depends_on_the_state_is_refused():
    """eta = x2^2 on the paper plant: L_g eta = -2 x2, not constant, so decided at the sample points. Mutant:
    identically_zero given no samples (it crashed)."""
    text = (PLANTS / "third_order.yaml").read_text().replace("[x2 + x3]", "[x2**2]")
    with pytest.raises(PlantError) as caught:
        analyze(parse_plant(text, "p.yaml"))
    assert caught.value.key == "internal_coordinates[0]"
    assert caught.value.message == ("L_g eta1 = -2*x2 is not identically zero: eta1 = x2**2 is not an internal "
                                    "coordinate (its derivative contains u)")


def test_a_graph_past_max_nodes_is_an_error_at_f():
    """Mutant: the key "f" written "F"."""
    with pytest.raises(PlantError) as caught:
        analyze(parse_plant((PLANTS / "third_order.yaml").read_text(), "p.yaml"), AnalysisLimits(max_nodes=5))
    assert caught.value.key == "f"
    assert caught.value.message.startswith("the analysis stopped: ")
    assert caught.value.message.endswith(" (raise the bound with --max-nodes)")


def test_the_not_found_warning_names_each_field_in_the_singular_and_the_plural():
    """Mutants: the key compared made "XXzero_dynamics.equationsXX", "was" and "it" changed."""
    within = "the symbolic budget of 10 expression nodes (raise it with --max-symbolic-nodes)"
    assert not_found_warning([("zero_dynamics.equations", within)]) == (
        f"the zero-dynamics equations was not found within {within}; the eigenvalues and the classification do not "
        f"depend on it")
    assert not_found_warning([("jacobian_det", within), ("zero_dynamics.equations", within)]) == (
        f"det d(z, eta)/dx and the zero-dynamics equations were not found within {within}; the eigenvalues and the "
        f"classification do not depend on them")
