"""Closed-loop simulation: the paper's plant and design, divergence, PID, outputs."""
from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from toolchain.closed_loop import tail_swing
from toolchain.commands import initial_state
from toolchain.design import Design
from toolchain.errors import PlantError
from toolchain.reference import law_state_layout, reference_law
from toolchain.analysis import analyze
from toolchain.pipeline import design_for
from toolchain.simulation import (CONTRACT_KEYS, _NumericalDifferentiation, plot_result, result_json,
                                  saturated_fraction, simulate, steady_input, write_csv)
from toolchain.controllers import load_python_controller, write_fresh
from toolchain.spec import load_plant, parse_plant
from conftest import paper_design

PAPER_PLANT = "plants/third_order.yaml"




def shortened(plant, duration: float):
    return dataclasses.replace(plant, simulation=dataclasses.replace(plant.simulation, duration=duration))


@pytest.fixture(scope="module")
def paper_plant():
    return load_plant(PAPER_PLANT)


@pytest.fixture(scope="module")
def paper_tdo(paper_plant):
    return simulate(paper_plant, paper_design(), "tdo")


# ---------------------------------------------------------------- the paper's Fig. 1 (no noise)

def test_tdo_tracks_the_reference_model_without_noise(paper_tdo):
    """Fig. 1: y follows y_d. Over the 10 s step the error stays below 2 % of the step (measured:
    max 0.0112, rms 0.0032; the error is the TDE lag of L = 10 ms during the transient) and y
    settles at the unit DC gain of the reference model."""
    result = paper_tdo
    assert not result.diverged and result.samples == 10_000
    assert result.tracking_max < 0.02 and result.tracking_rms < 0.01
    assert abs(result.final_output - 1.0) < 1e-3
    assert np.all(np.abs(result.x[:, 1:]) < 2.0)          # x2, x3 stay bounded (Fig. 1)
    # the observer's estimates follow y and y' = x3 - x2^3 (Eq. 26). Measured: |zhat_1 - y| <= 0.0012,
    # |zhat_2 - y'| <= 0.118 = 10 % of the peak of y' during the rise (the alpha = 0.8 leak makes the
    # estimate lag), 0.005 after 5 s.
    y_dot = result.x[:, 2] - result.x[:, 1] ** 3
    assert np.max(np.abs(result.derivative_estimates[:, 0] - result.y)) < 0.002
    velocity_error = np.abs(result.derivative_estimates[:, 1] - y_dot)
    assert np.max(velocity_error) < 0.15 * np.max(np.abs(y_dot))
    assert np.max(velocity_error[5000:]) < 0.01


def test_numerical_differentiation_also_tracks_without_noise(paper_plant):
    """Fig. 1, the second loop (100 rad/s filter). Measured over 10 s: max 0.0154, rms 0.0053;
    a slow oscillation builds up after about 5 s (see the report), so the band is wider."""
    result = simulate(paper_plant, paper_design(), "numdiff")
    assert not result.diverged and result.samples == 10_000
    assert result.tracking_max < 0.03 and result.tracking_rms < 0.01
    assert abs(result.final_output - 1.0) < 0.02


def test_numerical_differentiation_estimates_a_slow_sine():
    """The cascade of backward differences and 100 rad/s low-passes estimates y, y', y'' of a
    1 rad/s sine to within its filter lag (about 1 % of the amplitude per filter)."""
    design = paper_design()
    estimator = _NumericalDifferentiation(design, cutoff=100.0)
    t = np.arange(6000) * design.sample_time
    estimates = []
    for tk in t:
        estimator.step(math.sin(tk), 0.0)
        estimates.append(estimator.estimates)
    estimates = np.array(estimates)[1000:]
    exact = np.stack([np.sin(t), np.cos(t), -np.sin(t)], axis=1)[1000:]
    np.testing.assert_array_less(np.max(np.abs(estimates - exact), axis=0), [0.02, 0.03, 0.05])


# ---------------------------------------------------------------- ERRATA.md's stability findings

@pytest.mark.parametrize("alpha, diverges", [(0.9, False), (0.95, True), (1.0, True)])
def test_alpha_leak_as_errata_reports(paper_plant, paper_tdo, alpha, diverges):
    """ERRATA.md: alpha = 0.9 still converges with a larger error, 0.95 and 1 diverge."""
    result = simulate(paper_plant, paper_design(alpha=alpha), "tdo")
    assert result.diverged is diverges
    if diverges:
        assert result.samples < 10_000
        assert set(result_json(result)) == set(CONTRACT_KEYS)
    else:
        assert result.tracking_max > paper_tdo.tracking_max


@pytest.mark.parametrize("amplitude, diverges", [(0.03, False), (0.1, True)])
def test_uniform_noise_as_errata_reports(paper_plant, amplitude, diverges):
    """ERRATA.md: stable for uniform noise up to about 0.03, diverges at 0.1."""
    result = simulate(paper_plant, paper_design(), "tdo", noise_amplitude=amplitude)
    assert result.diverged is diverges
    assert np.all(np.abs(result.y_measured - result.y) <= amplitude)


# ---------------------------------------------------------------- plumbing

def test_a_plugged_in_step_gives_the_same_loop(paper_plant):
    plant = shortened(paper_plant, 1.0)
    design = paper_design()
    law = reference_law(design)
    state = [np.zeros(law_state_layout(design).size)]

    def step(y: float, r: float) -> float:
        u, state[0] = law(state[0], y, r)
        return float(u)

    plugged = simulate(plant, design, "tdo", step=step)
    built_in = simulate(plant, design, "tdo")
    np.testing.assert_array_equal(plugged.u, built_in.u)
    assert plugged.derivative_estimates.shape == (1000, 0)
    assert built_in.derivative_estimates.shape == (1000, 3)


def test_progress_is_reported(paper_plant):
    fractions = []
    simulate(shortened(paper_plant, 0.5), paper_design(), "tdo", progress=fractions.append)
    assert len(fractions) >= 10 and fractions == sorted(fractions) and fractions[-1] == 1.0


def test_initial_state_is_given_over_the_operating_point():
    text = Path(PAPER_PLANT).read_text().replace("internal_coordinates:", "operating_point: {x1: 0.5, x3: 0.2}\n"
                                                 "internal_coordinates:")
    text = text.replace("  duration: 10", "  duration: 0.1\n  initial_state: {x2: 0.1}")
    plant = parse_plant(text, "shifted.yaml")
    np.testing.assert_array_equal(initial_state(plant), [0.5, 0.1, 0.2])
    result = simulate(plant, paper_design(), "tdo")
    np.testing.assert_array_equal(result.x[0], [0.5, 0.1, 0.2])
    assert result.y_m[0] == result.y[0] == result.start_output == 0.5
    # f(x0) = (0.199, -0.1, 0.05) is not along g = (0, -1, 1): no constant input holds x0
    assert result.start_input == 0.0 and "not an equilibrium" in result.start_note


@pytest.mark.parametrize("kind", ["uniform", "gaussian"])
def test_noise_follows_the_seeded_generator(paper_plant, kind):
    simulation = dataclasses.replace(paper_plant.simulation, duration=2.0, noise_kind=kind, noise_seed=7)
    result = simulate(dataclasses.replace(paper_plant, simulation=simulation), paper_design(), "tdo",
                      noise_amplitude=0.01)
    rng = np.random.default_rng(7)
    expected = rng.uniform(-0.01, 0.01, 2000) if kind == "uniform" else rng.normal(0.0, 0.01, 2000)
    np.testing.assert_allclose(result.y_measured - result.y, expected, rtol=0, atol=1e-15)


def test_simulate_needs_the_simulation_block(paper_plant):
    with pytest.raises(PlantError) as info:
        simulate(dataclasses.replace(paper_plant, simulation=None), paper_design())
    assert info.value.key == "simulation"


# ---------------------------------------------------------------- the bumpless start

TANK = "plants/tank_level.yaml"


def test_the_steady_input_of_the_tank_is_its_outflow():
    """At rest the pump delivers what the lower orifice lets out: 1000 a2 sqrt(2 g h2) L/s (Torricelli)."""
    plant = load_plant(TANK)
    assert steady_input(plant, np.array([0.5, 0.5])) == pytest.approx(1000 * 1.5e-4 * math.sqrt(2 * 9.81 * 0.5),
                                                                     rel=1e-12)
    assert steady_input(plant, np.array([0.7, 0.5])) is None      # the lower tank fills: no pump flow holds it


def test_a_plant_whose_output_is_not_zero_starts_bumplessly(tmp_path):
    """The tank's level is 0.5 m at its operating point, and h is the level itself. Started at rest there
    (y0 = 0.5, u0 = the outflow) the loop holds the level exactly until the step at 10 s, and the generated
    Python started by reset(y0, u0) runs the same loop; started as reset() leaves it (y = u = 0) the same
    law first turns the pump off and the level drops (measured: 11 mm, the pump off in 15 % of the samples)."""
    plant = load_plant(TANK)
    plant = dataclasses.replace(plant, simulation=dataclasses.replace(plant.simulation, duration=40.0,
                                                                      noise_amplitude=0.0))
    analysis = analyze(plant)
    design = design_for(plant, analysis)
    result = simulate(plant, design, "tdo")
    u0 = 1000 * 1.5e-4 * math.sqrt(2 * 9.81 * 0.5)
    assert result.start_output == 0.5 and result.start_input == pytest.approx(u0, rel=1e-12) and not result.start_note
    before = result.t < 10.0
    assert np.all(result.y[before] == 0.5) and np.all(result.u[before] == result.start_input)
    assert np.all(result.y_m[before] == 0.5) and np.all(result.r[before] == 0.5)
    assert result.settled and result.tracking_max < 1e-3 and result.saturated_fraction == 0.0

    write_fresh(plant, analysis, tmp_path)
    python = load_python_controller(tmp_path / "tank_level.py")
    started = simulate(plant, design, "tdo", step=python.step, start=python.reset)
    np.testing.assert_allclose(started.u, result.u, rtol=0, atol=1e-9)
    from_zero = simulate(plant, design, "tdo", step=load_python_controller(tmp_path / "tank_level.py").step)
    assert from_zero.saturated_fraction > 0.05 and from_zero.u[1] == 0.0            # the pump off
    assert np.max(np.abs(from_zero.y[before] - 0.5)) > 0.005
    assert from_zero.tracking_max > 10 * result.tracking_max


# ---------------------------------------------------------------- verdicts that do not flatter

def test_a_saturated_limit_cycle_is_neither_diverged_nor_settled(paper_plant):
    """b_hat = 1 puts b/b_hat >= 1 outside the stable interval; the input limits keep the loop bounded, in
    an oscillation between them (measured: u at a limit in 60 % of the samples, y - y_m swinging by 0.31
    over the last 0.5 s). Not diverged, and not settled either."""
    result = simulate(shortened(paper_plant, 5.0), paper_design(b_hat=1.0, input_limits=(-3.0, 3.0)), "tdo")
    summary = result_json(result)
    assert summary["diverged"] is False and summary["settled"] is False
    assert summary["saturated_fraction"] == np.mean(np.abs(result.u) == 3.0) > 0.5
    assert result.settle_tolerance == 0.01                                # 1 % of the unit step
    assert result.settle_swing == np.ptp((result.y - result.y_m)[-500:]) > 10 * result.settle_tolerance


def test_tail_swing_and_saturated_fraction_count_what_they_say():
    error = np.concatenate((np.linspace(5.0, 0.0, 90), 0.004 * (-1.0) ** np.arange(10)))
    assert tail_swing(error) == pytest.approx(0.008)                      # the last tenth only
    assert tail_swing(np.array([0.0, 1.0, math.nan])) == math.inf
    u = np.array([-1.0, -0.9999999, 0.0, 0.5, 1.0, float(np.float32(0.1)), 0.1])
    assert saturated_fraction(u, [(-1.0, 1.0)]) == 3 / 7                    # -1, the float-rounded -1, 1
    # an actuator limiting at 0.1: at or beyond it the applied input is 0.1 (0.5 and 1 too)
    assert saturated_fraction(u, [(-1.0, 1.0), (-2.0, 0.1)]) == 6 / 7
    assert saturated_fraction(u, []) == 0.0


# ---------------------------------------------------------------- PID, on a first-order lag

LAG = """
name: lag
states: [x]
inputs: [u]
outputs: [y]
f: [-x]
g: [1]
h: [x]
design:
  sample_time: 0.001
  reference_model: {coefficients: [-1]}
  tdc: {b_hat: 1, delay: 0.001}
  tdo: {gains: [-50], alpha: 0.5, delay: 0.001}
PID
simulation:
  duration: 10
  integrator: rk4
"""


def lag_design(**changes) -> Design:
    return paper_design(name="lag", relative_degree=1, reference_coefficients=(-1.0,), reference_gain=1.0,
                        b_hat=1.0, tdc_delay_samples=1, tdo_gains=(-50.0,), alpha=0.5, **changes)


@pytest.mark.parametrize("pid, limits, final", [
    ("{kp: 2}", None, 2.0 / 3.0),                        # P: y = kp / (1 + kp) r
    ("{kp: 2, kd: 0.5, cutoff: 100}", None, 2.0 / 3.0),  # D adds nothing at rest
    ("{kp: 2, ki: 3}", None, 1.0),                       # I removes the offset (s^2 + 3 s + 3)
    ("{kp: 2}", (-0.5, 0.5), 0.5 * (1 - math.exp(-9.999))),   # saturated all along: x' = -x + 0.5
])
def test_pid_settles_where_textbooks_say(pid, limits, final):
    plant = parse_plant(LAG.replace("PID", f"  pid: {pid}"), "lag.yaml")
    result = simulate(plant, lag_design(input_limits=limits), "pid")
    assert not result.diverged
    assert result.final_output == pytest.approx(final, abs=1e-6)
    if limits is not None:
        assert result.max_abs_input == 0.5


def test_pid_without_gains_is_a_located_error():
    plant = parse_plant(LAG.replace("PID", ""), "lag.yaml")
    with pytest.raises(PlantError) as info:
        simulate(plant, lag_design(), "pid")
    assert info.value.key == "design.pid" and info.value.file == "lag.yaml"


# ---------------------------------------------------------------- outputs

def test_result_json_has_exactly_the_contract_keys(paper_tdo):
    summary = result_json(paper_tdo)
    assert list(summary) == ["controller", "diverged", "tracking_rms", "tracking_max", "final_output",
                             "max_abs_input", "samples", "settled", "saturated_fraction"]
    assert summary["controller"] == "tdo" and summary["diverged"] is False and summary["samples"] == 10_000
    assert summary["settled"] is True and summary["saturated_fraction"] == 0.0      # no input limits
    assert all(isinstance(summary[k], float) for k in ("tracking_rms", "tracking_max", "final_output",
                                                        "max_abs_input"))
    broken = dataclasses.replace(paper_tdo, tracking_rms=math.nan, tracking_max=math.inf, diverged=True)
    summary = result_json(broken)
    assert summary["tracking_rms"] is None and summary["tracking_max"] is None
    json.dumps(summary, allow_nan=False)


def test_csv_and_plot_are_written(tmp_path, paper_plant):
    plant = shortened(paper_plant, 0.5)
    tdo = simulate(plant, paper_design(), "tdo")
    numdiff = simulate(plant, paper_design(), "numdiff")
    path = tmp_path / "run.csv"
    write_csv(tdo, path)
    with open(path) as handle:
        rows = list(csv.reader(handle))
    assert rows[0] == ["t", "r", "y", "y_measured", "y_m", "u", "x1", "x2", "x3", "y_est", "d1y_est", "d2y_est"]
    assert len(rows) == 1 + 500
    assert [float(v) for v in rows[-1][:6]] == [tdo.t[-1], 1.0, tdo.y[-1], tdo.y_measured[-1], tdo.y_m[-1], tdo.u[-1]]
    for target in (tdo, [tdo, numdiff]):
        png = tmp_path / "plot.png"
        plot_result(target, png)
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_duration_shorter_than_a_sample_is_a_located_error(paper_plant):
    with pytest.raises(PlantError) as info:
        simulate(shortened(paper_plant, 0.0004), paper_design())
    assert info.value.key == "simulation.duration"
