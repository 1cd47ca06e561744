"""The design check on the plant itself: the exact sampled loop of the generated law around the plant's
linearization (toolchain.loop, toolchain.design's check 3), its margins and noise gains.

The verdicts are checked against constructions that share nothing with toolchain.design's loop:
the plant's A, B, C written here from its physics, sampled with mpmath's matrix exponential, closed
through a plain-Python step of ERRATA.md's law (full u and w histories) probed column by column; and
the generated Python controller run in a loop with the sampled plant, its growth measured.
"""
from __future__ import annotations

import dataclasses
import json
import math

import mpmath
import numpy as np
import pytest
import yaml

from toolchain.analysis import analyze
from toolchain.design import (SampledPlant, gain_stability, loop_spectrum, make_design, sampled_loop,
                              scan_gain_intervals, stationary_gain)
from toolchain.loop import plant_linearization, steady_state
from toolchain.pipeline import design_for, generate, load_and_analyze
from toolchain.spec import parse_plant
from toolchain.controllers import load_python_controller
from toolchain.tolerances import noise_gains

from conftest import PLANTS

# A DC motor driving a load through a flexible shaft; the motor's encoder is the output (textbook-like
# numbers: a 50 mNm/A motor of 20 g cm^2 with 1 ohm and 1 mH, a load five times its inertia on a
# 10 Nm/rad shaft). Relative degree 3, b = Kt / (Jm L) = 2.5e6; the zero dynamics are the load swinging
# on the shaft (-5 +/- 316j). Linear: the checks must be exact.
MOTOR = """\
name: flexible_motor
states: [theta_m, omega_m, theta_l, omega_l, current]
inputs: [voltage]
outputs: [angle]
parameters: {Jm: 2.0e-5, Jl: 1.0e-4, k: 10.0, c: 1.0e-3, bm: 1.0e-5, Kt: 0.05, R: 1.0, L: 1.0e-3}
f:
  - omega_m
  - (Kt*current - k*(theta_m - theta_l) - c*(omega_m - omega_l) - bm*omega_m)/Jm
  - omega_l
  - (k*(theta_m - theta_l) + c*(omega_m - omega_l))/Jl
  - (-R*current - Kt*omega_m)/L
g: [0, 0, 0, 0, 1/L]
h: [theta_m]
simulation: {duration: 1.0, reference: {kind: step, value: 1.0}}
"""
JM, JL, K, C, BM, KT, R, L = 2.0e-5, 1.0e-4, 10.0, 1.0e-3, 1.0e-5, 0.05, 1.0, 1.0e-3
MOTOR_ABC = (np.array([[0, 1, 0, 0, 0],
                       [-K / JM, -(C + BM) / JM, K / JM, C / JM, KT / JM],
                       [0, 0, 0, 1, 0],
                       [K / JL, C / JL, -K / JL, -C / JL, 0],
                       [0, -KT / L, 0, 0, -R / L]]),
             np.array([0, 0, 0, 0, 1 / L]), np.array([1.0, 0, 0, 0, 0]))
MOTOR_DESIGN = {"sample_time": 1e-4, "reference_model": {"poles": [-100, -100, -100]},
                "tdc": {"b_hat": 3e7, "delay": 1e-4}, "tdo": {"poles": [-3000, -3000, -3000], "alpha": 0.8,
                                                               "delay": 1e-4}}

# A mass on viscous friction pushed by a force: y'' = -c/m y' + u/m (a double integrator with friction).
FRICTION = """\
name: sliding_mass
states: [position, velocity]
inputs: [force]
outputs: [y]
parameters: {m: 0.5, c: 2.0}
f: [velocity, -c*velocity/m]
g: [0, 1/m]
h: [position]
simulation: {duration: 1.0, reference: {kind: step, value: 1.0}}
"""
FRICTION_ABC = (np.array([[0.0, 1.0], [0.0, -4.0]]), np.array([0.0, 2.0]), np.array([1.0, 0.0]))
FRICTION_DESIGN = {"sample_time": 1e-3, "reference_model": {"poles": [-10, -10]},
                   "tdc": {"b_hat": 5, "delay": 5e-3}, "tdo": {"poles": [-200, -200], "alpha": 0.7, "delay": 2e-3}}

# (s + 3) / ((s + 1)(s + 2)(s + 5)) in controllable form: relative degree 2, a zero at -3.
ZERO = """\
name: third_order_zero
states: [x1, x2, x3]
inputs: [u]
outputs: [y]
f: [x2, x3, -10*x1 - 17*x2 - 8*x3]
g: [0, 0, 1]
h: [3*x1 + x2]
simulation: {duration: 1.0, reference: {kind: step, value: 1.0}}
"""
ZERO_ABC = (np.array([[0.0, 1, 0], [0, 0, 1], [-10, -17, -8]]), np.array([0.0, 0, 1]), np.array([3.0, 1, 0]))
ZERO_DESIGN = {"sample_time": 1e-3, "reference_model": {"poles": [-5, -5]},
               "tdc": {"b_hat": 3, "delay": 3e-3}, "tdo": {"poles": [-150, -150], "alpha": 0.8, "delay": 1e-3}}

# b_hat values on both sides of each stability edge of the loop around the plant (found by exploring;
# each list must hold both verdicts, which the test asserts).
LINEAR_PLANTS = [
    ("motor", MOTOR, MOTOR_ABC, MOTOR_DESIGN, [5.5e6, 6.0e6, 6.5e6, 7.0e6, 4.5e7, 5.3e7, 5.9e7, 7.0e7]),
    ("friction", FRICTION, FRICTION_ABC, FRICTION_DESIGN, [2.3, 2.45, 2.65, 2.9, 300, 345, 380, 450]),
    ("zero", ZERO, ZERO_ABC, ZERO_DESIGN, [1.8, 1.95, 2.1, 2.3, 1e3]),
]


def plant_with(text: str, block: dict, **tdc) -> object:
    block = {**block, "tdc": {**block["tdc"], **tdc}}
    return parse_plant(text + yaml.safe_dump({"design": block}), "test.yaml")


def zoh_by_mpmath(a: np.ndarray, b: np.ndarray, sample_time: float) -> tuple[np.ndarray, np.ndarray]:
    """exp([[A, B], [0, 0]] Ts) in 30 digits: (Ad, Bd)."""
    n = len(a)
    augmented = mpmath.zeros(n + 1, n + 1)
    for i in range(n):
        for j in range(n):
            augmented[i, j] = a[i, j] * sample_time
        augmented[i, n] = b[i] * sample_time
    with mpmath.workdps(30):
        phi = mpmath.expm(augmented)
    phi = np.array(phi.tolist(), dtype=float)
    return phi[:n, :n], phi[:n, n]


def errata_loop_matrix(design, ad: np.ndarray, bd: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The sampled loop of ERRATA.md's law (command 0, full u and w histories) around x+ = ad x + bd u,
    y = c x: a plain-Python step applied to every unit vector of [x, zhat, u_{k-1..k-D}, w_{k-1..k-D}]."""
    r, d, ds = design.relative_degree, design.tdc_delay_samples, design.tdo_delay_samples
    n, history = len(c), max(d, ds)
    ts, b_hat, alpha, a_m, k = (design.sample_time, design.b_hat, design.alpha, design.reference_coefficients,
                                design.tdo_gains)

    def step(state):
        x, zhat = state[:n], list(state[n:n + r])
        u_past, w_past = list(state[n + r:n + r + history]), list(state[n + r + history:])
        e = zhat[0] - float(c @ x)
        u = u_past[d - 1] + (-w_past[d - 1] + sum(ai * zi for ai, zi in zip(a_m, zhat))) / b_hat
        w = alpha * (w_past[ds - 1] - b_hat * u_past[ds - 1] + b_hat * u) + k[-1] * e
        zhat = [zhat[i] + ts * (zhat[i + 1] + k[i] * e) for i in range(r - 1)] + [zhat[-1] + ts * w]
        return np.concatenate((ad @ x + bd * u, zhat, [u] + u_past[:-1], [w] + w_past[:-1]))

    size = n + r + 2 * history
    return np.column_stack([step(unit) for unit in np.eye(size)])


def radius(matrix: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(matrix))))


@pytest.mark.parametrize("name, text, abc, block, b_hats", LINEAR_PLANTS, ids=[p[0] for p in LINEAR_PLANTS])
def test_generate_agrees_with_an_independent_loop_on_linear_plants(name, text, abc, block, b_hats):
    """For a linear plant the check is exact: each point's verdict is the independent loop's."""
    analysis = analyze(parse_plant(text, "test.yaml"))
    verdicts = []
    for b_hat in b_hats:
        design = generate(plant_with(text, block, b_hat=b_hat), analysis, force=True).design
        checks = design.checks
        assert [loop.label for loop in checks.plant_loops] == ["operating point", "steady state of the command"]
        ad, bd = zoh_by_mpmath(abc[0], abc[1], design.sample_time)
        expected = radius(errata_loop_matrix(design, ad, bd, abc[2]))
        for loop in checks.plant_loops:          # linear: the same loop at every point
            assert loop.spectral_radius == pytest.approx(expected, rel=1e-9, abs=1e-12)
            assert loop.verdict == ("stable" if expected < 1 else "unstable")
        verdicts.append(expected < 1)
        assert checks.passed <= (expected < 1)    # passed means the sampled loop is stable
    assert True in verdicts and False in verdicts, "the b_hat values must straddle a stability edge"


def measured_growth(plant, analysis, abc, tmp_path, steps: int) -> float:
    """The generated Python controller closing the loop around the sampled linear plant from a small
    initial error: the largest |u| over the last tenth of the run over that of the tenth before its middle."""
    generation = generate(plant, analysis, force=True)
    path = tmp_path / f"{plant.name}.py"
    path.write_text(generation.files[f"{plant.name}.py"])
    controller = load_python_controller(path)
    ad, bd = zoh_by_mpmath(abc[0], abc[1], generation.design.sample_time)
    x = np.zeros(len(abc[2]))
    x[0] = 1e-6
    inputs = np.empty(steps)
    for k in range(steps):
        inputs[k] = controller.step(float(abc[2] @ x), 0.0)
        x = ad @ x + bd * inputs[k]
    magnitude = np.abs(inputs)
    return float(magnitude[-steps // 10:].max() / magnitude[4 * steps // 10:steps // 2].max())


def test_a_b_hat_the_nominal_check_passed_is_unstable_on_the_motor(tmp_path):
    """b_hat = 1.2e8: b/b_hat = 0.021 lies inside the nominal loop's stable interval, so the check on
    y''' = b u alone passes, yet the generated controller on the motor grows (a mode near 29 rad/s)."""
    analysis = analyze(parse_plant(MOTOR, "test.yaml"))
    plant = plant_with(MOTOR, MOTOR_DESIGN, b_hat=1.2e8)
    nominal_only = make_design(plant, 3, analysis.b_function(), "minimum_phase")      # no linearize: no raise
    assert nominal_only.checks.passed and nominal_only.checks.b_margin is not None
    checks = design_for(plant, analysis, force=True).checks
    assert not checks.passed and checks.b_margin is not None
    assert all(loop.verdict == "unstable" and loop.spectral_radius > 1 for loop in checks.plant_loops)
    assert any("plant's linearization" in failure for failure in checks.failures)
    assert measured_growth(plant, analysis, MOTOR_ABC, tmp_path, 40_000) > 3
    stable = plant_with(MOTOR, MOTOR_DESIGN, b_hat=3e7)
    assert design_for(stable, analysis).checks.passed
    assert measured_growth(stable, analysis, MOTOR_ABC, tmp_path, 40_000) < 1e-2


@pytest.mark.parametrize("b_hat, grows", [(2.3, True), (2.9, False), (450, True), (300, False)])
def test_the_generated_controller_grows_exactly_where_the_check_says(tmp_path, b_hat, grows):
    analysis = analyze(parse_plant(FRICTION, "test.yaml"))
    plant = plant_with(FRICTION, FRICTION_DESIGN, b_hat=b_hat)
    checks = design_for(plant, analysis, force=True).checks
    assert (checks.plant_loops[0].verdict == "unstable") == grows
    growth = measured_growth(plant, analysis, FRICTION_ABC, tmp_path, 20_000)
    assert (growth > 1) == grows


def test_the_loop_depends_on_b_over_b_hat_only():
    """Scaling the plant's B by q is dividing b_hat by q: the stable factors on B map onto b_hat."""
    analysis = analyze(parse_plant(FRICTION, "test.yaml"))
    first = design_for(plant_with(FRICTION, FRICTION_DESIGN, b_hat=10), analysis, force=True)
    second = design_for(plant_with(FRICTION, FRICTION_DESIGN, b_hat=5), analysis, force=True)
    ad, bd = zoh_by_mpmath(*FRICTION_ABC[:2], 1e-3)
    loop = lambda design, scale: sampled_loop(design, SampledPlant(ad, scale * bd, FRICTION_ABC[2]))
    assert loop_spectrum(loop(first, 1.0), 1.0).spectral_radius == pytest.approx(
        loop_spectrum(loop(second, 0.5), 1.0).spectral_radius, rel=1e-12)
    (lo, hi), = first.checks.plant_loops[0].stable_gain_intervals
    (lo2, hi2), = second.checks.plant_loops[0].stable_gain_intervals
    assert 0.001 < min(lo, lo2) and max(hi, hi2) < 4          # edges, not scan limits
    assert (10 / hi, 10 / lo) == pytest.approx((5 / hi2, 5 / lo2), rel=1e-9)


# ---------------------------------------------------------------- the points and their linearizations

PENDULUM = """\
name: pendulum
states: [angle, rate]
inputs: [torque]
outputs: [y]
parameters: {w2: 9.0, d: 0.4}
f: [rate, -w2*sin(angle) - d*rate]
g: [0, 2]
h: [angle]
operating_point: {angle: 0.3}
simulation: {duration: 1.0, initial_state: {angle: 0.3}, reference: {kind: step, value: 0.5}}
design:
  sample_time: 0.001
  reference_model: {poles: [-5, -5]}
  tdc: {b_hat: 6, delay: 0.003}
  tdo: {poles: [-150, -150], alpha: 0.8, delay: 0.001}
"""


def test_the_points_of_a_nonlinear_plant_and_their_exact_jacobians():
    """A pendulum held at 0.3 rad by u0 = w2 sin(0.3) / 2, and at rest at the command 0.5 rad:
    A = [[0, 1], [-w2 cos(angle), -d]], B = [0, 2], C = [1, 0], sampled by mpmath here."""
    plant = parse_plant(PENDULUM, "pendulum.yaml")
    design = make_design(plant, 2, lambda p: np.full(len(p), 2.0), "none")
    linearization = plant_linearization(plant, design)
    assert linearization.notes == ()
    operating, command = linearization.points
    assert (operating.label, command.label) == ("operating point", "steady state of the command")
    for point, angle in ((operating, 0.3), (command, 0.5)):   # b_m = -a_m1: unit gain, y_ref = 0.5
        assert point.state == pytest.approx({"angle": angle, "rate": 0.0}, abs=1e-12)
        assert point.input == pytest.approx(9.0 * math.sin(angle) / 2, rel=1e-12)
        a = np.array([[0.0, 1.0], [-9.0 * math.cos(angle), -0.4]])
        ad, bd = zoh_by_mpmath(a, np.array([0.0, 2.0]), 0.001)
        np.testing.assert_allclose(point.sampled.ad, ad, rtol=0, atol=1e-14)
        np.testing.assert_allclose(point.sampled.bd, bd, rtol=1e-12)
        np.testing.assert_array_equal(point.sampled.c, [1.0, 0.0])


def test_an_operating_point_that_is_no_equilibrium_is_said_and_left_out():
    plant = parse_plant(PENDULUM.replace("f: [rate,", "f: [rate + 1,"), "pendulum.yaml")
    design = make_design(plant, 2, lambda p: np.full(len(p), 2.0), "none")
    linearization = plant_linearization(plant, design)
    assert [p.label for p in linearization.points] == ["steady state of the command"]
    assert any("not an equilibrium" in note for note in linearization.notes)
    assert linearization.points[0].state["rate"] == pytest.approx(-1.0, abs=1e-12)


def test_commands_without_a_final_value_have_no_steady_state():
    plant = parse_plant(PENDULUM, "pendulum.yaml")
    ramp = dataclasses.replace(plant, simulation=dataclasses.replace(plant.simulation, reference_kind="ramp"))
    design = make_design(plant, 2, lambda p: np.full(len(p), 2.0), "none")
    linearization = plant_linearization(ramp, design)
    assert [p.label for p in linearization.points] == ["operating point"]
    assert linearization.notes == ("a ramp command has no steady state: none is checked",)
    alone = dataclasses.replace(plant, simulation=None)
    assert [p.label for p in plant_linearization(alone, design).points] == ["operating point"]


def test_a_command_with_no_steady_state_is_said():
    """x1' = 1 + x2^2 never rests: Newton finds nothing, and says so."""
    text = PENDULUM.replace("f: [rate, -w2*sin(angle) - d*rate]", "f: [1 + rate**2, 0]")
    plant = parse_plant(text, "never_rests.yaml")
    design = make_design(plant, 2, lambda p: np.full(len(p), 2.0), "none")
    linearization = plant_linearization(plant, design)
    assert linearization.points == ()
    assert any("no steady state of the command" in note for note in linearization.notes)
    with pytest.raises(RuntimeError):
        steady_state(plant, 0.5, np.zeros(2), 0.0, simulated=False)


def test_the_steady_state_of_a_continuum_is_the_one_near_the_guess():
    """The pneumatic cylinder at rest: any pa = pb holds it. Newton's least-squares steps keep the
    guess's pressures and move only the position (y = home + 0.3)."""
    plant, _ = load_and_analyze(PLANTS / "pneumatic_servo.yaml")
    x, u = steady_state(plant, 0.3, np.array([0.15, 0.0, 3.5e5, 3.5e5]), 0.0, simulated=False)
    np.testing.assert_allclose(x, [0.45, 0.0, 3.5e5, 3.5e5], rtol=1e-12)
    assert u == pytest.approx(0.0, abs=1e-12)


# ---------------------------------------------------------------- marginal and hidden modes

MOTOR_SPEED = """\
name: speed_loop
states: [angle, speed, current]
inputs: [voltage]
outputs: [y]
parameters: {J: 2.0e-5, b: 1.0e-5, Kt: 0.05, R: 1.0, L: 1.0e-3}
f: [speed, (Kt*current - b*speed)/J, (-R*current - Kt*speed)/L]
g: [0, 0, 1/L]
h: [speed]
simulation: {duration: 1.0, reference: {kind: step, value: 10}}
design:
  sample_time: 0.0001
  reference_model: {poles: [-100, -100]}
  tdc: {b_hat: 2.0e7, delay: 0.0001}
  tdo: {poles: [-3000, -3000], alpha: 0.8, delay: 0.0001}
"""


def test_an_unobserved_integrator_is_marginal_and_passes_with_a_warning():
    """A speed loop: the angle integrates the speed and is not measured; no controller moves that
    mode (z = 1), so the loop is marginal, not unstable."""
    plant = parse_plant(MOTOR_SPEED, "speed.yaml")
    checks = design_for(plant, analyze(plant)).checks
    assert checks.passed
    for loop in checks.plant_loops:
        assert loop.verdict == "marginal"
        assert [complex(m) for m in loop.fixed_modes] == [pytest.approx(1.0, abs=1e-12)]
        assert loop.moved_radius < 1
    assert any("no controller moves" in warning for warning in checks.warnings)


def test_an_unstable_hidden_mode_fails():
    """The same plant with a growing unmeasured state x' = x: no controller can help."""
    text = (MOTOR_SPEED.replace("states: [angle, speed, current]", "states: [angle, speed, current, drift]")
            .replace("(-R*current - Kt*speed)/L]", "(-R*current - Kt*speed)/L, drift]").replace("g: [0, 0, 1/L]",
                                                                                               "g: [0, 0, 1/L, 0]"))
    plant = parse_plant(text, "drift.yaml")
    checks = design_for(plant, analyze(plant), force=True).checks
    assert not checks.passed
    for loop in checks.plant_loops:
        assert loop.verdict == "unstable" and loop.stable_gain_intervals == ()
        assert loop.spectral_radius == pytest.approx(math.exp(1e-4), rel=1e-12)


def test_the_pneumatic_design_passes_with_its_pressure_mode_marginal():
    """The cylinder's chambers at equal pressure hold it at rest for any pressure: a hidden mode at
    z = 1. The modes the law moves are inside the circle, and the check passes."""
    plant, analysis = load_and_analyze(PLANTS / "pneumatic_servo.yaml")
    checks = design_for(plant, analysis).checks
    assert checks.passed
    assert [loop.label for loop in checks.plant_loops] == ["operating point", "steady state of the command"]
    for loop in checks.plant_loops:
        assert loop.verdict == "marginal" and loop.moved_radius < 1
    # the encoder step q = 4.313e-5 m: std q / sqrt(12) through the loop's noise gain
    assert checks.input_noise_std == pytest.approx(checks.noise_to_input * 4.313e-5 / math.sqrt(12), rel=1e-12)


# ---------------------------------------------------------------- margins and noise

def test_margins_are_the_distances_to_the_edges_and_warn_within_ten_percent():
    analysis = analyze(parse_plant(FRICTION, "test.yaml"))
    far = design_for(plant_with(FRICTION, FRICTION_DESIGN, b_hat=10), analysis).checks
    (lo, hi), = far.plant_loops[0].stable_gain_intervals
    assert far.plant_loops[0].margin.down == pytest.approx(1 / lo) and far.plant_loops[0].margin.up == hi
    # the plant loop's lower b_hat edge is 10 / hi: 5 % above it the loop is within 10 % of the edge
    near = design_for(plant_with(FRICTION, FRICTION_DESIGN, b_hat=10 / hi * 1.05), analysis).checks
    assert near.passed and near.plant_loops[0].margin.up == pytest.approx(1.05, rel=1e-6)
    assert any("within 10% of a stability edge" in warning for warning in near.warnings)
    assert near.margin == min(near.b_margin.smallest, *(loop.margin.smallest for loop in near.plant_loops)) <= 1.05
    assert not any("stability edge" in warning for warning in far.warnings)


def test_the_noise_gain_is_the_std_of_u_of_the_generated_controller(tmp_path):
    """White noise on y through the generated Python controller around the sampled plant: the measured
    std of u matches noise_to_input within the statistics of 100,000 samples."""
    analysis = analyze(parse_plant(FRICTION, "test.yaml"))
    plant = plant_with(FRICTION, FRICTION_DESIGN, b_hat=10)
    generation = generate(plant, analysis)
    path = tmp_path / "sliding_mass.py"
    path.write_text(generation.files["sliding_mass.py"])
    controller = load_python_controller(path)
    ad, bd = zoh_by_mpmath(*FRICTION_ABC[:2], 1e-3)
    sigma, batches = 1e-3, 40
    noise = np.random.default_rng(3).normal(0.0, sigma, 105_000)
    x, inputs = np.zeros(2), []
    for n in noise:
        inputs.append(controller.step(float(FRICTION_ABC[2] @ x + n), 0.0))
        x = ad @ x + bd * inputs[-1]
    settled = np.array(inputs[5_000:]) / sigma                  # the loop settles within a few hundred samples
    variances = np.mean(settled.reshape(batches, -1) ** 2, axis=1)  # batch means of u^2 (the mean of u is 0)
    standard_error = np.std(variances, ddof=1) / math.sqrt(batches)
    predicted = generation.design.checks.noise_to_input ** 2
    assert abs(np.mean(variances) - predicted) <= 4 * standard_error
    assert standard_error < 0.05 * predicted                     # the test can tell a 20 % error


def test_stationary_gain_is_the_long_sum_of_noise_gains():
    """The doubling sum against verify's sample-by-sample sum over a horizon where the tail is < 1e-16."""
    analysis = analyze(parse_plant(ZERO, "test.yaml"))
    design = design_for(plant_with(ZERO, ZERO_DESIGN), analysis)
    ad, bd = zoh_by_mpmath(*ZERO_ABC[:2], 1e-3)
    loop = sampled_loop(design, SampledPlant(ad, bd, ZERO_ABC[2]))
    matrix = loop.matrix(1.0)
    samples = int(math.log(1e-18) / math.log(radius(matrix))) + 1
    reference = noise_gains(matrix, loop.noise_column[:, np.newaxis], loop.input_row, np.zeros(1), samples)[0]
    assert stationary_gain(matrix, loop.noise_column, loop.input_row) == pytest.approx(reference, rel=1e-9)
    assert stationary_gain(loop.matrix(1e3), loop.noise_column, loop.input_row) == math.inf   # unstable


def test_summary_lists_every_point_with_its_spectral_radius():
    analysis = analyze(parse_plant(MOTOR, "test.yaml"))
    summary = json.loads(generate(plant_with(MOTOR, MOTOR_DESIGN), analysis).files["summary.json"])
    checks = summary["checks"]
    assert [loop["point"] for loop in checks["plant_loops"]] == ["operating point", "steady state of the command"]
    for loop in checks["plant_loops"]:
        assert loop["verdict"] == "stable" and 0 < loop["spectral_radius"] < 1
        assert set(loop["state"]) == {"theta_m", "omega_m", "theta_l", "omega_l", "current"}
    assert checks["plant_loops"][1]["state"]["theta_m"] == pytest.approx(1.0, rel=1e-12)
    assert checks["margin"] > 1 and checks["noise_to_input"] > 0 and checks["input_noise_std"] is None
    assert "the simulated plant of simulation.plant" in checks["not_covered"]


def test_the_edges_of_the_plant_loop_agree_with_the_scan():
    """The edge method on a loop around a plant (not the chain), against the brute-force scan."""
    analysis = analyze(parse_plant(MOTOR, "test.yaml"))
    design = design_for(plant_with(MOTOR, MOTOR_DESIGN), analysis)
    ad, bd = zoh_by_mpmath(*MOTOR_ABC[:2], 1e-4)
    loop = sampled_loop(design, SampledPlant(ad, bd, MOTOR_ABC[2]))
    fast, slow = gain_stability(loop).intervals, scan_gain_intervals(loop)
    assert len(fast) == len(slow) >= 1
    for (a, b), (c, d) in zip(fast, slow):
        assert abs(a - c) <= 1e-9 * c and abs(b - d) <= 1e-9 * d


def test_a_plant_checked_at_no_point_gets_a_warning():
    """No equilibrium at the operating point and a command that never settles: the plant loop is not
    checked, and the checks say so."""
    text = PENDULUM.replace("f: [rate, -w2*sin(angle) - d*rate]", "f: [1 + rate**2, 0]")
    plant = parse_plant(text, "never_rests.yaml")
    checks = make_design(plant, 2, lambda p: np.full(len(p), 2.0), "none", force=True,
                         linearize=lambda design: plant_linearization(plant, design)).checks
    assert checks.plant_loops == () and len(checks.plant_notes) == 2
    assert any("not checked around the plant itself" in warning for warning in checks.warnings)
