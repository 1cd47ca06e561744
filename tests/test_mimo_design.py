"""The MIMO design (toolchain.mimo.design): numbers and errors at the right keys, and the exact sampled loop
against a hand-written simulation of the law, the decoupled fast path, and the single-input loop at m = 1."""
from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import sympy as sp
import yaml

from conftest import PLANTS, paper_design
from toolchain.design import closed_loop_matrix
from toolchain.errors import PlantError
from toolchain.mimo.design import (Channel, MimoDesign, MimoDesignChecks, decoupled_radii, full_loop_radii,
                                   integrator_chains, make_mimo_design, mimo_checks_json, mimo_loop)
from toolchain.mimo.analysis import analyze_mimo
from toolchain.spec import (ChannelSpec, MimoDesignSpec, PlantSpec, ReferenceModelSpec, SimulationSpec, TdoSpec,
                           parse_plant, plant_from_dict)

TS = 0.001


def monic(poles) -> tuple[float, ...]:
    """c_1 ... c_r of prod(s - p)."""
    return tuple(float(c) for c in np.poly(poles)[1:])


def channel(output: str, model_poles, observer_poles, alpha: float, ds: int) -> Channel:
    """A channel from poles, written out here (not through the design's helpers)."""
    c = monic(model_poles)
    return Channel(output=output, relative_degree=len(model_poles),
                   reference_coefficients=tuple(-v for v in reversed(c)), reference_gain=c[-1],
                   tdo_gains=tuple(-v for v in monic(observer_poles)), alpha=alpha,
                   tdo_delay_samples=ds)


def design(channels, b_hat, d: int = 1) -> MimoDesign:
    b_hat = np.array(b_hat, dtype=float)
    checks = MimoDesignChecks(region={}, region_source="", spectral_radius_max=math.nan, decoupling_norm_max=math.nan,
                              zero_dynamics="none", failures=())
    return MimoDesign(name="hand", plant_file="hand.yaml", inputs=tuple(f"u{i}" for i in range(len(channels))),
                      outputs=tuple(c.output for c in channels), sample_time=TS, channels=tuple(channels),
                      b_hat=tuple(map(tuple, b_hat)), b_hat_inverse=tuple(map(tuple, np.linalg.inv(b_hat))),
                      tdc_delay_samples=d, input_limits=None, precision="double", checks=checks)


MIXED = design([channel("y1", [-10, -10], [-200, -200], 0.8, 1), channel("y2", [-15], [-150], 0.6, 2)],
               [[4.0, 1.0], [0.5, 3.0]], d=1)
SHARED = design([channel("y1", [-10, -10], [-200, -200], 0.8, 1), channel("y2", [-10, -10], [-200, -200], 0.8, 1)],
                [[4.0, 1.0], [0.5, 3.0]], d=2)
DELAYED = design([channel("y1", [-12], [-180], 0.7, 3), channel("y2", [-9, -9], [-220, -220], 0.85, 1)],
                 [[2.0, 0.7], [-0.4, 1.5]], d=2)     # r = (1, 2), ds_1 = 3 > d = 2 > ds_2 = 1
COUPLING = np.array([[1.0, 0.3], [-0.2, 0.7]])      # b = s * COUPLING


def simulated_growth(design: MimoDesign, b: np.ndarray, steps: int, seed: int = 0) -> float:
    """The growth per sample, ln(|X_N| / |X_N/2|) / (N / 2), of the law of docs/mimo.md written out by hand
    around y_i^(r_i) = (b u)_i (exact zero-order hold of each chain), command 0, from a random state."""
    rng = np.random.default_rng(seed)
    m, d = design.num_outputs, design.tdc_delay_samples
    b_hat, inverse = np.array(design.b_hat), np.linalg.inv(np.array(design.b_hat))
    history = max(d, *(c.tdo_delay_samples for c in design.channels))
    y = [rng.normal(size=c.relative_degree) for c in design.channels]          # y_i, y_i', ...
    zhat = [rng.normal(size=c.relative_degree) for c in design.channels]
    u_past = [rng.normal(size=m) for _ in range(history)]                      # u_past[-j] = u_{k-j}
    w_past = [rng.normal(size=m) for _ in range(history)]
    log_scale, logs = 0.0, []
    for _ in range(steps):
        e = np.array([zhat[i][0] - y[i][0] for i in range(m)])
        v = np.array([sum(a * z for a, z in zip(c.reference_coefficients, zhat[i]))
                      for i, c in enumerate(design.channels)])
        u = u_past[-d] + inverse @ (-w_past[-d] + v)
        w = np.array([c.alpha * (w_past[-c.tdo_delay_samples][i] - (b_hat @ u_past[-c.tdo_delay_samples])[i]
                                 + (b_hat @ u)[i]) + c.tdo_gains[-1] * e[i] for i, c in enumerate(design.channels)])
        for i, c in enumerate(design.channels):
            r = c.relative_degree
            new = zhat[i].copy()
            for j in range(r - 1):
                new[j] = zhat[i][j] + TS * (zhat[i][j + 1] + c.tdo_gains[j] * e[i])
            new[r - 1] = zhat[i][r - 1] + TS * w[i]
            zhat[i] = new
            drive = (b @ u)[i]
            y[i] = np.array([sum(TS ** l / math.factorial(l) * y[i][j + l] for l in range(r - j))
                             + TS ** (r - j) / math.factorial(r - j) * drive for j in range(r)])
        u_past = u_past[1:] + [u]
        w_past = w_past[1:] + [w]
        size = math.sqrt(sum(float(v @ v) for v in (*y, *zhat, *u_past, *w_past)))
        scale = 1.0 / size                                   # the loop is linear: rescale, keep the logarithm
        y, zhat = [v * scale for v in y], [v * scale for v in zhat]
        u_past, w_past = [v * scale for v in u_past], [v * scale for v in w_past]
        log_scale += math.log(size)
        logs.append(log_scale)
    return (logs[-1] - logs[steps // 2 - 1]) / (steps - steps // 2)


def stability_edge(design: MimoDesign, low: float, high: float) -> float:
    """The s in (low, high) where the check's spectral radius at b = s COUPLING crosses 1 (stable at low)."""
    radius = lambda s: full_loop_radii(design, (s * COUPLING)[np.newaxis])[0]
    assert radius(low) < 1 < radius(high)
    for _ in range(50):
        middle = (low + high) / 2
        low, high = (middle, high) if radius(middle) < 1 else (low, middle)
    return low


@pytest.mark.parametrize("loop", [MIXED, SHARED, DELAYED], ids=["mixed", "shared", "delayed"])
def test_hand_written_loop_grows_exactly_when_the_radius_exceeds_one(loop):
    edge = stability_edge(loop, 0.3, 4.0)
    for s in (0.9 * edge, 1.1 * edge):
        b = s * COUPLING
        radius = full_loop_radii(loop, b[np.newaxis])[0]
        growth = simulated_growth(loop, b, 6000)
        assert (growth > 0) == (radius > 1)
        assert growth == pytest.approx(math.log(radius), abs=2e-4)


def test_decoupled_fast_path_equals_the_full_loop_matrix():
    rng = np.random.default_rng(3)
    rotation = lambda t: np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    b = [np.array(SHARED.b_hat) * rng.uniform(0.05, 1.5, (2, 2)) for _ in range(40)]
    b += [0.3 * rotation(t) @ np.array(SHARED.b_hat) for t in (0.3, 1.0, 2.0)]    # complex eigenvalues of b B_hat^-1
    b = np.array(b)
    assert np.iscomplex(np.linalg.eigvals(b[-1] @ np.linalg.inv(np.array(SHARED.b_hat)))).any()
    full, decoupled = full_loop_radii(SHARED, b), decoupled_radii(SHARED, b)
    assert (full < 1).any() and (full > 1).any()
    np.testing.assert_allclose(decoupled, full, rtol=1e-9)


def test_single_output_loop_is_the_siso_loop_of_the_paper_design():
    paper = paper_design()
    single = design([Channel("y", 2, paper.reference_coefficients, paper.reference_gain, paper.tdo_gains, paper.alpha,
                             paper.tdo_delay_samples)], [[paper.b_hat]], d=paper.tdc_delay_samples)
    loop = mimo_loop(single, integrator_chains(single))
    for b in (0.5, 1.0, 4.0, 7.0):
        siso = closed_loop_matrix(paper, b)
        np.testing.assert_allclose(loop.matrix(np.array([[b]])), siso, rtol=1e-12, atol=1e-15)
        radius = max(abs(np.linalg.eigvals(siso)))
        assert full_loop_radii(single, np.array([[[b]]]))[0] == pytest.approx(radius, rel=1e-10)
        assert decoupled_radii(single, np.array([[[b]]]))[0] == pytest.approx(radius, rel=1e-10)


# ---------------------------------------------------------------- make_mimo_design on a hand-built plant

p1, p2, v1, v2 = sp.symbols("p1 p2 v1 v2")
C, K = sp.symbols("c k")
B0 = np.array([[1.0, 0.3], [0.3, 2.0]])


class Analysis:
    """What make_mimo_design reads of a MimoAnalysis, for g of the plant below."""
    def __init__(self, relative_degree=(2, 2), well_defined=True, reason=""):
        self.relative_degree, self.well_defined, self.zero_dynamics = relative_degree, well_defined, None
        self.reason = reason

    def b_function(self):
        def b(points):
            out = np.empty((len(points), 2, 2))
            out[:] = B0
            out[:, 0, 0] = 1.0 + 0.3 * np.cos(points[:, 1]) ** 2 - 0.3
            return out
        return b


def block(poles, observer, alpha=0.8, delay=TS) -> ChannelSpec:
    return ChannelSpec(ReferenceModelSpec(None, tuple(complex(p) for p in poles), None),
                       TdoSpec(None, tuple(complex(p) for p in observer), alpha, delay))


def plant(channels=None, b_hat=tuple(map(tuple, 5 * B0)), tdc_delay=TS, lines=None, simulation=True) -> PlantSpec:
    """Two damped masses, p1 with a pendulum term, inputs coupled through g; y = (p1, p2). Built by hand (not
    read), so that the design is tested on its own; `lines` as a reader would record them."""
    channels = channels or (block([-10, -10], [-200, -200]),) * 2
    spec = MimoDesignSpec(sample_time=TS, channels=tuple(channels), b_hat=b_hat, tdc_delay=tdc_delay,
                          input_limits=None, precision="double", check_region=None, numdiff_cutoff=100.0, pid=None)
    sim = SimulationSpec(duration=1.0, initial_state={}, reference_kind="step", reference_value=(0.5, -0.3),
                         noise_kind="uniform", noise_amplitude=0.0, noise_seed=0, integrator="rk4", substeps=4,
                         reference_time=(0.0, 0.0), reference_slope=(0.0, 0.0), reference_amplitude=(0.0, 0.0),
                         reference_frequency=(0.0, 0.0), reference_period=(0.0, 0.0))
    return PlantSpec(
        file="hand.yaml", name="hand", description="", states=(p1, p2, v1, v2), inputs=sp.symbols("u1 u2"),
        outputs=("y1", "y2"), parameters={C: 0.5, K: 0.3}, f=(v1, v2, -C * v1 - sp.sin(p1), -C * v2), g=(),
        h=(p1, p2), operating_point={p1: 0.0, p2: 0.0, v1: 0.0, v2: 0.0}, internal_coordinates=None, design=spec,
        simulation=sim if simulation else None, lines=lines or {"design": 10},
        g_columns=((0, 0, 1 + K * sp.cos(p2) ** 2 - K, K), (0, 0, K, 2)))


def test_a_good_design_passes_with_its_numbers():
    result = make_mimo_design(plant(), Analysis())
    checks = result.checks
    assert checks.passed, checks.failures
    assert result.channels[0].reference_coefficients == pytest.approx((-100.0, -20.0))
    assert result.channels[0].tdo_gains == pytest.approx((-400.0, -40000.0))
    np.testing.assert_allclose(np.array(result.b_hat_inverse) @ np.array(result.b_hat), np.eye(2), atol=1e-15)
    assert checks.method.startswith("decoupled") and 0 < checks.spectral_radius_max < 1
    assert checks.decoupling_norm_max == pytest.approx(0.8, abs=0.02)          # b(x) B_hat^-1 near I / 5
    (low, high), = checks.shared_stable_intervals           # the eigenvalues (real here) lie inside it: stable
    assert checks.ratio_imaginary_max == 0 and low < checks.ratio_moduli[0] < 0.2 <= checks.ratio_moduli[1] < high
    assert [loop.label for loop in checks.plant_loops] == ["operating point", "steady state of the command"]
    steady = checks.plant_loops[1]
    assert (steady.state["p1"], steady.state["p2"]) == pytest.approx((0.5, -0.3))
    assert all(loop.verdict == "stable" for loop in checks.plant_loops)
    summary = mimo_checks_json(result)
    assert summary["passed"] and summary["plant_loops"][1]["input"] == list(steady.input)
    assert summary["spectral_radius_max"] == checks.spectral_radius_max


def test_the_plant_loop_of_a_linear_plant_is_the_nominal_loop():
    """g constant and f = (v1, v2, 0, 0): the plant is y^(2) = B0 u exactly, so the loop around its linearization
    is the loop of the nominal check at b = B0."""
    linear = plant()
    linear = replace(linear, f=(v1, v2, 0, 0), g_columns=((0, 0, 1, 0.3), (0, 0, 0.3, 2)))
    analysis = Analysis()
    analysis.b_function = lambda: (lambda points: np.broadcast_to(B0, (len(points), 2, 2)))
    result = make_mimo_design(linear, analysis)
    nominal = full_loop_radii(result, B0[np.newaxis])[0]
    assert result.checks.plant_loops[0].spectral_radius == pytest.approx(nominal, rel=1e-9)
    assert result.checks.spectral_radius_max == pytest.approx(nominal, rel=1e-9)


def test_a_failing_design_is_refused_at_design_and_kept_with_force():
    fast = plant(b_hat=tuple(map(tuple, B0)))                 # b / b_hat near 1: unstable for this observer
    with pytest.raises(PlantError) as error:
        make_mimo_design(fast, Analysis())
    assert error.value.key == "design" and "unstable" in error.value.message
    forced = make_mimo_design(fast, Analysis(), force=True)
    assert forced.checks.spectral_radius_max > 1 and not forced.checks.passed
    assert forced.checks.decoupling_norm_max < 1         # the textbook condition holds: it is not enough
    assert "p1 = " in forced.checks.failures[0]               # names the worst point


LISTED = {"design": 10, "design.reference_model": 12, "design.reference_model[0]": 12,
          "design.reference_model[1]": 13, "design.tdo": 14, "design.tdo[0]": 14, "design.tdo[1]": 15,
          "design.tdc.b_hat": 17, "design.tdc.delay": 18}


@pytest.mark.parametrize("channels, changes, key, words", [
    ((block([-10, -10], [-200, -200]), block([-10], [-200, -200])), {}, "design.reference_model[1].poles",
     "output y2 has relative degree r_2 = 2"),
    ((block([-10, -10], [-200, -200], alpha=1.5), block([-10, -10], [-200, -200])), {}, "design.tdo[0].alpha",
     "0 < alpha <= 1"),
    ((block([-10, -10], [-200, -200]), block([-10, -10], [-200, -200], delay=1.5 * TS)), {}, "design.tdo[1].delay",
     "whole multiple"),
    ((block([-10, -10], [-200, -200]), block([-10, -10], [-200, 200])), {}, "design.tdo[1]", "not stable"),
    (None, {"tdc_delay": 0.5 * TS}, "design.tdc.delay", "shorter than one sample"),
    (None, {"b_hat": ((1.0, 2.0), (2.0, 4.0))}, "design.tdc.b_hat", "invertible"),
])
def test_bad_designs_name_the_key_of_the_output(channels, changes, key, words):
    with pytest.raises(PlantError) as error:
        make_mimo_design(plant(channels, lines=LISTED, **changes), Analysis())
    assert error.value.key == key and words in error.value.message
    assert error.value.line == LISTED.get(key, LISTED.get(key.rsplit(".", 1)[0]))


def test_one_block_for_outputs_of_different_relative_degree_says_so():
    with pytest.raises(PlantError) as error:
        make_mimo_design(plant(), Analysis(relative_degree=(2, 1)))
    assert error.value.key == "design.reference_model.poles"
    assert "give a list of one block per output" in error.value.message


def test_no_controller_without_a_vector_relative_degree_or_a_regular_decoupling_matrix():
    with pytest.raises(PlantError, match="no vector relative degree"):
        make_mimo_design(plant(), Analysis(relative_degree=None))
    undefined = "det b(x0) is undefined, not resolved in 60 digits, or outside the double range"
    with pytest.raises(PlantError) as error:        # the analysis's own reason, not a claim that det b(x0) = 0
        make_mimo_design(plant(), Analysis(well_defined=False, reason=undefined))
    assert error.value.key == "h"
    assert error.value.message == f"{undefined}, so no controller can be designed"


def test_without_a_command_the_region_is_the_widened_operating_point():
    result = make_mimo_design(plant(simulation=False), Analysis(), force=True)
    assert "no ideal run" in result.checks.region_source
    assert [loop.label for loop in result.checks.plant_loops] == ["operating point"]


def test_the_default_region_is_a_tube_around_the_ideal_run_of_both_outputs():
    """The ideal run takes y1 to 0.5 and y2 to -0.3 (the step's values), so the tube's box reaches both."""
    checks = make_mimo_design(plant(), Analysis()).checks
    assert "ideal run" in checks.region_source
    assert checks.region["p1"][0] < 0 and checks.region["p1"][1] > 0.5
    assert checks.region["p2"][0] < -0.3 and checks.region["p2"][1] > 0


def given_region(box) -> PlantSpec:
    hand = plant(lines={"design": 10, "design.check_region.p2": 21})
    return replace(hand, design=replace(hand.design, check_region=box))


def test_a_decoupling_matrix_singular_in_the_region_fails_at_its_state():
    analysis = Analysis()
    analysis.b_function = lambda: (lambda points: np.stack([np.stack([np.cos(points[:, 1]), 0 * points[:, 1] + 0.3], 1),
                                                            np.tile([0.3, 2.0], (len(points), 1))], 1))
    checks = make_mimo_design(given_region({"p2": (0.0, 3.0)}), analysis, force=True).checks
    sign = [f for f in checks.failures if "det b(x) vanishes or changes sign" in f]
    assert len(sign) == 1 and "design.check_region.p2 = [0, 3] (line 21)" in sign[0]
    assert "an eigenvalue of b(x) B_hat^-1 passes through 0" in sign[0]


def test_a_decoupling_matrix_not_finite_in_the_region_fails_and_the_json_has_no_nan():
    analysis = Analysis()
    inner = analysis.b_function()
    analysis.b_function = lambda: (lambda points: inner(points) / (points[:, 1:2, np.newaxis] > 0.5))
    result = make_mimo_design(given_region({"p2": (0.0, 1.0)}), analysis, force=True)
    assert any(f.startswith("det b(x) is not finite at") for f in result.checks.failures)
    summary = mimo_checks_json(result)
    assert summary["region"]["p2"] == [0.0, 1.0] and not summary["passed"]
    assert "decoupling_norm_max" in json.dumps(summary, allow_nan=False)      # raises on a NaN or an infinity


@pytest.mark.parametrize("read", ["text", "mapping"])
def test_the_key_of_an_output_in_a_real_plant_file(read):
    """The arm's file with a list of reference models whose second is one pole short, read from text (lines) or
    from a mapping (no lines): the error is at design.reference_model[1].poles either way."""
    data = yaml.safe_load((PLANTS / "two_link_arm.yaml").read_text())
    data["design"]["reference_model"] = [{"poles": [-10, -10]}, {"poles": [-10]}]
    arm = parse_plant(yaml.safe_dump(data), "arm.yaml") if read == "text" else plant_from_dict(data, "arm.yaml")
    with pytest.raises(PlantError) as error:
        make_mimo_design(arm, analyze_mimo(arm))
    assert error.value.key == "design.reference_model[1].poles"
    assert "output angle2 has relative degree r_2 = 2, so give 2 poles" in error.value.message
    assert (error.value.line is not None) == (read == "text")


@pytest.mark.parametrize("name", ["two_link_arm", "quadruple_tank"])
def test_the_mimo_plants_designs_pass_on_the_nominal_loop_and_around_the_plant(name):
    arm = parse_plant((PLANTS / f"{name}.yaml").read_text(), f"{name}.yaml")
    checks = make_mimo_design(arm, analyze_mimo(arm)).checks
    assert checks.passed and checks.spectral_radius_max < 1
    assert [loop.verdict for loop in checks.plant_loops] == ["stable", "stable"]


def test_the_unicycle_gets_no_design():
    unicycle = parse_plant((PLANTS / "unicycle.yaml").read_text(), "unicycle.yaml")
    with pytest.raises(PlantError, match="singular at the operating point and at every other x") as error:
        make_mimo_design(unicycle, analyze_mimo(unicycle))
    assert error.value.key == "h" and error.value.message.endswith(", so no controller can be designed")


def test_the_arm_passes_where_the_textbook_condition_fails():
    """docs/mimo.md: || I - b(x) B_hat^-1 || < 1 is not needed either; the arm's eigenvalues of b(x) B_hat^-1 are
    real and inside the shared law's stable interval."""
    arm = parse_plant((PLANTS / "two_link_arm.yaml").read_text(), "two_link_arm.yaml")
    checks = make_mimo_design(arm, analyze_mimo(arm)).checks
    (low, high), = checks.shared_stable_intervals
    assert checks.passed and checks.decoupling_norm_max > 1
    assert checks.ratio_imaginary_max == 0 and low < checks.ratio_moduli[0] <= checks.ratio_moduli[1] < high


def test_the_margin_of_a_shared_law_is_where_scaling_b_makes_the_loop_unstable():
    good = make_mimo_design(plant(), Analysis()).checks
    margin = good.b_margin
    assert margin is not None and 1 < margin.up < 4 and not margin.up_to_scan_limit
    for factor, stable in ((0.98 * margin.up, True), (1.02 * margin.up, False),
                           (1.02 / margin.down, True), (0.98 / margin.down, False)):
        scaled = Analysis()
        scaled.b_function = lambda factor=factor: (lambda points: factor * Analysis().b_function()(points))
        checks = make_mimo_design(plant(), scaled, force=True).checks
        assert (checks.spectral_radius_max < 1) == stable, factor
    assert mimo_checks_json(make_mimo_design(plant(), Analysis()))["b_margin"]["up"] == margin.up


def test_outputs_with_their_own_laws_are_decided_on_the_full_loop_matrix():
    listed = (block([-10, -10], [-200, -200]), block([-8, -8], [-150, -150], alpha=0.6, delay=2 * TS))
    result = make_mimo_design(plant(listed, lines=LISTED), Analysis())
    checks = result.checks
    assert checks.method == "full loop matrix" and checks.shared_stable_intervals == () and checks.b_margin is None
    assert result.channels[1].tdo_delay_samples == 2 and result.channels[1].reference_coefficients == (-64.0, -16.0)
    assert checks.passed and checks.spectral_radius_max == pytest.approx(
        full_loop_radii(result, Analysis().b_function()(np.array([list(checks.worst_state.values())])))[0], rel=1e-12)
