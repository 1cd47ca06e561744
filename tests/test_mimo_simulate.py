"""The MIMO reference law and closed-loop simulation (toolchain.mimo.reference, toolchain.mimo.simulation).

Independent checks: the CasADi law against a plain-Python transcription of the law in docs/mimo.md written
here; the m = 1 law against the single-input reference law; and the MIMO simulation of two decoupled
channels against the single-input simulation of each channel (same numbers, b diagonal: they must agree).
"""
from __future__ import annotations

import csv
import dataclasses
import importlib.util
import math

import numpy as np
import pytest

from conftest import PLANTS, ROOT, paper_design
from toolchain.analysis import analyze
from toolchain.errors import PlantError
from toolchain.mimo.design import Channel, MimoDesign, MimoDesignChecks, make_mimo_design
from toolchain.mimo.reference import mimo_law_initial_state, mimo_law_layout, mimo_reference_law
from toolchain.mimo.simulation import (mimo_result_json, plot_mimo_result, simulate_mimo, steady_inputs,
                                     write_mimo_csv)
from toolchain.pipeline import design_for
from toolchain.reference import law_initial_state, reference_law
from toolchain.simulation import CONTRACT_KEYS, simulate
from toolchain.spec import load_plant

CHECKS = MimoDesignChecks(region={}, region_source="by hand", spectral_radius_max=0.0, decoupling_norm_max=0.0,
                          zero_dynamics="none", failures=())


def mimo_design(channels, b_hat, d=3, input_limits=None, sample_time=0.001) -> MimoDesign:
    m = len(channels)
    return MimoDesign(name="hand", plant_file="hand.yaml", inputs=tuple(f"u{j + 1}" for j in range(m)),
                      outputs=tuple(c.output for c in channels), sample_time=sample_time, channels=tuple(channels),
                      b_hat=tuple(map(tuple, b_hat)), b_hat_inverse=tuple(map(tuple, np.linalg.inv(b_hat))),
                      tdc_delay_samples=d, input_limits=input_limits, precision="double", checks=CHECKS)


def channel_of(design, output: str) -> Channel:
    """A single-input Design's numbers as one output's Channel."""
    return Channel(output, design.relative_degree, design.reference_coefficients, design.reference_gain,
                   design.tdo_gains, design.alpha, design.tdo_delay_samples)


# ---------------------------------------------------------------- the law, written out in plain Python

class PlainLaw:
    """docs/mimo.md's law, one sample at a time, in lists (no CasADi, no numpy)."""

    def __init__(self, design: MimoDesign, y0, u0):
        self.d = design
        m = len(design.channels)
        self.zhat = [[y0[i]] + [0.0] * (c.relative_degree - 1) for i, c in enumerate(design.channels)]
        u0 = [min(max(u, lo), hi) for u, (lo, hi) in zip(u0, design.input_limits)] if design.input_limits else u0
        depth = max(design.tdc_delay_samples, *(c.tdo_delay_samples for c in design.channels))
        self.u_hist = [list(u0) for _ in range(depth)]        # u_hist[k] = u_{now-1-k}
        self.w_hist = [[0.0] * m for _ in range(depth)]

    def step(self, y, r):
        d, m = self.d, len(self.d.channels)
        e = [self.zhat[i][0] - y[i] for i in range(m)]
        v = [sum(a * z for a, z in zip(c.reference_coefficients, self.zhat[i])) + c.reference_gain * r[i]
             for i, c in enumerate(d.channels)]
        k = d.tdc_delay_samples
        u = [self.u_hist[k - 1][j] + sum(d.b_hat_inverse[j][l] * (v[l] - self.w_hist[k - 1][l]) for l in range(m))
             for j in range(m)]
        if d.input_limits:
            u = [min(max(u_j, lo), hi) for u_j, (lo, hi) in zip(u, d.input_limits)]
        w = []
        for i, c in enumerate(d.channels):
            s = c.tdo_delay_samples
            b_then = sum(d.b_hat[i][j] * self.u_hist[s - 1][j] for j in range(m))
            b_now = sum(d.b_hat[i][j] * u[j] for j in range(m))
            w.append(c.alpha * (self.w_hist[s - 1][i] - b_then + b_now) + c.tdo_gains[-1] * e[i])
        for i, c in enumerate(d.channels):
            z = self.zhat[i]
            self.zhat[i] = [z[j] + d.sample_time * (z[j + 1] + c.tdo_gains[j] * e[i]) for j in range(len(z) - 1)] \
                + [z[-1] + d.sample_time * w[i]]
        self.u_hist = [u] + self.u_hist[:-1]
        self.w_hist = [w] + self.w_hist[:-1]
        return u


def coupled_design(input_limits=None) -> MimoDesign:
    """Three outputs of relative degrees 2, 1, 3; their own delays; a full B_hat."""
    channels = [Channel("y1", 2, (-20.0, -9.0), 20.0, (-220.0, -12000.0), 0.8, 1),
                Channel("y2", 1, (-5.0,), 5.0, (-150.0,), 0.9, 3),
                Channel("y3", 3, (-60.0, -47.0, -12.0), 60.0, (-300.0, -3.0e4, -1.0e6), 0.7, 2)]
    b_hat = np.array([[2.0, 0.5, 0.0], [-0.3, 1.5, 0.2], [0.1, 0.0, 3.0]])
    return mimo_design(channels, b_hat, d=4, input_limits=input_limits)


@pytest.mark.parametrize("limits", [None, ((-3e4, 5e4), (-2e5, 1e5), (-1e6, 1.5e6))])
def test_law_matches_a_plain_python_transcription(limits):
    """2000 samples of random y, r (no plant: u wanders far; the limits clip each input in about a sixth of the
    samples): u and every observer state within 1e-12 of 1 + |value| of the plain-Python law."""
    design = coupled_design(limits)
    law, layout = mimo_reference_law(design), mimo_law_layout(design)
    y0, u0 = [0.3, -0.2, 1.0], [0.4, -3.0, 0.1]
    state, plain = mimo_law_initial_state(design, y0, u0), PlainLaw(design, y0, u0)
    rng = np.random.default_rng(7)
    clipped = np.zeros(3)
    for _ in range(2000):
        y, r = rng.normal(0.0, 1.0, 3), rng.normal(0.0, 1.0, 3)
        u, state = law(state, y, r)
        u, state = u.full().ravel(), state.full().ravel()
        expected = plain.step(list(y), list(r))
        assert np.allclose(u, expected, rtol=1e-12, atol=1e-12)
        for i in range(3):
            assert np.allclose(state[layout.zhat(i)], plain.zhat[i], rtol=1e-12, atol=1e-12)
        if limits:
            clipped += [u_j in pair for u_j, pair in zip(u, limits)]
    assert limits is None or np.all((clipped > 200) & (clipped < 1000))


def test_a_sample_whose_unclipped_input_overflows_is_dropped_as_the_generated_code_drops_it():
    """The arm: r_1 = 1e308 overflows b_m1 r_1 and so u before its clipping: the reference drops the sample (state
    kept, the last applied u returned) as the checked-in generated Python does; it used to return u at its limits."""
    plant = load_plant(PLANTS / "two_link_arm.yaml")
    design = make_mimo_design(plant, analyze(plant))
    law = mimo_reference_law(design)
    spec = importlib.util.spec_from_file_location("arm", ROOT / "generated" / "two_link_arm" / "two_link_arm.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    python = module.Controller()
    y0, u0 = [0.0, math.pi / 2], [6.0, 0.0]
    state = mimo_law_initial_state(design, y0, u0)
    python.reset(y0, u0)
    for r in ([0.1, math.pi / 2], [1e308, math.pi / 2], [0.1, math.pi / 2]):
        before = state
        u, state = law(state, y0, r)
        u, state = u.full().ravel(), state.full().ravel()
        np.testing.assert_allclose(u, python.step(y0, r), rtol=1e-12, atol=1e-12)
        if r[0] == 1e308:
            np.testing.assert_array_equal(state, before)
            np.testing.assert_array_equal(u, before[mimo_law_layout(design).last_input])


def test_law_of_one_output_is_the_single_input_law_bit_for_bit():
    """m = 1: the MIMO law with the paper's numbers gives exactly the single-input reference law's u and state."""
    siso = paper_design(input_limits=(-3.0, 3.0))
    design = mimo_design([channel_of(siso, "y")], np.array([[siso.b_hat]]), d=siso.tdc_delay_samples,
                         input_limits=((-3.0, 3.0),))
    assert design.b_hat_inverse == ((1.0 / siso.b_hat,),)
    a, b = reference_law(siso), mimo_reference_law(design)
    state_a, state_b = law_initial_state(siso, 0.3, 0.5), mimo_law_initial_state(design, [0.3], [0.5])
    assert np.array_equal(state_a, state_b)
    rng = np.random.default_rng(3)
    for _ in range(1000):
        y, r = rng.normal(), rng.normal()
        u_a, state_a = a(state_a, y, r)
        u_b, state_b = b(state_b, [y], [r])
        assert float(u_a) == float(u_b)
        assert np.array_equal(state_a.full(), state_b.full())


def test_initial_state_clips_u0_and_counts_non_finite_entries_as_zero():
    design = coupled_design(((-2.0, 2.0), (-1.0, 1.5), (-3.0, 0.5)))
    layout = mimo_law_layout(design)
    state = mimo_law_initial_state(design, [0.5, math.nan, 2.0], [5.0, math.inf, -1.0])
    assert [state[layout.zhat(i).start] for i in range(3)] == [0.5, 0.0, 2.0]
    assert list(state[layout.last_input]) == [2.0, 0.0, -1.0]
    assert list(state[layout.u_past(layout.history)]) == [2.0, 0.0, -1.0]
    assert not np.any(state[layout.w_past(1).start:layout.last_input.start])


def test_a_non_finite_measurement_drops_the_whole_sample():
    design = coupled_design()
    law = mimo_reference_law(design)
    state = mimo_law_initial_state(design, [0.1, 0.2, 0.3], [1.0, 2.0, 3.0])
    u, moved = law(state, [0.0, 0.1, 0.2], [1.0, 1.0, 1.0])
    u_dropped, kept = law(moved.full().ravel(), [0.0, math.nan, 0.2], [1.0, 1.0, 1.0])
    assert np.array_equal(kept.full().ravel(), moved.full().ravel())
    assert np.array_equal(u_dropped.full(), u.full())


# ---------------------------------------------------------------- two decoupled channels against two SISO runs

MASSES = {"m1": 2.0, "m2": 0.5, "c1": 0.4, "c2": 1.0}
CHANNELS = [  # (output, mass, damper, reference, b_hat, tdo block, pid, end stops of the position)
    ("y1", "m1", "c1", 1.0, 2.0, "{gains: [-220, -12000], alpha: 0.8, delay: 0.001}", "{kp: 40, ki: 10, kd: 8}",
     "[-1, 0.22]"),
    ("y2", "m2", "c2", -0.5, 8.0, "{poles: [-80, -90], alpha: 0.9, delay: 0.002}", "{kp: 10, ki: 2, kd: 2}",
     "[0.14, 1]"),
]
QUANTIZATION = 0.0005


def siso_text(i: int, noise: float) -> str:
    out, mass, damper, value, b_hat, tdo, pid, stops = CHANNELS[i]
    return f"""\
name: channel{i + 1}
states: [p, v]
inputs: [u]
outputs: [{out}]
parameters: {{{mass}: {MASSES[mass]}, {damper}: {MASSES[damper]}}}
f: [v, -{damper}/{mass}*v]
g: [0, 1/{mass}]
h: [p]
operating_point: {{p: 0.2, v: 0}}
design:
  sample_time: 0.001
  reference_model: {{poles: [-4, -5]}}
  tdc: {{b_hat: {b_hat}, delay: 0.003}}
  tdo: {tdo}
  input_limits: [-3, 3]
  pid: {pid}
simulation:
  duration: 0.4
  initial_state: {{p: 0.2}}
  reference: {{kind: step, value: {value}, time: 0.05}}
  noise: {{amplitude: {noise}, seed: {11 + i}}}
  plant: {{input_limits: [-2.5, 2.5], quantization: {QUANTIZATION}, end_stops: [{{state: p, rate: v, limits: {stops}}}]}}
"""


def mimo_text(noise: float) -> str:
    (o1, _, _, v1, b1, t1, p1, s1), (o2, _, _, v2, b2, t2, p2, s2) = CHANNELS
    return f"""\
name: two_masses
states: [p1, v1, p2, v2]
inputs: [u1, u2]
outputs: [{o1}, {o2}]
parameters: {{m1: 2.0, m2: 0.5, c1: 0.4, c2: 1.0}}
f: [v1, -c1/m1*v1, v2, -c2/m2*v2]
g: {{u1: [0, 1/m1, 0, 0], u2: [0, 0, 0, 1/m2]}}
h: [p1, p2]
operating_point: {{p1: 0.2, v1: 0, p2: 0.2, v2: 0}}
design:
  sample_time: 0.001
  reference_model: {{poles: [-4, -5]}}
  tdc: {{b_hat: [{b1}, {b2}], delay: 0.003}}
  tdo: [{t1}, {t2}]
  input_limits: [[-3, 3], [-3, 3]]
  pid: [{p1}, {p2}]
simulation:
  duration: 0.4
  initial_state: {{p1: 0.2, p2: 0.2}}
  reference: {{kind: step, value: [{v1}, {v2}], time: 0.05}}
  noise: {{amplitude: {noise}, seed: 11}}
  plant:
    input_limits: [[-2.5, 2.5], [-2.5, 2.5]]
    quantization: {QUANTIZATION}
    end_stops: [{{state: p1, rate: v1, limits: {s1}}}, {{state: p2, rate: v2, limits: {s2}}}]
"""


def load(plant_file, text: str, name: str):
    plant = load_plant(plant_file(text, name))
    return plant


@pytest.fixture(scope="module")
def two_masses(tmp_path_factory):
    """(MIMO plant, its hand-made MimoDesign, [(SISO plant, SISO design)] per channel), with noise 0.002; each
    channel's design passes generate's checks (b_hat 4 times b: inside the stable interval at d = 3)."""
    folder = tmp_path_factory.mktemp("two_masses")
    sisos = []
    for i in range(2):
        path = folder / f"channel{i + 1}.yaml"
        path.write_text(siso_text(i, 0.002))
        plant = load_plant(path)
        sisos.append((plant, design_for(plant, analyze(plant))))
    path = folder / "two_masses.yaml"
    path.write_text(mimo_text(0.002))
    plant = load_plant(path)
    designs = [design for _, design in sisos]
    design = mimo_design([channel_of(d, out) for d, (out, *_) in zip(designs, CHANNELS)],
                         np.diag([d.b_hat for d in designs]), d=3, input_limits=((-3.0, 3.0), (-3.0, 3.0)))
    return plant, design, sisos


def siso_noise_seed(plant, seed):
    return dataclasses.replace(plant, simulation=dataclasses.replace(plant.simulation, noise_seed=seed))


@pytest.mark.parametrize("controller", ["tdo", "numdiff", "pid"])
@pytest.mark.parametrize("overrides", [None, {"m1": 2.6, "c2": 1.4}])
def test_decoupled_channels_match_single_input_runs(two_masses, controller, overrides):
    """b diagonal, the channels independent: each output and input of the MIMO run is the single-input run of its
    channel (noise of output i seeded noise.seed + i, which the SISO files use) within 1e-9 of 1 + |value|;
    with the plant's parameters changed (model mismatch) too. Both single-input files saturate (design -3..3,
    actuator -2.5..2.5), quantize the measurement and stop the position short of some commands (end stops), so
    each of those is exercised per channel."""
    plant, design, sisos = two_masses
    result = simulate_mimo(plant, design, controller, parameter_overrides=overrides)
    assert result.samples == 400 and not result.diverged
    for i, (siso_plant, siso_design) in enumerate(sisos):
        mine = {k: v for k, v in (overrides or {}).items() if k in {str(p) for p in siso_plant.parameters}}
        single = simulate(siso_plant, siso_design, controller, parameter_overrides=mine)
        for mimo_values, siso_values in ((result.y[:, i], single.y), (result.u[:, i], single.u),
                                         (result.y_measured[:, i], single.y_measured), (result.r[:, i], single.r),
                                         (result.y_m[:, i], single.y_m)):
            assert np.allclose(mimo_values, siso_values, rtol=1e-9, atol=1e-9)
        assert math.isclose(result.tracking_rms_per_output[i], single.tracking_rms, rel_tol=1e-6, abs_tol=1e-12)
        assert result.start_output[i] == single.start_output
        assert result.settle_tolerance[i] == pytest.approx(single.settle_tolerance)
    assert result.tracking_rms == max(result.tracking_rms_per_output)
    assert result.saturated_fraction > 0
    assert np.all(np.abs(result.y_measured / QUANTIZATION - np.round(result.y_measured / QUANTIZATION)) < 1e-6)
    assert np.any(result.x[:, 0] == 0.22) and np.any(result.x[:, 2] == 0.14)        # both end stops reached


def test_json_has_the_contract_keys_and_per_output_lists(two_masses):
    plant, design, _ = two_masses
    result = simulate_mimo(plant, design, "tdo")
    summary = mimo_result_json(result)
    assert set(CONTRACT_KEYS) <= set(summary)
    assert summary["tracking_rms"] == max(summary["tracking_rms_per_output"])
    assert len(summary["final_output"]) == len(summary["max_abs_input"]) == 2
    assert summary["final_output"] == list(result.final_output)


def test_csv_and_plot(two_masses, tmp_path):
    plant, design, _ = two_masses
    result = simulate_mimo(plant, design, "tdo", noise_amplitude=0.0)
    write_mimo_csv(result, tmp_path / "run.csv")
    rows = list(csv.reader((tmp_path / "run.csv").open()))
    assert rows[0][:9] == ["t", "r_y1", "y1", "y1_measured", "y1_m", "r_y2", "y2", "y2_measured", "y2_m"]
    assert rows[0][9:15] == ["u1", "u2", "p1", "v1", "p2", "v2"]
    assert rows[0][15:] == ["y1_est", "d1y1_est", "d2y1_est", "y2_est", "d1y2_est", "d2y2_est"]
    assert len(rows) == 401
    assert float(rows[-1][2]) == result.y[-1, 0] and float(rows[-1][10]) == result.u[-1, 1]
    plot_mimo_result(result, tmp_path / "run.png")
    assert (tmp_path / "run.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_siso_dispatch_goes_to_simulate_mimo(two_masses):
    """toolchain.simulation.simulate of a MIMO plant is simulate_mimo."""
    plant, design, _ = two_masses
    via_siso = simulate(plant, design, "numdiff")
    direct = simulate_mimo(plant, design, "numdiff")
    assert np.array_equal(via_siso.u, direct.u)


def test_external_controller_in_the_loop(two_masses):
    """A step(y, r) -> list that is the reference law itself gives the reference run; start(y0, u0) is given lists."""
    plant, design, _ = two_masses
    law = mimo_reference_law(design)
    started = []
    box = {}

    def start(y0, u0):
        started.append((y0, u0))
        box["state"] = mimo_law_initial_state(design, y0, u0)

    def step(y, r):
        u, box["state"] = law(box["state"], y, r)
        return list(u.full().ravel())

    external = simulate_mimo(plant, design, "tdo", step=step, start=start)
    reference = simulate_mimo(plant, design, "tdo")
    assert isinstance(started[0][0], list) and len(started[0][1]) == 2
    assert np.array_equal(external.u, reference.u)
    assert external.derivative_estimates.shape == (400, 0) and external.estimate_names == ()


# ---------------------------------------------------------------- the bumpless start

def test_steady_inputs_hold_a_state_against_gravity(plant_file):
    """A coupled plant with constant loads: u0 solves f(x0) + G(x0) u0 = 0; held with r = y0 nothing moves."""
    text = mimo_text(0.0).replace("f: [v1, -c1/m1*v1, v2, -c2/m2*v2]", "f: [v1, -c1/m1*v1 - 3, v2, -c2/m2*v2 + 1]")
    text = text.replace("g: {u1: [0, 1/m1, 0, 0], u2: [0, 0, 0, 1/m2]}", "g: {u1: [0, 1/m1, 0, 0.5], u2: [0, 0, 0, 1/m2]}")
    text = text.replace("value: [1.0, -0.5]", "value: [0.2, 0.2]").replace("-2.5, 2.5", "-9, 9")
    plant = load_plant(plant_file(text))
    u0 = steady_inputs(plant, np.array([0.2, 0.0, 0.2, 0.0]))
    assert u0 == pytest.approx([6.0, -0.5 - 0.5 * 0.5 * 6.0], rel=1e-12)
    design = mimo_design([Channel("y1", 2, (-20.0, -9.0), 20.0, (-220.0, -12000.0), 0.8, 1),
                          Channel("y2", 2, (-20.0, -9.0), 20.0, (-170.0, -7200.0), 0.9, 2)],
                         np.array([[0.5, 0.0], [0.5, 2.0]]), d=3)
    result = simulate_mimo(plant, design, "tdo")
    assert result.start_input == pytest.approx(tuple(u0)) and result.start_note == ""
    assert np.max(np.abs(result.y - 0.2)) < 1e-12 and np.max(np.abs(result.u - u0)) < 1e-9


def test_no_steady_input_starts_at_zero_and_says_so(plant_file):
    """p1' = 1 cannot be held by any input: u0 = 0 with the note."""
    text = mimo_text(0.0).replace("f: [v1, -c1/m1*v1, v2, -c2/m2*v2]", "f: [1 + v1, -c1/m1*v1, v2, -c2/m2*v2]")
    plant = load_plant(plant_file(text))
    assert steady_inputs(plant, np.zeros(4)) is None
    design = mimo_design([Channel("y1", 2, (-20.0, -9.0), 20.0, (-220.0, -12000.0), 0.8, 1)] * 2,
                         np.diag([0.5, 2.0]), d=3)
    result = simulate_mimo(dataclasses.replace(plant, simulation=dataclasses.replace(plant.simulation, duration=0.01)),
                           design, "tdo")
    assert result.start_input == (0.0, 0.0) and "not an equilibrium" in result.start_note


def test_a_wrong_sign_of_b_hat_diverges_and_the_run_stops_there(two_masses):
    """B_hat_11 of the wrong sign: input 1 runs away; the run stops at the first u beyond 1e6 (1 + max |r|),
    says so, and its arrays end there."""
    plant, design, _ = two_masses
    plant = dataclasses.replace(plant, simulation=dataclasses.replace(plant.simulation, plant=None, duration=2.0))
    wrong = mimo_design(design.channels, np.diag([-design.b_hat[0][0], design.b_hat[1][1]]), d=3)
    result = simulate_mimo(plant, wrong, "tdo")
    assert result.diverged and not result.settled and result.samples < 2000
    assert np.max(np.abs(result.u[-1])) > 1e6 * (1 + 1.0) and np.all(np.abs(result.u[:-1]) <= 2e6)
    assert result.y.shape == result.y_m.shape == result.u.shape == (result.samples, 2)
    assert mimo_result_json(result)["diverged"] is True


def test_a_run_longer_than_the_bound_is_refused_before_it_starts(two_masses):
    plant, design, _ = two_masses
    with pytest.raises(PlantError, match="more than the bound of 100 integration steps") as error:
        simulate_mimo(plant, design, "tdo", max_steps=100)
    assert error.value.key == "simulation.duration"
