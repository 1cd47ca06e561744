"""Survivors of make mutate on toolchain/design.py (docs/benchmarks.md, mutation testing): each test names the
mutants it kills and was run against them (it fails there)."""
from __future__ import annotations

import json
import math

import pytest
import yaml

from toolchain.design import checks_json, format_checks, make_design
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
