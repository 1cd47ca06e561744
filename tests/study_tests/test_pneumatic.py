"""The pneumatic servo of Sec. 5 (plants/pneumatic_servo.yaml) and studies/pneumatic_experiment.py.

Expected values come from the model equations of ../shared/reference/pneumatic.md written out
here by hand (Richer and Hurmuzlu's flows) or from an independent run of the real controller law;
none is copied from the code under test. (The step metrics are tested in tests/test_metrics.py.)
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from studies.pneumatic_experiment import (MASSES, MAX_INPUT_NOISE, MIN_MARGIN, PLANT, checks_at_masses, is_file_design,
                                          numdiff_loop_matrix, search_tdo_designs, true_input_gains,
                                          tune_comparison_pid)
from toolchain.pipeline import design_for, load_and_analyze
from toolchain.simulation import simulate
from toolchain.verification import verify

# ../shared/reference/pneumatic.md
K, R, T = 1.4, 287.0, 293.0
A, S, V0 = 1.2566e-3, 0.6, 1e-5
PS, PATM = 6.013e5, 1.013e5
CF_AV = 1.17e-5
A_IN, A_OUT = 1.4, 1.0
C1 = math.sqrt(K / R * (2 / (K + 1)) ** ((K + 1) / (K - 1)))
C2 = math.sqrt(2 * K / (R * (K - 1)))
PCR = (2 / (K + 1)) ** (K / (K - 1))
ENCODER = 4.313e-5
STEP = 0.3                      # the paper's 300 mm step


def flow_function(upstream: float, downstream: float) -> float:
    """mdot / (Cf Av) through an orifice: choked below the critical pressure ratio, else subsonic."""
    ratio = downstream / upstream
    if ratio <= PCR:
        return C1 * upstream / math.sqrt(T)
    return C2 * upstream / math.sqrt(T) * ratio ** (1 / K) * math.sqrt(1 - ratio ** ((K - 1) / K))


def input_gain(y: float, pa: float, pb: float, mass: float, sign: int, choked_only: bool = False) -> float:
    """d y'''/d u = (A/M) R T Cf Av (a_in psi_fill / V_fill + a_out psi_vent / V_vent) for the paths u opens."""
    va, vb = V0 + A * y, V0 + A * (S - y)
    flow = (lambda pu, pd: C1 * pu / math.sqrt(T)) if choked_only else flow_function
    if sign > 0:            # supply -> a, b -> atmosphere
        paths = A_IN * flow(PS, pa) / va + A_OUT * flow(pb, PATM) / vb
    else:                   # supply -> b, a -> atmosphere
        paths = A_IN * flow(PS, pb) / vb + A_OUT * flow(pa, PATM) / va
    return A / mass * R * T * CF_AV * paths


@pytest.fixture(scope="module")
def pneumatic():
    plant, analysis = load_and_analyze(PLANT)
    return plant, analysis, design_for(plant, analysis)


def with_duration(plant, duration):
    return dataclasses.replace(plant, simulation=dataclasses.replace(plant.simulation, duration=duration))


# ---------------------------------------------------------------- the plant

def test_relative_degree_three_and_b_positive_over_the_stroke(pneumatic):
    plant, analysis, _ = pneumatic
    assert analysis.relative_degree == 3 and analysis.well_defined
    grid = np.stack([g.ravel() for g in np.meshgrid(np.linspace(0, S, 13), [-1.0, 0.0, 1.0],
                                                    np.linspace(PATM, PS, 6), np.linspace(PATM, PS, 6),
                                                    indexing="ij")], axis=1)
    b = analysis.b_function()(grid)
    assert np.all(np.isfinite(b)) and np.all(b > 0)
    # the design model is the u > 0 paths, choked: the hand-written formula of pneumatic.md
    expected = [input_gain(y, pa, pb, 0.5, +1, choked_only=True) for y, _, pa, pb in grid]
    np.testing.assert_allclose(b, expected, rtol=2e-3)   # the file rounds C1 to 0.0404


@pytest.mark.parametrize("point, sign", [
    ((0.2, 0.0, 2.5e5, 3.0e5), +1),     # both paths choked
    ((0.2, 0.0, 2.5e5, 3.0e5), -1),
    ((0.4, 0.0, 5.0e5, 3.0e5), +1),     # supply to a subsonic (pa / Ps = 0.83)
    ((0.4, 0.0, 3.0e5, 1.5e5), -1),     # venting a choked, supply to b choked
    ((0.1, 0.0, 4.0e5, 1.8e5), +1),     # venting b subsonic (Patm / pb = 0.56)
])
def test_true_plant_input_gain_matches_the_flow_equations(pneumatic, point, sign):
    plant, _, _ = pneumatic
    for mass in MASSES:
        plus, minus = true_input_gains(plant, mass)(np.array(point))
        simulated = float(plus if sign > 0 else minus)
        y, _, pa, pb = point
        # the file's constants are rounded to 4 digits (C1, C2, Pcr)
        assert simulated == pytest.approx(input_gain(y, pa, pb, mass, sign), rel=2e-3)


# ---------------------------------------------------------------- the design

def test_design_passes_its_checks_at_both_masses_with_the_stated_margins(pneumatic):
    """The checks of generate at both masses (the loops around the plant included), and the experiment's
    criteria: the margin of the nominal loop over the b range of both masses, worked out here from the
    checks' ranges and stable interval, and the checks' predicted std of u."""
    plant, analysis, design = pneumatic          # design_for without force: the checks passed
    checks = checks_at_masses(plant, analysis, design)
    assert all(c.passed for c in checks.values())
    assert all(len(c.plant_loops) == 2 for c in checks.values())       # the operating point and the steady state
    # b is proportional to 1/M: the check region's range halves at 1 kg
    assert checks[1.0].b_ratio_max == pytest.approx(checks[0.5].b_ratio_max / 2, rel=1e-12)
    lo, hi = design.checks.stable_ratio_interval
    q_low = min(c.b_ratio_min for c in checks.values())
    q_high = max(c.b_ratio_max for c in checks.values())
    assert min(q_low / lo, hi / q_high) >= MIN_MARGIN
    assert all(c.margin >= MIN_MARGIN for c in checks.values())
    assert max(c.input_noise_std for c in checks.values()) <= MAX_INPUT_NOISE


def test_generated_code_verifies_against_the_reference(pneumatic):
    plant, analysis, _ = pneumatic
    verification = verify(with_duration(plant, 1.0), analysis)
    assert verification.passed, verification.errors


# ---------------------------------------------------------------- the closed loop

def test_tdo_loop_stays_near_the_reference_model_at_both_masses(pneumatic):
    """Band: max |y - y_m| within 2 % of the step (the settling band, 6 mm), rms within 1 % (3 mm).
    Measured (2 s): max 4.9 mm (during the acceleration, t = 0.14 s), rms 1.56 mm at both masses;
    the designs the search rejects, the paper's alpha = 0.8 at d = ds = 1 and the PID are 20 to 140 mm off."""
    plant, _, design = pneumatic
    short = with_duration(plant, 2.0)
    for mass in MASSES:
        run = simulate(short, design, "tdo", parameter_overrides={"M": mass})
        assert not run.diverged
        assert run.tracking_max <= 0.02 * STEP, mass
        assert run.tracking_rms <= 0.01 * STEP, mass
        assert abs(run.final_output - STEP) <= 0.02 * STEP


def test_numdiff_loop_matrix_matches_simulate(plant_file):
    """The linear loop of numdiff_loop_matrix against simulate's 'numdiff' law on y''' = b u."""
    path = plant_file("""\
name: chain
states: [x1, x2, x3]
inputs: [u]
outputs: [y]
parameters: {b: 30000}
f: [x2, x3, 0]
g: [0, 0, b]
h: [x1]
design:
  sample_time: 0.0005
  reference_model: {coefficients: [-10000, -3500, -120], gain: 10000}
  tdc: {b_hat: 81500, delay: 0.001}
  tdo: {poles: [-800, -800, -800], alpha: 0.2, delay: 0.004}
  numdiff: {cutoff: 80}
simulation:
  duration: 0.3
  initial_state: {x1: 0.01}
  reference: {kind: step, value: 0}
  integrator: rk4
  substeps: 1
""")
    plant, analysis = load_and_analyze(path)
    design = design_for(plant, analysis, force=True)
    run = simulate(plant, design, "numdiff")
    matrix = numdiff_loop_matrix(design, 80.0, 30000.0)
    state = np.zeros(matrix.shape[0])
    state[[0, 3, 7]] = 0.01              # y, the first filter's output and input at rest at y(0)
    predicted = []
    for _ in range(run.samples):
        predicted.append(state[0])
        state = matrix @ state
    np.testing.assert_allclose(run.y, predicted, rtol=1e-9, atol=1e-12)


# ---------------------------------------------------------------- the searches

@pytest.mark.slow
def test_the_plant_file_holds_what_the_searches_pick(pneumatic):
    """search_tdo_designs (toolchain.tune) and tune_comparison_pid (toolchain.tune_pid), about 60 s, choose the
    plant file's TDO design and PID."""
    plant, analysis, design = pneumatic
    assert is_file_design(design, search_tdo_designs(plant, analysis).pick)
    pid, _ = tune_comparison_pid(plant, analysis)
    assert pid[0].pid == plant.design.pid
