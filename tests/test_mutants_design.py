"""Survivors of make mutate on toolchain/design.py (docs/benchmarks.md, mutation testing): each test names the
mutants it kills and was run against them (it fails there)."""
from __future__ import annotations

import json
import math

import pytest
import yaml

from toolchain.analysis import analyze
from toolchain.design import Margin, checks_json, code_constants, format_checks, make_design, margin_warning
from toolchain.errors import PlantError
from toolchain.mimo.design import mimo_checks_json
from toolchain.pipeline import design_for, load_and_analyze
from toolchain.spec import parse_plant

from conftest import PLANTS, ROOT
from test_blind_spots import PAPER_DESIGN, PAPER_PLANT, paper


def design_of(name: str):
    plant, analysis = load_and_analyze(PLANTS / f"{name}.yaml")
    return design_for(plant, analysis, force=True)


def assert_same_figures(mine, written, path="checks"):
    """The same keys and texts, and numbers as summary.json writes them: 10 digits (1e-8 relative, or within
    1e-12 of 0: docs/guarantees.md)."""
    if isinstance(written, dict):
        assert isinstance(mine, dict) and sorted(mine) == sorted(written), path
        for key in written:
            assert_same_figures(mine[key], written[key], f"{path}.{key}")
    elif isinstance(written, list):
        assert isinstance(mine, list) and len(mine) == len(written), path
        for i, (a, b) in enumerate(zip(mine, written)):
            assert_same_figures(a, b, f"{path}[{i}]")
    elif isinstance(written, float) or (isinstance(written, int) and not isinstance(written, bool)
                                        and isinstance(mine, float)):
        assert isinstance(mine, (int, float)) and not isinstance(mine, bool), path
        assert abs(mine - written) <= max(1e-8 * abs(written), 1e-12), path
    else:
        assert type(mine) is type(written) and mine == written, path


@pytest.mark.parametrize("name", ["third_order", "pneumatic_servo", "tank_level"])
def test_the_checks_json_is_what_generated_summary_json_holds(name):
    """The design checks of three plants as JSON: every key and text, and the figures to their written precision,
    against generated/NAME/summary.json (a failing design with an unstable plant loop, a marginal one, a passing
    one with noise figures). Mutants: the keys "stable_ratio_intervals", "margin" (of a plant loop),
    "up_to_scan_limit", "frequency" renamed; the plant loop's b_hat hint's b_hat / hi made b_hat * hi (third_order:
    "between 3.92 and 99.92" for 4.08)."""
    written = json.loads((ROOT / "generated" / name / "summary.json").read_text())["checks"]
    assert_same_figures(json.loads(json.dumps(checks_json(design_of(name)))), written)


def test_the_mimo_checks_json_is_what_generated_summary_json_holds():
    """quadruple_tank: a plant loop's input is the pair (u1, u2). Mutant: plant_loop_json writing u1 alone."""
    written = json.loads((ROOT / "generated" / "quadruple_tank" / "summary.json").read_text())["checks"]
    mine = json.loads(json.dumps(mimo_checks_json(design_of("quadruple_tank"))))
    assert_same_figures(mine, written)
    assert all(len(loop["input"]) == 2 for loop in mine["plant_loops"])


def test_the_checks_text_of_each_plant_loop():
    """format_checks' lines for the loops around the plant: stable with its margin, unstable with its frequency,
    marginal with its hidden modes; a single input printed bare; the noise line with the input noise std.
    Mutants: the header line changed, "unstable" compared as "UNSTABLE", the margin left out, point_text's
    u in parentheses for one input, the noise line's += made = ."""
    third_order = format_checks(design_of("third_order")).splitlines()
    assert third_order[6:9] == [
        "  exact discrete loop around the plant's linearization (design model, nominal parameters):",
        "    operating point (x1 = 0, x2 = 0, x3 = 0; u = 0): spectral radius 0.999, stable; b may fall by a factor "
        "24.68 or rise by a factor 2.348",
        "    steady state of the command (x1 = 1, x2 = 0.6823, x3 = 0.3177; u = -0.6823): spectral radius 1.0003 at "
        "47.24 rad/s, unstable"]
    pneumatic = format_checks(design_of("pneumatic_servo")).splitlines()
    assert pneumatic[8] == ("    operating point (y = 0.3, v = 0, pa = 3.5e+05, pb = 3.5e+05; u = 0): spectral radius 1 "
                            "(hidden modes of the plant; the others up to 0.998419), marginal; b may fall by a factor "
                            "14.16 or rise by a factor at least 4")
    tank = format_checks(design_of("tank_level")).splitlines()
    assert tank[8:10] == [
        "    operating point (h1 = 0.5, h2 = 0.5; u = 0.4698): spectral radius 0.995528, stable; b may fall by a "
        "factor at least 1000 or rise by a factor 3.005",
        "    steady state of the command (h1 = 0.6, h2 = 0.6; u = 0.5147): spectral radius 0.995549, stable; b may "
        "fall by a factor at least 1000 or rise by a factor 3.276"]
    assert tank[11] == ("  noise: std of u per unit of white measurement noise 625.3; for simulation.noise and "
                        "quantization a std of u of 0.07221")


def test_where_b_varies_more_than_the_loop_tolerates_no_b_hat_fits():
    """The paper plant with b(x) = 3 x2^2 + 1 over x2 in [-10, 10]: b/b_hat over [0.25, 75.25], a factor 301; the
    loop on y'' = b u is stable for b/b_hat in (0.02015, 0.5734), a factor 28.46. Mutant: hi / lo printed as
    hi * lo."""
    checks = make_design(paper({"x2": [-10, 10]}), 2, lambda p: 3 * p[:, 1] ** 2 + 1, "minimum_phase",
                         force=True).checks
    (lo, hi), = checks.stable_ratio_intervals
    assert checks.b_ratio_max / checks.b_ratio_min == pytest.approx(301, rel=1e-12)
    assert math.isclose(hi / lo, 28.46, rel_tol=2e-4)
    assert any(failure.endswith("; no b_hat fits: b(x) varies by a factor 301 over the region, the loop tolerates "
                                f"at most {hi / lo:.4g}.") for failure in checks.failures), checks.failures


def paper_with_model(model: dict):
    design = dict(PAPER_DESIGN, reference_model=model)
    return parse_plant(PAPER_PLANT + yaml.safe_dump({"design": design}), "test.yaml")


def test_complex_poles_are_conjugate_to_a_tolerance_relative_to_their_size():
    """Poles -1000 +- 1j written with the second imaginary part 5e-7 off: within POLE_TOLERANCE of |p| (1e-6), a
    pair; 2e-6 off it is not. Mutant: the tolerance 1e-9 * |p| made 1e-9 / |p| (the pair refused)."""
    coefficients = make_design(paper_with_model({"poles": ["-1000+1j", "-1000-1.0000005j"], "gain": 1}), 2,
                               lambda p: 3 * p[:, 1] ** 2 + 1, "minimum_phase", force=True).reference_coefficients
    assert coefficients == pytest.approx([-(1000 ** 2 + 1), -2000], rel=1e-9)
    with pytest.raises(PlantError) as caught:
        make_design(paper_with_model({"poles": ["-1000+1j", "-1000-1.000002j"], "gain": 1}), 2,
                    lambda p: 3 * p[:, 1] ** 2 + 1, "minimum_phase", force=True)
    assert caught.value.key == "design.reference_model.poles" and "has no conjugate" in caught.value.message


def test_poles_whose_polynomial_overflows_are_refused_with_the_double_range():
    """Two poles at -1e200: their product 1e400 is past the double range. Mutant: the message upper-cased."""
    with pytest.raises(PlantError) as caught:
        make_design(paper_with_model({"poles": [-1e200, -1e200], "gain": 1}), 2, lambda p: 3 * p[:, 1] ** 2 + 1,
                    "minimum_phase", force=True)
    assert caught.value.key == "design.reference_model.poles"
    assert caught.value.message == ("the polynomial of these poles has a coefficient beyond the range of a double "
                                    "(about 1.8e308); use smaller poles")


def test_the_constants_of_the_generated_code_are_the_design_s():
    """motor_shaft (r = 3, input limits): each constant's name in the code, its meaning, its value and the key it
    comes from. Mutants: SAMPLE_TIME spelt sample_time, 1 / b_hat made b_hat (a gain 3.1e12 times too large),
    the K_i numbered from 2, and the keys and meanings of B_M, ALPHA_B_HAT and U_MIN upper-cased; test_design,
    test_loop and test_blind_spots never read them (the generated code's tests do)."""
    design = design_of("motor_shaft")
    b_hat = 3.1e6
    assert code_constants(design) == (
        ("SAMPLE_TIME", "Ts [s]", 1e-4, "design.sample_time"),
        ("INV_B_HAT", "1 / b_hat", 1 / b_hat, "design.tdc.b_hat"),
        ("A_M1", "a_m1", -1e6, "design.reference_model"), ("A_M2", "a_m2", -3e4, "design.reference_model"),
        ("A_M3", "a_m3", -300.0, "design.reference_model"), ("B_M", "b_m", 1e6, "design.reference_model"),
        ("ALPHA", "alpha", 0.95, "design.tdo.alpha"), ("ALPHA_B_HAT", "alpha * b_hat", 0.95 * b_hat, "design.tdc.b_hat"),
        ("K_1", "K_1", -15000.0, "design.tdo.gains"), ("K_2", "K_2", -7.5e7, "design.tdo.gains"),
        ("K_3", "K_3", -1.25e11, "design.tdo.gains"),
        ("U_MIN", "lower input limit", -24.0, "design.input_limits"),
        ("U_MAX", "upper input limit", 24.0, "design.input_limits"))


@pytest.mark.parametrize("margin, warned", [
    (Margin(1.05, 3.0, False, False), ["fall by a factor 1.05"]),
    (Margin(1.2, 3.0, False, False), []),                       # 1.2 * 0.9 >= 1: not within 10 %
    (Margin(1.05, 3.0, True, False), []),                       # at the scan's end: at least 1.05, no edge seen
    (Margin(3.0, 1.05, False, False), ["rise by a factor 1.05"]),
    (Margin(3.0, 1.05, False, True), []),
    (Margin(1.05, 1.05, False, False), ["fall by a factor 1.05", "rise by a factor 1.05"]),
])
def test_a_margin_within_ten_percent_of_an_edge_is_warned_of_unless_it_reaches_the_scan_s_end(margin, warned):
    """Mutant: `not margin.down_to_scan_limit` made `margin.down_to_scan_limit` (the warning given where the scan
    ended, and not where an edge is near)."""
    expected = ([f"The loop is within 10% of a stability edge: b may only {' and '.join(warned)} before it is "
                 "unstable."] if warned else [])
    assert margin_warning("the loop", margin) == expected


def test_a_constant_a_float_cannot_hold_is_an_error_at_its_key():
    """The paper plant in float with b_hat = 1e40: 1 / b_hat = 1e-40 is below the normal floats. Mutant: the
    error's message None."""
    design = dict(PAPER_DESIGN, precision="float", tdc={"b_hat": 1e40, "delay": 0.01})
    plant = parse_plant(PAPER_PLANT + yaml.safe_dump({"design": design}), "test.yaml")
    with pytest.raises(PlantError) as caught:
        make_design(plant, 2, lambda p: 3 * p[:, 1] ** 2 + 1, "minimum_phase", force=True)
    assert caught.value.key == "design.tdc.b_hat"
    assert caught.value.message == ("gives 1 / b_hat = 1e-40, which a float cannot hold (nonzero magnitudes "
                                    "1.175e-38 to 3.403e+38); rescale the design")


def test_b_vanishing_in_the_region_names_only_the_state_that_takes_it_to_zero():
    """b(x) = x2^2 over x1 in [-1, 1], x2 in [-0.5, 0.5]: x2 alone takes b to 0, so only its range is to narrow;
    the whole message. Mutants: region_failures' `bool(b.size) and ...` made `or` (x1 named too) and its advice
    told of None instead of b(x)."""
    plant = paper({"x1": [-1, 1], "x2": [-0.5, 0.5]})
    checks = make_design(plant, 2, lambda p: p[:, 1] ** 2, "minimum_phase", force=True).checks
    assert checks.failures == (
        "b(x) vanishes or changes sign in the check region (it ranges over [0, 0.25]): design.check_region.x2 = "
        f"[-0.5, 0.5] (line {plant.lines['design.check_region.x2']}) holds a point where b(x) = 0, so no b_hat fits "
        "and the law would divide by about 0; narrow design.check_region.x2 to a range where b(x) is of one sign.",)


def test_the_nominal_loop_near_its_stability_edge_is_warned_of():
    """b(x) = 3 x2^2 + 1 over x2 in [-0.62, 0.62]: b/b_hat up to 0.5383, 6.5 % below the edge 0.5734; and b/b_hat
    at the edge itself, where the spectral radius is 1 to rounding. Mutants: either warning's subject
    upper-cased."""
    near = make_design(paper({"x2": [-0.62, 0.62]}), 2, lambda p: 3 * p[:, 1] ** 2 + 1, "minimum_phase",
                       force=True).checks
    assert near.warnings == ("The nominal loop y^(r) = b u over the check region is within 10% of a stability "
                             "edge: b may only rise by a factor 1.065 before it is unstable.",) and near.passed
    (_, edge), = near.stable_ratio_intervals
    on = make_design(paper({"x2": [-0.5, 0.5]}), 2, lambda p: 0 * p[:, 1] + 4 * edge, "minimum_phase",
                     force=True).checks
    assert on.warnings == ("The nominal loop over the check region is at the edge of its verdict: the largest "
                           "spectral radius 1 lies within 1e-06 of 1, so another machine (another BLAS kernel) may "
                           "give the other verdict.",)


def design_error(design: dict | None, relative_degree: int = 2) -> PlantError:
    text = PAPER_PLANT + (yaml.safe_dump({"design": design}) if design is not None else "")
    with pytest.raises(PlantError) as caught:
        make_design(parse_plant(text, "test.yaml"), relative_degree, lambda p: 3 * p[:, 1] ** 2 + 1, "minimum_phase",
                    force=True)
    return caught.value


@pytest.mark.parametrize("design, relative_degree, key, message", [
    (None, 2, "design", "the plant file has no design block; it is needed to generate a controller"),
    (PAPER_DESIGN, 0, "design", "a controller needs a relative degree r >= 1; the analysis found 0"),
    (dict(PAPER_DESIGN, tdc={"b_hat": 0, "delay": 0.01}), 2, "design.tdc.b_hat",
     "must not be 0: the controller divides by b_hat"),
    (dict(PAPER_DESIGN, reference_model={"poles": [-1, -2, -3], "gain": 1}), 2, "design.reference_model.poles",
     "has 3 entries; the relative degree is r = 2, so give 2 poles"),
    (dict(PAPER_DESIGN, tdo={"gains": [-100], "alpha": 0.8, "delay": 0.001}), 2, "design.tdo.gains",
     "has 1 entries; the relative degree is r = 2, so give 2 gains (K_1 ... K_r)"),
    (dict(PAPER_DESIGN, tdo={"poles": [-100], "alpha": 0.8, "delay": 0.001}), 2, "design.tdo.poles",
     "has 1 entries; the relative degree is r = 2, so give 2 poles"),
], ids=["no design", "r = 0", "b_hat = 0", "model poles", "tdo gains", "tdo poles"])
def test_the_design_s_errors_name_their_key_and_say_what_to_give(design, relative_degree, key, message):
    """Mutants: the messages of a missing design block and of b_hat = 0 changed, the relative degree's error
    without its key, the tdo gains' and poles' count errors without what to give."""
    error = design_error(design, relative_degree)
    assert (error.key, error.message) == (key, message)


def test_a_mimo_output_s_pole_count_error_names_its_relative_degree():
    """quadruple_tank with two reference poles for outputs of relative degree 1. Mutant: the reference model's
    count error without the output's degree (it said "the relative degree is r = 1")."""
    text = (PLANTS / "quadruple_tank.yaml").read_text().replace("    poles: [-0.05]", "    poles: [-0.05, -0.1]")
    plant = parse_plant(text, "q.yaml")
    with pytest.raises(PlantError) as caught:
        design_for(plant, analyze(plant), force=True)
    assert (caught.value.key, caught.value.message) == (
        "design.reference_model.poles", "has 2 entries; output level1 has relative degree r_1 = 1, so give 1 poles")
