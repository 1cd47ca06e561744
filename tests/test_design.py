"""Design stage: numbers from the design block, bad designs, and the checks of the discrete loop.

Expected values come from hand-computed polynomials, the paper's published gains, ERRATA.md,
and an independent step-by-step implementation of the ERRATA loop written here.
"""
from __future__ import annotations

import copy
import dataclasses
import json
import math

import mpmath
import numpy as np
import pytest
import yaml

import toolchain.design as design_module
from toolchain.design import (RATIO_EDGE_TOLERANCE, RATIO_SCAN, checks_json, closed_loop_matrix, format_checks,
                              gain_stability, integrator_chain, make_design, sampled_loop, scan_gain_intervals,
                              spectral_radius, stable_ratio_intervals, zoh_integrator_chain)
from toolchain.errors import PlantError
from toolchain.region import ideal_run
from toolchain.spec import PlantSpec, parse_plant

# plants/third_order.yaml (Lee and Chang, Sec. 4): b(x) = 3 x2^2 + 1, r = 2.
PAPER_PLANT = """\
name: third_order
states: [x1, x2, x3]
inputs: [u]
outputs: [y]
f: [x3 - x2**3, -x2, x1**2 - x3]
g: [0, -1, 1]
h: [x1]
"""
PAPER_DESIGN = {
    "sample_time": 0.001,
    "reference_model": {"coefficients": [-4, -2], "gain": 4},
    "tdc": {"b_hat": 4, "delay": 0.01},
    "tdo": {"gains": [-100, -1000], "alpha": 0.8, "delay": 0.001},
    "precision": "double",
    # b/b_hat = (3 x2^2 + 1) / 4 in [0.25, 0.4375] here: inside the stable interval.
    "check_region": {"x2": [-0.5, 0.5]},
}


def paper_b(points: np.ndarray) -> np.ndarray:
    return 3 * points[:, 1] ** 2 + 1


def chain_plant(order: int) -> str:
    """y^(order) = u: b(x) = 1."""
    states = [f"x{i + 1}" for i in range(order)]
    return (f"name: chain\nstates: [{', '.join(states)}]\ninputs: [u]\noutputs: [y]\n"
            f"f: [{', '.join(states[1:] + ['0'])}]\ng: [{', '.join(['0'] * (order - 1) + ['1'])}]\nh: [x1]\n")


def unit_b(points: np.ndarray) -> np.ndarray:
    return np.ones(len(points))


def plant_with(plant_text: str = PAPER_PLANT, design: dict = PAPER_DESIGN, extra: str = "", **changes) -> PlantSpec:
    """The plant with its design block changed: tdc__delay=0.02 sets design.tdc.delay; None removes a key."""
    block = copy.deepcopy(design)
    for path, value in changes.items():
        *parents, leaf = path.split("__")
        node = block
        for parent in parents:
            node = node[parent]
        if value is None:
            node.pop(leaf, None)
        else:
            node[leaf] = value
    return parse_plant(plant_text + extra + yaml.safe_dump({"design": block}), "test.yaml")


def paper_design(**changes):
    return make_design(plant_with(**changes), 2, paper_b, "minimum_phase", force=True)


# ---------------------------------------------------------------- numbers from poles and gains

def test_paper_numbers_pass_through():
    design = make_design(plant_with(), 2, paper_b, "minimum_phase")
    assert design.reference_coefficients == (-4.0, -2.0)
    assert design.reference_gain == 4.0
    assert design.tdo_gains == (-100.0, -1000.0)
    assert (design.tdc_delay_samples, design.tdo_delay_samples) == (10, 1)
    assert (design.b_hat, design.alpha, design.sample_time) == (4.0, 0.8, 0.001)
    assert design.checks.passed


def test_reference_poles_give_coefficients_and_default_gain():
    # (s + 2)(s + 3) = s^2 + 5 s + 6 = s^2 - a_m2 s - a_m1
    design = paper_design(reference_model={"poles": [-2, -3]})
    assert design.reference_coefficients == pytest.approx((-6.0, -5.0), rel=1e-12)
    assert design.reference_gain == pytest.approx(6.0, rel=1e-12)


def test_complex_reference_poles():
    # (s + 1)^2 + 4 = s^2 + 2 s + 5
    design = paper_design(reference_model={"poles": ["-1+2j", "-1-2j"], "gain": 2})
    assert design.reference_coefficients == pytest.approx((-5.0, -2.0), rel=1e-12)
    assert design.reference_gain == 2.0


def test_default_reference_gain_is_minus_a_m1():
    assert paper_design(reference_model={"coefficients": [-4, -2]}).reference_gain == 4.0
    assert paper_design(reference_model={"coefficients": [-9, -3]}).reference_gain == 9.0


def test_observer_poles_give_gains():
    # (s + 50)^2 + 100 = s^2 + 100 s + 2600 = s^2 - K_1 s - K_2
    design = paper_design(tdo__gains=None, tdo__poles=["-50+10j", "-50-10j"])
    assert design.tdo_gains == pytest.approx((-100.0, -2600.0), rel=1e-12)
    # (s + 10)(s + 100) = s^2 + 110 s + 1000
    design = paper_design(tdo__gains=None, tdo__poles=[-10, -100])
    assert design.tdo_gains == pytest.approx((-110.0, -1000.0), rel=1e-12)


def test_observer_poles_of_the_papers_polynomial_give_the_papers_gains():
    # ERRATA: K = [-100, -1000] <-> s^2 + 100 s + 1000, roots -50 +/- sqrt(1500)
    poles = [-50 + math.sqrt(1500), -50 - math.sqrt(1500)]
    design = paper_design(tdo__gains=None, tdo__poles=poles)
    assert design.tdo_gains == pytest.approx((-100.0, -1000.0), rel=1e-12)


def test_third_order_poles():
    # (s + 1)(s + 2)(s + 3) = s^3 + 6 s^2 + 11 s + 6
    chain = {"sample_time": 0.001, "reference_model": {"poles": [-1, -2, -3]},
             "tdc": {"b_hat": 1, "delay": 0.002}, "tdo": {"poles": [-30, -40, -50], "alpha": 0.8, "delay": 0.001}}
    design = make_design(plant_with(chain_plant(3), chain), 3, unit_b, "none", force=True)
    assert design.reference_coefficients == pytest.approx((-6.0, -11.0, -6.0), rel=1e-12)
    assert design.reference_gain == pytest.approx(6.0, rel=1e-12)
    # (s + 30)(s + 40)(s + 50) = s^3 + 120 s^2 + 4700 s + 60000
    assert design.tdo_gains == pytest.approx((-120.0, -4700.0, -60000.0), rel=1e-12)


def test_delay_that_is_a_float_multiple_is_accepted():
    assert paper_design(tdc__delay=0.003).tdc_delay_samples == 3     # 0.003 / 0.001 = 2.9999999999999996
    assert paper_design(tdc__delay=0.007, tdo__delay=0.003).tdo_delay_samples == 3


def test_alpha_one_is_allowed():
    assert paper_design(tdo__alpha=1).alpha == 1.0


# ---------------------------------------------------------------- bad designs

BAD_DESIGNS = [
    # (changes, key, words the message must contain)
    ({"tdc__delay": 0.0105}, "design.tdc.delay", ["0.01 s (10 samples)", "0.011 s (11 samples)"]),
    ({"tdc__delay": 0.01 * (1 + 1e-8)}, "design.tdc.delay", ["whole multiple"]),
    ({"tdo__delay": 0.0005}, "design.tdo.delay", ["one sample"]),
    ({"tdo__alpha": 0}, "design.tdo.alpha", ["0 < alpha <= 1"]),
    ({"tdo__alpha": 1.2}, "design.tdo.alpha", ["1.2"]),
    ({"tdo__alpha": -0.5}, "design.tdo.alpha", ["-0.5"]),
    # s^2 + 2 s - 4: poles -1 +/- sqrt(5), 1.236 unstable
    ({"reference_model": {"coefficients": [4, -2]}}, "design.reference_model", ["1.236"]),
    ({"reference_model": {"poles": [0.5, -2]}}, "design.reference_model", ["0.5"]),
    ({"reference_model": {"poles": [-1, 0]}}, "design.reference_model", ["not stable"]),
    ({"reference_model": {"poles": ["-1+2j", "-1-3j"]}}, "design.reference_model.poles", ["conjugate"]),
    ({"reference_model": {"coefficients": [-4, -2, -1]}}, "design.reference_model.coefficients", ["r = 2"]),
    ({"reference_model": {"poles": [-1, -2, -3]}}, "design.reference_model.poles", ["r = 2"]),
    # s^2 - 100 s + 1000: poles 50 +/- sqrt(1500) = 11.27, 88.73
    ({"tdo__gains": [100, -1000]}, "design.tdo", ["88.73", "11.27"]),
    ({"tdo__gains": [-100, 1000]}, "design.tdo", ["not stable"]),
    ({"tdo__gains": [-100]}, "design.tdo.gains", ["r = 2"]),
    ({"tdo__gains": None, "tdo__poles": ["-50+10j", -40]}, "design.tdo.poles", ["conjugate"]),
    ({"tdo__gains": None, "tdo__poles": [-10, -20, -30]}, "design.tdo.poles", ["r = 2"]),
    ({"tdc__b_hat": 0}, "design.tdc.b_hat", ["0"]),
]


@pytest.mark.parametrize("force", [False, True])
@pytest.mark.parametrize("changes, key, words", BAD_DESIGNS)
def test_bad_design_raises_at_its_key(changes, key, words, force):
    plant = plant_with(**changes)
    with pytest.raises(PlantError) as caught:
        make_design(plant, 2, paper_b, "minimum_phase", force=force)
    error = caught.value
    assert error.key == key
    assert error.file == "test.yaml"
    assert error.line is not None
    for word in words:
        assert word in error.message


@pytest.mark.parametrize("force", [False, True])
def test_unknown_precision_raises(force):
    plant = plant_with()
    plant = dataclasses.replace(plant, design=dataclasses.replace(plant.design, precision="half"))
    with pytest.raises(PlantError) as caught:
        make_design(plant, 2, paper_b, "minimum_phase", force=force)
    assert caught.value.key == "design.precision"


def test_missing_design_block_raises():
    with pytest.raises(PlantError) as caught:
        make_design(parse_plant(PAPER_PLANT, "test.yaml"), 2, paper_b, "minimum_phase", force=True)
    assert caught.value.key == "design"


# ---------------------------------------------------------------- the exact discrete loop

def erratum_loop(design, b: float, state: np.ndarray, steps: int) -> np.ndarray:
    """ERRATA.md's discrete algorithm (command 0) on y^(r) = b u under a zero-order hold, in plain Python.

    `state` uses closed_loop_matrix's layout; returns the states after 1 ... steps samples.
    """
    r, d, ds = design.relative_degree, design.tdc_delay_samples, design.tdo_delay_samples
    history = max(d, ds)
    ts, b_hat, alpha = design.sample_time, design.b_hat, design.alpha
    a_m, k = design.reference_coefficients, design.tdo_gains
    y = [float(v) for v in state[:r]]                        # y, y', ..., y^(r-1)
    zhat = [float(v) for v in state[r:2 * r]]
    u_past = [float(v) for v in state[2 * r:2 * r + history]]   # u_{k-1}, u_{k-2}, ...
    w_past = [float(v) for v in state[2 * r + history:]]
    trajectory = []
    for _ in range(steps):
        e = zhat[0] - y[0]
        u = u_past[d - 1] + (-w_past[d - 1] + sum(a * z for a, z in zip(a_m, zhat))) / b_hat
        w = alpha * (w_past[ds - 1] - b_hat * u_past[ds - 1] + b_hat * u) + k[-1] * e
        zhat = [zhat[i] + ts * (zhat[i + 1] + k[i] * e) for i in range(r - 1)] + [zhat[-1] + ts * w]
        # y^(r) = b u, u held: each derivative is a Taylor polynomial that ends at the input.
        y = [sum(y[j] * ts ** (j - i) / math.factorial(j - i) for j in range(i, r))
             + b * u * ts ** (r - i) / math.factorial(r - i) for i in range(r)]
        u_past = [u] + u_past[:-1]
        w_past = [w] + w_past[:-1]
        trajectory.append(y + zhat + u_past + w_past)
    return np.array(trajectory)


def test_zoh_of_integrator_chains():
    ts = 0.01
    ad, bd = zoh_integrator_chain(2, ts)
    np.testing.assert_allclose(ad, [[1, ts], [0, 1]], rtol=1e-15)
    np.testing.assert_allclose(bd, [ts ** 2 / 2, ts], rtol=1e-15)
    ad, bd = zoh_integrator_chain(3, ts)
    np.testing.assert_allclose(ad, [[1, ts, ts ** 2 / 2], [0, 1, ts], [0, 0, 1]], rtol=1e-15)
    np.testing.assert_allclose(bd, [ts ** 3 / 6, ts ** 2 / 2, ts], rtol=1e-15)


LOOPS = [
    # (plant text, design block, relative degree, b)
    (PAPER_PLANT, PAPER_DESIGN, 2, 1.0),
    (PAPER_PLANT, PAPER_DESIGN, 2, 4.0),
    (chain_plant(3), {"sample_time": 0.002, "reference_model": {"poles": [-1, -2, -3]},
                      "tdc": {"b_hat": 2, "delay": 0.004}, "tdo": {"poles": [-30, -40, -50], "alpha": 0.7,
                                                                 "delay": 0.006}}, 3, 1.5),
    (chain_plant(1), {"sample_time": 0.01, "reference_model": {"coefficients": [-3]},
                      "tdc": {"b_hat": 1, "delay": 0.01},
                      "tdo": {"gains": [-20], "alpha": 0.9, "delay": 0.01}}, 1, 0.8),
]


@pytest.mark.parametrize("plant_text, block, relative_degree, b", LOOPS)
def test_matrix_matches_step_by_step_loop(plant_text, block, relative_degree, b):
    design = make_design(plant_with(plant_text, block), relative_degree, unit_b, "none", force=True)
    matrix = closed_loop_matrix(design, b)
    state = np.random.default_rng(7).normal(size=matrix.shape[0])
    expected = erratum_loop(design, b, state, 300)
    powers = []
    for _ in range(300):
        state = matrix @ state
        powers.append(state)
    scale = np.abs(expected).max()
    np.testing.assert_allclose(np.array(powers), expected, rtol=1e-9, atol=1e-11 * scale)


@pytest.mark.parametrize("plant_text, block, relative_degree, b", LOOPS)
def test_spectral_radius_is_that_of_the_full_matrix(plant_text, block, relative_degree, b):
    design = make_design(plant_with(plant_text, block), relative_degree, unit_b, "none", force=True)
    for ratio in (0.01, 0.3, 1.0, 2.5):
        full = np.abs(np.linalg.eigvals(closed_loop_matrix(design, ratio * design.b_hat))).max()
        assert spectral_radius(design, ratio) == pytest.approx(full, rel=1e-9)


def test_loop_depends_on_b_over_b_hat_only():
    first = paper_design(tdc__b_hat=4)
    second = paper_design(tdc__b_hat=10)
    radius = lambda design, b: np.abs(np.linalg.eigvals(closed_loop_matrix(design, b))).max()
    assert radius(first, 2.0) == pytest.approx(radius(second, 5.0), rel=1e-9)


def growth(design, ratio: float, steps: int = 20000) -> float:
    """How much the step-by-step loop, started with y = 1 and all else 0, grows over its second half."""
    size = closed_loop_matrix(design, 1.0).shape[0]
    state = np.zeros(size)
    state[0] = 1.0
    peaks = np.abs(erratum_loop(design, ratio * design.b_hat, state, steps)).max(axis=1)
    return peaks[-steps // 10:].max() / peaks[steps // 2 - steps // 10:steps // 2].max()


def test_paper_design_is_unstable_at_b_equal_b_hat():
    # The textbook condition 0 < b/b_hat < 2 says b = b_hat is safe; the exact loop disagrees.
    design = paper_design()
    assert design.checks.stable_ratio_interval is None
    assert growth(design, 1.0) > 1e10
    # b(0)/b_hat = 1/4 at the operating point: the loop decays.
    assert growth(design, 0.25) < 1e-3


def test_paper_stable_interval_is_narrow_and_its_edges_are_right():
    design = paper_design()
    intervals = design.checks.stable_ratio_intervals
    assert len(intervals) == 1
    low, high = intervals[0]
    assert 0 < low < 0.25 < high < 1            # inside (0, 2), and far narrower
    # The independent step-by-step loop decays just inside each edge and grows just outside.
    assert growth(design, low * 2) < 1
    assert growth(design, high * 0.95) < 1
    assert growth(design, low * 0.6) > 1
    assert growth(design, high * 1.05) > 1


# ---------------------------------------------------------------- the design checks

# The paper's command (plants/third_order.yaml): a unit step for 10 s from rest at 0.
PAPER_RUN = "simulation: {duration: 10, reference: {kind: step, value: 1.0}}\n"


def paper_ideal_run(step: float = 1e-3) -> np.ndarray:
    """The states of the paper plant while y follows the reference model y'' = -4 y - 2 y' + 4 exactly from
    rest (t = 0 ... 10 s every 1 ms), built from the normal form, not from the plant's equations: y in closed
    form, eta = x2 + x3 from eta' = y^2 - eta (RK4 at `step`), x2 from x2 + x2^3 = eta - y' (y' = x3 - x2^3),
    x3 = eta - x2."""
    w = math.sqrt(3.0)
    y = lambda t: 1 - np.exp(-t) * (np.cos(w * t) + np.sin(w * t) / w)
    t = np.arange(0.0, 10.0 + step / 2, step)
    eta = np.zeros_like(t)
    for k in range(len(t) - 1):
        f = lambda time, e: y(time) ** 2 - e
        k1 = f(t[k], eta[k])
        k2 = f(t[k] + step / 2, eta[k] + step / 2 * k1)
        k3 = f(t[k] + step / 2, eta[k] + step / 2 * k2)
        k4 = f(t[k] + step, eta[k] + step * k3)
        eta[k + 1] = eta[k] + step / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    every = round(1e-3 / step)
    t, eta = t[::every], eta[::every]
    dy = 4 / w * np.exp(-t) * np.sin(w * t)
    x2 = np.array([np.roots([1.0, 0.0, 1.0, -c]).real[np.argmin(abs(np.roots([1.0, 0.0, 1.0, -c]).imag))]
                   for c in eta - dy])
    return np.column_stack((y(t), x2, eta - x2))


def test_the_default_region_is_a_tube_around_the_ideal_run():
    """The box it reports is the ideal run's (and the operating point's) widened by a quarter of each state's
    range; b(x) = 3 x2^2 + 1 is largest at the tube's edge beyond the run's largest |x2|."""
    run = np.vstack((paper_ideal_run(), np.zeros(3)))
    low, high = run.min(axis=0), run.max(axis=0)
    width = 0.25 * (high - low)
    checks = make_design(plant_with(extra=PAPER_RUN, check_region=None), 2, paper_b, "minimum_phase",
                         force=True).checks
    for i, x in enumerate(("x1", "x2", "x3")):
        # the tube is sampled around 500 of the run's 10,001 states (every 20 ms): extremes to ~1e-4
        assert checks.region[x] == pytest.approx((low[i] - width[i], high[i] + width[i]), abs=1e-3 * (high[i] - low[i]))
    largest = max(abs(low[1]), abs(high[1])) + width[1]
    assert checks.b_ratio_max == pytest.approx((3 * largest ** 2 + 1) / 4, rel=1e-3)
    assert checks.b_ratio_min == 0.25                                   # x2 = 0 at the start
    assert "ideal run" in checks.region_source and "25%" in checks.region_source
    design = make_design(plant_with(extra=PAPER_RUN, check_region=None), 2, paper_b, "minimum_phase", force=True)
    assert checks_json(design)["region_source"] == checks.region_source


def test_the_paper_design_still_fails_over_the_default_region_and_force_returns_it():
    plant = plant_with(extra=PAPER_RUN, check_region=None)
    with pytest.raises(PlantError) as caught:
        make_design(plant, 2, paper_b, "minimum_phase")
    assert caught.value.key == "design"
    design = make_design(plant, 2, paper_b, "minimum_phase", force=True)
    checks = design.checks
    assert not checks.passed and len(checks.failures) == 1 and checks.spectral_radius_max > 1
    low, high = checks.stable_ratio_intervals[0]
    assert checks.b_ratio_max > high                                    # the tube's b/b_hat leaves (0.0201, 0.573)
    b_min, b_max = 4 * checks.b_ratio_min, 4 * checks.b_ratio_max
    # The hint: b_hat in (b_max / high, b_min / low).
    assert f"{b_max / high:.4g}" in checks.failures[0] and f"{b_min / low:.4g}" in checks.failures[0]
    assert checks.failures[0] in caught.value.message
    text = format_checks(design)
    assert "FAILED" in text and checks.failures[0] in text and "the default check region: the states" in text
    summary = json.loads(json.dumps(checks_json(design)))
    assert summary["passed"] is False and summary["failures"] == list(checks.failures)


def test_a_b_hat_inside_the_hint_passes_the_default_region():
    failed = make_design(plant_with(extra=PAPER_RUN, check_region=None), 2, paper_b, "minimum_phase", force=True)
    b_min, b_max = 4 * failed.checks.b_ratio_min, 4 * failed.checks.b_ratio_max
    low, high = failed.checks.stable_ratio_intervals[0]
    b_hat = math.sqrt(b_max / high * b_min / low)                       # the middle of the hint
    design = make_design(plant_with(extra=PAPER_RUN, check_region=None, tdc__b_hat=b_hat), 2, paper_b, "minimum_phase")
    assert design.checks.passed
    assert (design.checks.b_ratio_min, design.checks.b_ratio_max) == pytest.approx((b_min / b_hat, b_max / b_hat))


def test_region_from_the_plant_file():
    design = make_design(plant_with(), 2, paper_b, "minimum_phase")
    checks = design.checks
    assert dict(checks.region) == {"x1": (0.0, 0.0), "x2": (-0.5, 0.5), "x3": (0.0, 0.0)}
    assert checks.region_source == "design.check_region"
    assert (checks.b_ratio_min, checks.b_ratio_max) == pytest.approx((0.25, 1.75 / 4), rel=1e-12)
    assert checks.passed and checks.spectral_radius_max < 1
    assert "passed" in format_checks(design)
    assert checks_json(design)["passed"] is True


def test_region_states_not_named_stay_at_the_operating_point():
    plant = plant_with(extra="operating_point: {x2: 2}\n", check_region={"x1": [-1, 1]})
    checks = make_design(plant, 2, paper_b, "minimum_phase", force=True).checks
    assert checks.region["x2"] == (2.0, 2.0)
    assert checks.b_ratio_min == checks.b_ratio_max == pytest.approx(13 / 4, rel=1e-12)


def test_without_a_command_the_default_is_the_operating_point_widened_by_a_quarter_of_each_value():
    """No simulation block: no ideal run. x2 = 2 gives [1.5, 2.5]; the states at 0 are held there, and b(x),
    which depends on x2 only, draws no warning for them."""
    plant = plant_with(extra="operating_point: {x2: 2, x3: -0.4}\n", check_region=None)
    checks = make_design(plant, 2, paper_b, "minimum_phase", force=True).checks
    assert checks.region["x1"] == (0.0, 0.0) and checks.region["x2"] == (1.5, 2.5)
    assert checks.region["x3"] == pytest.approx((-0.5, -0.3), rel=1e-15)      # -0.4 -+ 0.1 in doubles
    assert (checks.b_ratio_min, checks.b_ratio_max) == pytest.approx(((3 * 1.5 ** 2 + 1) / 4, (3 * 2.5 ** 2 + 1) / 4))
    assert "no simulation block" in checks.region_source
    assert not any("holds at 0" in warning for warning in checks.warnings)


def test_a_state_held_at_0_that_b_depends_on_is_named_in_a_warning():
    checks = make_design(plant_with(check_region=None), 2, paper_b, "minimum_phase", force=True).checks
    assert dict(checks.region) == {"x1": (0.0, 0.0), "x2": (0.0, 0.0), "x3": (0.0, 0.0)}
    held = [warning for warning in checks.warnings if "holds at 0" in warning]
    assert len(held) == 1 and "depends on x2" in held[0] and "design.check_region.x2" in held[0]


def test_a_reference_model_too_fast_for_the_ideal_runs_steps_falls_back_to_the_operating_point():
    # 10 s in at most 20,000 steps of 0.5 ms: |p| h = 1000 * 5e-4 = 0.5 resolves poles of 1000 rad/s, not 2000
    fast = {"coefficients": [-4e6, -4e3], "gain": 4e6}                  # a double pole at -2000
    plant = plant_with(extra=PAPER_RUN.replace("value: 1.0", "value: 1.0}, initial_state: {x2: 0.4"),
                       check_region=None, sample_time=1e-5, tdc__delay=1e-5, tdo__delay=1e-5, reference_model=fast)
    checks = make_design(plant, 2, paper_b, "minimum_phase", force=True).checks
    assert "too long for the reference model's pole at 2000 rad/s" in checks.region_source
    assert checks.region["x2"] == pytest.approx((-0.1, 0.5))            # [0, 0.4] widened by 0.25 * 0.4


def test_the_ideal_run_is_remembered_and_the_same_each_time():
    first = make_design(plant_with(extra=PAPER_RUN, check_region=None), 2, paper_b, "minimum_phase", force=True)
    again = make_design(plant_with(extra=PAPER_RUN, check_region=None, tdc__b_hat=10), 2, paper_b, "minimum_phase",
                        force=True)
    assert dict(first.checks.region) == dict(again.checks.region)
    assert ideal_run(plant_with(extra=PAPER_RUN, check_region=None), first) is ideal_run(
        plant_with(extra=PAPER_RUN, check_region=None, tdc__b_hat=10), again)


def line_of(plant: PlantSpec, key: str) -> str:
    return f"(line {plant.lines[key]})"


def test_b_that_is_not_finite_fails_at_the_region_key_with_its_range_and_line():
    def b_with_a_pole(points):
        with np.errstate(divide="ignore"):
            return 1 / points[:, 1]
    plant = plant_with(check_region={"x1": [-1, 1], "x2": [-0.5, 0.5]})
    checks = make_design(plant, 2, b_with_a_pole, "minimum_phase", force=True).checks
    failure, = [failure for failure in checks.failures if "not finite" in failure]
    assert f"design.check_region.x2 = [-0.5, 0.5] {line_of(plant, 'design.check_region.x2')} holds a point " \
           f"where b(x) is singular" in failure
    assert "design.check_region.x1" not in failure                     # b(x) does not depend on x1
    assert "narrow design.check_region.x2 to a range where b(x) is finite" in failure


def test_b_that_changes_sign_fails_once_at_the_region_key():
    plant = plant_with(check_region={"x2": [-0.5, 0.5]})
    checks = make_design(plant, 2, lambda points: points[:, 1], "minimum_phase", force=True).checks
    assert len(checks.failures) == 1                                    # not again as a b/b_hat range
    assert checks.failures[0].startswith("b(x) vanishes or changes sign in the check region (it ranges over "
                                         "[-0.5, 0.5]): design.check_region.x2 = [-0.5, 0.5] "
                                         f"{line_of(plant, 'design.check_region.x2')} holds a point where b(x) = 0")


def test_a_default_region_that_meets_b_of_both_signs_says_so_and_names_the_key_to_give():
    """The command takes y = x1 from 0.5 to -0.5 through the b(x) = x1 = 0 that no design can cross."""
    text = PAPER_RUN.replace("value: 1.0", "value: -0.5}, initial_state: {x1: 0.5")
    plant = plant_with(extra="operating_point: {x1: 0.5}\n" + text, check_region=None)
    checks = make_design(plant, 2, lambda points: points[:, 0], "minimum_phase", force=True).checks
    failure, = checks.failures
    assert "vanishes or changes sign" in failure and "of the default check region (the states of the ideal run" in failure
    assert "give design.check_region.x1" in failure


def test_b_with_the_wrong_sign_fails():
    checks = make_design(plant_with(tdc__b_hat=-4), 2, paper_b, "minimum_phase", force=True).checks
    assert checks.b_ratio_max < 0
    assert any("opposite" in failure for failure in checks.failures)


def test_non_minimum_phase_is_rejected():
    plant = plant_with()
    with pytest.raises(PlantError) as caught:
        make_design(plant, 2, paper_b, "non_minimum_phase")
    assert caught.value.key == "design" and "non-minimum-phase" in caught.value.message
    checks = make_design(plant, 2, paper_b, "non_minimum_phase", force=True).checks
    assert len(checks.failures) == 1 and checks.zero_dynamics == "non_minimum_phase"


@pytest.mark.parametrize("zero_dynamics", ["minimum_phase", "inconclusive", "none"])
def test_other_zero_dynamics_pass(zero_dynamics):
    assert make_design(plant_with(), 2, paper_b, zero_dynamics).checks.passed


def test_delay_beyond_the_bound_is_an_error():
    with pytest.raises(PlantError, match="more than the 250") as info:
        make_design(plant_with(tdc__delay=10.0), 2, paper_b, "minimum_phase", force=True)
    assert info.value.key == "design.tdc.delay"


@pytest.mark.parametrize("sample_time, delay, says", [
    (1e-300, 1e300, "1e+300 s is inf samples"),             # delay / sample_time overflows: round(inf) raised
    (1e-300, 0.005, "0.005 s is 5e+297 samples"),            # a 298-digit count of samples was printed
])
def test_a_delay_of_astronomically_many_samples_is_the_same_error(sample_time, delay, says):
    with pytest.raises(PlantError, match="more than the 250") as info:
        make_design(plant_with(sample_time=sample_time, tdc__delay=delay), 2, paper_b, "minimum_phase", force=True)
    assert info.value.key == "design.tdc.delay" and says in info.value.message


def test_overflowing_design_numbers_fail_the_check_instead_of_crashing():
    plant = plant_with(tdc__b_hat=1e-300, tdo__gains=[-1.0, -179769314.0])
    design = make_design(plant, 2, paper_b, "minimum_phase", force=True)
    assert not design.checks.passed


# ---------------------------------------------------------------- the edges of the stable intervals

def random_designs(count: int, seed: int) -> list:
    """Designs of every relative degree 1-3 with delays up to 30 samples, reference and observer poles
    spread over decades, any alpha: a seeded sample."""
    rng = np.random.default_rng(seed)
    designs = []
    for _ in range(count):
        r = int(rng.integers(1, 4))
        model = -np.sort(10 ** rng.uniform(0, 2, r))
        observer = -10 ** rng.uniform(1.5, 3.5, r)
        block = {"sample_time": float(10 ** rng.uniform(-4, -2)),
                 "reference_model": {"poles": [float(p) for p in model]},
                 "tdc": {"b_hat": float(10 ** rng.uniform(-2, 3)), "delay": 0},
                 "tdo": {"poles": [float(p) for p in observer], "alpha": float(rng.uniform(0.05, 1)), "delay": 0}}
        block["tdc"]["delay"] = int(rng.integers(1, 31)) * block["sample_time"]
        block["tdo"]["delay"] = int(rng.integers(1, 31)) * block["sample_time"]
        designs.append(make_design(plant_with(chain_plant(r), block), r, unit_b, "none", force=True))
    return designs


EDGE_DESIGNS = [make_design(plant_with(text, block), r, unit_b, "none", force=True) for text, block, r, _ in LOOPS]
EDGE_DESIGNS += random_designs(16, seed=1)


def precise_radius(loop, ratio: float) -> float:
    """The spectral radius with the eigenvalues near it refined in 30 digits (mpmath inverse iteration
    from numpy's values), where double eigenvalues are too coarse to tell."""
    matrix = loop.matrix(ratio)
    eigenvalues = np.linalg.eigvals(matrix)
    top = np.max(np.abs(eigenvalues))
    with mpmath.workdps(30):
        exact = mpmath.matrix(matrix.tolist())
        refined = []
        for guess in eigenvalues[np.abs(eigenvalues) > top - 1e-9]:
            shifted = exact - mpmath.mpc(guess) * mpmath.eye(len(matrix))
            vector = mpmath.matrix([1] * len(matrix))
            for _ in range(4):
                vector = mpmath.lu_solve(shifted, vector)
                vector = vector / mpmath.norm(vector)
            value = (vector.H * exact * vector)[0] / (vector.H * vector)[0]
            refined.append(float(abs(value)))
    return max(refined)


@pytest.mark.parametrize("design", EDGE_DESIGNS, ids=[f"design{i}" for i in range(len(EDGE_DESIGNS))])
def test_edges_agree_with_the_bisection_scan(design):
    """The edge method against the scan it replaced (1,000 points, each edge bisected to 1e-9): the same
    intervals, each end within the scan's 1e-9 (the scan keeps the stable side of its last bracket).
    Where a mode crosses the circle slowly, the scan's double eigenvalues (radius known to about
    1e-12) place the edge less well than that; there eigenvalues refined in 30 digits say which edge is right."""
    loop = sampled_loop(design, integrator_chain(design))
    fast, slow = gain_stability(loop).intervals, scan_gain_intervals(loop)
    assert len(fast) == len(slow)
    for edge, scan_edge in zip(np.ravel(fast), np.ravel(slow)):
        if abs(edge - scan_edge) > RATIO_EDGE_TOLERANCE * scan_edge:
            assert abs(precise_radius(loop, edge) - 1) <= 1e-13 < abs(precise_radius(loop, scan_edge) - 1)


def test_the_edge_designs_have_edges():
    """The comparison above is not empty: a third of the designs have a stable interval with two real edges."""
    with_edges = [design for design in EDGE_DESIGNS
                  if any(RATIO_SCAN[0] < lo and hi < RATIO_SCAN[1] for lo, hi in stable_ratio_intervals(design))]
    assert len(with_edges) >= len(EDGE_DESIGNS) // 3


def test_the_transfer_function_is_that_of_the_whole_loop():
    """G(e^(i theta)) with the delay line eliminated against a dense solve of (z I - base) x = b."""
    design = paper_design(tdc__delay=0.03, tdo__delay=0.007)
    loop = sampled_loop(design, integrator_chain(design))
    theta = np.array([1e-3, 0.1, 1.0, 2.5, 3.1])
    dense = [loop.input_row @ np.linalg.solve(np.exp(1j * t) * np.eye(len(loop.base)) - loop.base, loop.input_column)
             for t in theta]
    np.testing.assert_allclose(loop.transfer(theta), dense, rtol=1e-10)


def test_extreme_numbers_bound_the_edge_search_and_fall_back_to_the_scan(monkeypatch):
    """b_hat = 6.6e-301 makes G(e^(i theta)) overflow almost everywhere: refining its phase doubled the
    grid 40 times (a MemoryError after minutes). The search now stops at EDGE_POINTS_PER_STATE points per
    loop state and the scan decides, so the design fails its check within bounded work."""
    evaluated = []
    original = design_module.SampledLoop.transfer
    monkeypatch.setattr(design_module.SampledLoop, "transfer",
                        lambda loop, theta: evaluated.append(len(theta)) or original(loop, theta))
    scans = []
    original_scan = design_module.scan_gain_intervals
    monkeypatch.setattr(design_module, "scan_gain_intervals",
                        lambda *args: scans.append(1) or original_scan(*args))
    design = paper_design(tdc__b_hat=6.6e-301)
    assert not design.checks.passed
    assert scans, "the scan decides where the edge search gives up"
    size = 2 * 2 + max(design.tdc_delay_samples, design.tdo_delay_samples)
    assert max(evaluated) <= design_module.EDGE_POINTS_PER_STATE * size * 4
    # an ordinary design never needs the scan
    scans.clear()
    assert paper_design().checks.stable_ratio_intervals and not scans


def test_long_delays_cost_a_bounded_number_of_eigenvalue_solves(monkeypatch):
    """d = 250 samples (the longest the design accepts): the scan took about 1,300 eigenvalue solves of the
    254-state loop; the edges take one for the law, one per sub-interval and one per sampled ratio."""
    solves = []
    original = design_module._eigenvalues
    monkeypatch.setattr(design_module, "_eigenvalues", lambda matrix: solves.append(len(matrix)) or original(matrix))
    chain = {"sample_time": 4e-5, "reference_model": {"coefficients": [-4, -2], "gain": 4},
             "tdc": {"b_hat": 4, "delay": 0.01}, "tdo": {"gains": [-100, -1000], "alpha": 0.8, "delay": 4e-5},
             "check_region": {"x2": [-0.5, 0.5]}}
    design = make_design(plant_with(design=chain), 2, paper_b, "minimum_phase", force=True)
    assert design.tdc_delay_samples == 250
    assert len(solves) <= 12 and max(solves) == 254
    (low, high), = design.checks.stable_ratio_intervals
    assert 0.01 < low < high < 1
    # the edges are edges: the loop is stable just inside each and unstable just outside
    for edge, inward in ((low, 1 + 1e-6), (high, 1 - 1e-6)):
        assert spectral_radius(design, edge * inward) < 1 < spectral_radius(design, edge / inward)


def test_the_radius_at_b_hat_is_that_of_the_full_loop_matrix_and_is_printed():
    """The paper's design is unstable at b = b_hat: the checks carry the nominal loop's spectral radius
    there, equal to that of closed_loop_matrix (the u and w histories written out), and print it."""
    design = paper_design()
    full = float(np.max(np.abs(np.linalg.eigvals(closed_loop_matrix(design, design.b_hat)))))
    assert design.checks.spectral_radius_at_b_hat == pytest.approx(full, rel=1e-9)
    assert full > 1
    assert f"spectral radius {full:.6g}" in format_checks(design)
    assert checks_json(design)["spectral_radius_at_b_hat"] == pytest.approx(full, rel=1e-9)


def test_the_scan_fallback_counts_its_eigenvalue_solves(monkeypatch):
    """Where the edge search gives up, gain_stability's count is the scan's own, solve by solve."""
    loop = sampled_loop(paper_design(), integrator_chain(paper_design()))
    monkeypatch.setattr(design_module, "_edge_gains", lambda loop, modes: None)
    spectra = []
    original = design_module.loop_spectrum
    monkeypatch.setattr(design_module, "loop_spectrum",
                        lambda loop, gain: spectra.append(gain) or original(loop, gain))
    result = gain_stability(loop, [0.3])
    assert result.eigenvalue_solves == len(spectra) + 1          # + 1: law_modes, not a loop_spectrum call
    assert result.intervals == scan_gain_intervals(loop)
