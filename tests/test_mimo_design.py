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
from toolchain.design import PlantPoint, RATIO_SCAN, SampledPlant, closed_loop_matrix, stable_ratio_intervals
from toolchain.errors import PlantError
from toolchain.mimo.design import (Channel, MimoDesign, MimoDesignChecks, _plant_loop_check, _shared_margin,
                                   channel_design, decoupled_radii, format_mimo_checks, full_loop_radii,
                                   integrator_chains, make_mimo_design, mimo_checks_json, mimo_loop, scaled_margin)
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
    assert checks.method == "full loop matrix" and checks.shared_stable_intervals == ()
    assert checks.b_margin is not None and checks.b_margin_method == "scan of s b(x)"    # the margin in every case
    assert result.channels[1].tdo_delay_samples == 2 and result.channels[1].reference_coefficients == (-64.0, -16.0)
    assert checks.passed and checks.spectral_radius_max == pytest.approx(
        full_loop_radii(result, Analysis().b_function()(np.array([list(checks.worst_state.values())])))[0], rel=1e-12)


# ---------------------------------------------------------------- margins and noise gains against a hand-built loop

def expm(matrix: np.ndarray) -> np.ndarray:
    """exp(matrix) by its Taylor series (for the small matrix * Ts used here)."""
    out = term = np.eye(len(matrix))
    for k in range(1, 25):
        term = term @ matrix / k
        out = out + term
    return out


def hand_loop(design: MimoDesign, ad: np.ndarray, bd: np.ndarray, c: np.ndarray):
    """The law of docs/mimo.md around x_{k+1} = ad x_k + bd u_k, y_k = c x_k + n_k, written as one step of its
    signals (not through mimo_loop); the law is linear, so the step of each unit state (or unit noise) is a column
    of the loop matrix (or of the noise input). Returns (matrix, noise columns, input rows)."""
    m, d, n = design.num_outputs, design.tdc_delay_samples, len(ad)
    degrees = design.relative_degree
    history = max(d, *(c.tdo_delay_samples for c in design.channels))
    b_hat, inverse = np.array(design.b_hat), np.linalg.inv(np.array(design.b_hat))
    size = n + sum(degrees) + 2 * m * history

    def step(state: np.ndarray, noise: np.ndarray):
        x, rest = state[:n], state[n:]
        zhat = []
        for r in degrees:
            zhat, rest = zhat + [rest[:r]], rest[r:]
        u_past = rest[:m * history].reshape(history, m)           # row j: u_{k-1-j}
        w_past = rest[m * history:].reshape(history, m)
        y = c @ x + noise
        e = np.array([zhat[i][0] - y[i] for i in range(m)])
        v = np.array([sum(a * z for a, z in zip(ch.reference_coefficients, zhat[i]))
                      for i, ch in enumerate(design.channels)])
        u = u_past[d - 1] + inverse @ (-w_past[d - 1] + v)
        w = np.array([ch.alpha * (w_past[ch.tdo_delay_samples - 1][i] - (b_hat @ u_past[ch.tdo_delay_samples - 1])[i]
                                  + (b_hat @ u)[i]) + ch.tdo_gains[-1] * e[i] for i, ch in enumerate(design.channels)])
        new_zhat = []
        for i, ch in enumerate(design.channels):
            z = zhat[i].copy()
            for j in range(ch.relative_degree - 1):
                z[j] = zhat[i][j] + TS * (zhat[i][j + 1] + ch.tdo_gains[j] * e[i])
            z[-1] = zhat[i][-1] + TS * w[i]
            new_zhat.append(z)
        new = np.concatenate((ad @ x + bd @ u, *new_zhat, u, u_past[:-1].ravel(), w, w_past[:-1].ravel()))
        return new, u

    unit, quiet = np.eye(size), np.zeros(m)
    steps = [step(unit[k], quiet) for k in range(size)]
    matrix = np.column_stack([new for new, _ in steps])
    rows = np.column_stack([u for _, u in steps])
    noise = np.column_stack([step(np.zeros(size), np.eye(m)[i])[0] for i in range(m)])
    return matrix, noise, rows


A_PLANT = np.array([[0.0, 1.0, 0.0], [0.0, -2.0, 0.0], [0.0, 0.0, -1.0]])    # y1 = p (r = 2), y2 = h (r = 1)
B_PLANT = 0.1 * np.array([[0.0, 0.0], [4.5, 0.7], [0.7, 3.4]])
C_PLANT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def sampled_plant() -> tuple[np.ndarray, np.ndarray]:
    """A_PLANT, B_PLANT under a zero-order hold at TS (exp([[A, B], [0, 0]] Ts))."""
    block = np.zeros((5, 5))
    block[:3, :3], block[:3, 3:] = A_PLANT, B_PLANT
    held = expm(block * TS)
    return held[:3, :3], held[:3, 3:]


def brute_force_intervals(radius, points: int = 3000) -> list[tuple[float, float]]:
    """The intervals of s in RATIO_SCAN where radius(s) < 1: a log-spaced scan, each edge bisected to 1e-11."""
    grid = np.geomspace(*RATIO_SCAN, points)
    stable = [radius(s) < 1 for s in grid]
    def edge(good, bad):
        for _ in range(60):
            middle = (good + bad) / 2
            good, bad = (middle, bad) if radius(middle) < 1 else (good, middle)
            if abs(good - bad) < 1e-11 * good:
                break
        return good
    intervals, start = [], None
    for i, flag in enumerate(stable):
        if flag and start is None:
            start = grid[0] if i == 0 else edge(grid[i], grid[i - 1])
        if flag and (i == len(grid) - 1 or not stable[i + 1]):
            intervals.append((start, grid[-1] if i == len(grid) - 1 else edge(grid[i], grid[i + 1])))
            start = None
    return intervals


def test_the_factor_edges_on_the_plants_B_are_those_of_a_brute_force_scan_of_a_hand_built_loop():
    ad, bd = sampled_plant()
    check = _plant_loop_check(MIXED, PlantPoint("point", {}, (0.0, 0.0), SampledPlant(ad, bd, C_PLANT)))
    radius = lambda s: max(abs(np.linalg.eigvals(hand_loop(MIXED, ad, s * bd, C_PLANT)[0])))
    expected = brute_force_intervals(radius)
    assert len(expected) == 1 and RATIO_SCAN[0] < expected[0][0] < 1 < expected[0][1] < RATIO_SCAN[1]
    np.testing.assert_allclose(check.stable_gain_intervals, expected, rtol=1e-8)
    (low, high), = expected
    assert check.margin.down == pytest.approx(1 / low, rel=1e-8) and check.margin.up == pytest.approx(high, rel=1e-8)
    assert not (check.margin.down_to_scan_limit or check.margin.up_to_scan_limit)
    assert check.spectral_radius == pytest.approx(radius(1.0), rel=1e-10)


def test_the_noise_gains_are_the_std_of_each_input_in_a_long_run_of_the_hand_built_loop():
    """White noise of unit std on both outputs (independent), 100,000 samples of the hand-built loop: the std of
    each input within 3 % of the check's noise_to_input (the run's own sampling error is about 1 %)."""
    ad, bd = sampled_plant()
    check = _plant_loop_check(MIXED, PlantPoint("point", {}, (0.0, 0.0), SampledPlant(ad, bd, C_PLANT)))
    matrix, noise, rows = hand_loop(MIXED, ad, bd, C_PLANT)
    draws = np.random.default_rng(5).normal(size=(101_000, 2))
    state, inputs = np.zeros(len(matrix)), np.empty((len(draws), 2))
    for k, n in enumerate(draws):
        inputs[k] = rows @ state
        state = matrix @ state + noise @ n
    measured = inputs[1000:].std(axis=0)                  # settled (radius 0.992: 1,000 samples is e^-8)
    np.testing.assert_allclose(check.noise_to_inputs, measured, rtol=0.03)
    assert check.noise_to_input == max(check.noise_to_inputs)
    assert measured[0] > 2 * measured[1]                  # two different numbers, each checked


def test_the_margin_of_s_b_x_is_where_the_hand_built_loop_turns_unstable_at_a_point():
    """The outputs' laws differ (MIXED): the factor s on b(x) at a few points, against the hand-built loops."""
    b_values = 0.3 * np.array([COUPLING, COUPLING @ np.diag([1.4, 0.8]), 1.3 * COUPLING.T])
    margin = scaled_margin(MIXED, b_values)
    chains = integrator_chains(MIXED)
    worst = lambda s: max(max(abs(np.linalg.eigvals(hand_loop(MIXED, chains.ad, chains.bd @ (s * b), chains.c)[0])))
                          for b in b_values)
    (low, high), = [interval for interval in brute_force_intervals(worst, 600) if interval[0] < 1 < interval[1]]
    assert RATIO_SCAN[0] < low and high < RATIO_SCAN[1]
    assert margin.down == pytest.approx(1 / low, rel=1e-7) and margin.up == pytest.approx(high, rel=1e-7)


def test_the_scan_of_s_b_x_agrees_with_the_exact_margin_of_a_shared_law():
    """Where every output shares one law the exact margin (the shared interval over the eigenvalues of
    b(x) B_hat^-1) applies; the general scan of s b(x) gives the same factors."""
    b_hat = np.array(SHARED.b_hat)
    basis = np.array([[1.0, 0.4], [-0.3, 1.0]])
    b_values = np.array([basis @ np.diag(q) @ np.linalg.inv(basis) @ b_hat for q in ((0.1, 0.15), (0.2, 0.12))])
    ratios = np.linalg.eigvals(b_values @ np.linalg.inv(b_hat))
    exact = _shared_margin(stable_ratio_intervals(channel_design(SHARED, 0)), ratios)
    scanned = scaled_margin(SHARED, b_values)
    assert not (exact.down_to_scan_limit or exact.up_to_scan_limit)
    assert scanned.down == pytest.approx(exact.down, rel=1e-7) and scanned.up == pytest.approx(exact.up, rel=1e-7)
    assert (scanned.down_to_scan_limit, scanned.up_to_scan_limit) == (False, False)


@pytest.mark.parametrize("name", ["two_link_arm", "quadruple_tank"])
def test_the_mimo_plants_report_margins_and_noise_gains_per_input(name):
    arm = parse_plant((PLANTS / f"{name}.yaml").read_text(), f"{name}.yaml")
    result = make_mimo_design(arm, analyze_mimo(arm))
    checks, summary = result.checks, mimo_checks_json(result)
    loops = summary["plant_loops"]
    assert all(loop["margin"] is not None and len(loop["noise_to_input"]) == 2 for loop in loops)
    assert all(lo < 1 < hi for loop in loops for lo, hi in loop["stable_gain_intervals"][:1])
    assert summary["margin"] == min(checks.b_margin.smallest, *(loop.margin.smallest for loop in checks.plant_loops))
    assert summary["noise_to_input"] == [max(loop["noise_to_input"][j] for loop in loops) for j in range(2)]
    assert all(v > 0 for v in summary["noise_to_input_at_b_hat"])
    assert "noise: std of each input" in format_mimo_checks(result) and "; B may fall by a factor" in \
        format_mimo_checks(result)


def test_the_input_noise_std_is_the_noise_gain_times_the_std_of_simulation_noise():
    """Uniform noise of amplitude A on every output has std A / sqrt(3); each input's std is its gain times it."""
    noisy = plant()
    noisy = replace(noisy, simulation=replace(noisy.simulation, noise_kind="uniform", noise_amplitude=0.002))
    checks = make_mimo_design(noisy, Analysis()).checks
    assert len(checks.noise_to_input) == 2 and all(math.isfinite(v) and v > 0 for v in checks.noise_to_input)
    np.testing.assert_allclose(checks.input_noise_std, np.array(checks.noise_to_input) * 0.002 / math.sqrt(3),
                               rtol=1e-12)
    quiet = make_mimo_design(plant(), Analysis()).checks            # no noise, no quantization: none predicted
    assert len(quiet.input_noise_std) == 2 and all(math.isnan(v) for v in quiet.input_noise_std)
