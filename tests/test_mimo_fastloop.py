"""The compiled closed loop (toolchain/fastloop.py) of MIMO plants: against simulate_mimo's per-sample RK4 (the
same plant and law, interpreted by CasADi and Python), against CVODES, run by run in any batch, with simulate's
divergence, and a MIMO plant's actuator limits, end stops, quantization and noise on every output."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import yaml

import toolchain
from toolchain import fastloop
from toolchain.analysis import analyze
from toolchain.closed_loop import measurement_noise
from toolchain.commands import command, initial_state
from toolchain.mimo.reference import mimo_law_initial_state
from toolchain.mimo.simulation import simulate_mimo, steady_inputs
from toolchain.pipeline import design_for
from toolchain.plant_model import output_function, parameter_values
from toolchain.spec import channel_simulation

import toolchain.mimo.simulation as mimo_simulate

ROOT = Path(__file__).resolve().parent.parent
MIMO_PLANTS = ("two_link_arm.yaml", "quadruple_tank.yaml")
RK4_TOLERANCE = 1e-12        # relative: both RK4 of the same plant and law (measured: the arm equal, the tank 1.4e-13)
CVODES_TOLERANCE = 1e-5      # of each output's scale, as tests/test_fastloop.py for one input (docs/sweep.md)


def plant_of(data: dict, name: str):
    plant = toolchain.plant_from_dict(data, file=name)
    return plant, design_for(plant, analyze(plant), force=True)


def file_data(name: str, duration: float, **simulation) -> dict:
    data = yaml.safe_load((ROOT / "plants" / name).read_text())
    data["simulation"] = {**data["simulation"], "duration": duration, **simulation}
    return data


def interpreted(plant, design, controller="tdo"):
    """simulate_mimo sample by sample, the interpreted RK4 and its own controllers: what the compiled loop replaces."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(mimo_simulate, "fits", lambda *args: False)
        return simulate_mimo(plant, design, controller)


def assert_same_run(fast, slow, tolerance=RK4_TOLERANCE):
    assert fast.samples == slow.samples and fast.diverged == slow.diverged
    for name in ("u", "x", "y", "y_measured", "derivative_estimates"):
        a, b = getattr(fast, name), getattr(slow, name)
        assert a.shape == b.shape, name
        scale = 1 + np.max(np.abs(b), axis=0) if name in ("u", "derivative_estimates") else 1 + np.abs(b)
        assert np.all(np.abs(a - b) <= tolerance * scale), name
    assert np.allclose(fast.tracking_rms_per_output, slow.tracking_rms_per_output, rtol=1e-9, atol=0)


def test_the_compiled_loop_takes_the_mimo_controllers_with_rk4():
    plant, _ = plant_of(file_data("two_link_arm.yaml", 0.1), "arm")
    assert fastloop.fits(plant, "tdo", "rk4") and fastloop.fits(plant, "numdiff", "rk4")
    assert not fastloop.fits(plant, "tdo", "cvodes")
    assert not fastloop.fits(plant, "pid", "rk4")              # the arm's file has no design.pid


@pytest.mark.parametrize("name", MIMO_PLANTS)
def test_compiled_mimo_loop_is_the_interpreted_rk4(name):
    """The file's run with noise on every output (output i seeded noise.seed + i): the same numbers."""
    duration = {"two_link_arm.yaml": 1.5, "quadruple_tank.yaml": 100.0}[name]
    plant, design = plant_of(file_data(name, duration, noise={"kind": "uniform", "amplitude": 1e-3, "seed": 7}), name)
    fast, slow = simulate_mimo(plant, design), interpreted(plant, design)
    assert not fast.diverged and fast.samples >= 1000
    for i in range(2):                   # y_i + output i's own draw (seed 7 + i), in the compiled and the per-sample loop
        noise = measurement_noise("uniform", 1e-3, 7 + i, fast.samples)
        assert np.array_equal(fast.y_measured[:, i], fast.y[:, i] + noise)
        assert np.array_equal(slow.y_measured[:, i], slow.y[:, i] + noise)
    assert_same_run(fast, slow)


def test_actuator_limits_end_stops_and_quantization_of_a_mimo_plant():
    """The arm with an actuator limit tighter than the design's clipping on the shoulder, an end stop on the elbow
    that the step runs into, an encoder quantization and noise: the compiled loop as the interpreted one."""
    data = file_data("two_link_arm.yaml", 1.5, noise={"kind": "gaussian", "amplitude": 2e-4, "seed": 3})
    data["simulation"]["plant"] = {**data["simulation"]["plant"], "input_limits": [[-20, 20], [-8, 8]],
                                   "end_stops": [{"state": "q2", "rate": "dq2", "limits": [1.2, 2.0]}],
                                   "quantization": 1e-4}
    plant, design = plant_of(data, "arm")
    fast, slow = simulate_mimo(plant, design), interpreted(plant, design)
    assert np.min(fast.x[:, 1]) == 1.2                               # held at the stop
    assert np.max(np.abs(fast.u[:, 0])) > 20                         # the controller asks beyond the actuator
    levels = fast.y_measured / 1e-4
    assert np.max(np.abs(levels - np.round(levels))) < 1e-6
    assert_same_run(fast, slow)


def test_mimo_pid_in_the_compiled_loop():
    data = file_data("two_link_arm.yaml", 1.5)
    data["design"]["pid"] = [{"kp": 100, "ki": 300, "kd": 10, "cutoff": 300},
                             {"kp": 25, "ki": 75, "kd": 2.5, "cutoff": 300}]
    plant, design = plant_of(data, "arm")
    assert fastloop.fits(plant, "pid", "rk4")
    fast, slow = simulate_mimo(plant, design, "pid"), interpreted(plant, design, "pid")
    assert fast.derivative_estimates.shape == (fast.samples, 0)
    assert_same_run(fast, slow)


# simulate_mimo's numdiff multiplies by B_hat^-1 with numpy's matmul (BLAS: fused multiply-adds), the compiled
# loop without fusing: an ulp per sample, which the arm's numdiff loop (its torques at their limits 86 % of the
# time, docs/mimo.md) amplifies to 1.1e-11 of |u| over 2000 samples; the quadruple tank's stays at 7.5e-13.
NUMDIFF_TOLERANCE = {"two_link_arm.yaml": 1e-9, "quadruple_tank.yaml": RK4_TOLERANCE}


@pytest.mark.parametrize("name", MIMO_PLANTS)
def test_mimo_numdiff_in_the_compiled_loop(name):
    plant, design = plant_of(file_data(name, 2.0 if name == "two_link_arm.yaml" else 400.0), name)
    fast, slow = simulate_mimo(plant, design, "numdiff"), interpreted(plant, design, "numdiff")
    assert fast.derivative_estimates.shape[1] == sum(channel.relative_degree + 1 for channel in design.channels)
    assert_same_run(fast, slow, NUMDIFF_TOLERANCE[name])


@pytest.mark.parametrize("name", MIMO_PLANTS)
def test_compiled_mimo_loop_against_cvodes(name):
    """1000 samples of each MIMO plant's run: the compiled RK4 against CVODES sample by sample, output by output."""
    plant, design = plant_of(file_data(name, 1.0 if name == "two_link_arm.yaml" else 100.0), name)
    fast = simulate_mimo(plant, design)
    cvodes = simulate_mimo(dataclasses.replace(plant, simulation=dataclasses.replace(plant.simulation,
                                                                                      integrator="cvodes")), design)
    assert fast.samples == cvodes.samples == 1000 and not fast.diverged and not cvodes.diverged
    for i in range(2):
        span = max(np.ptp(cvodes.r[:, i]), np.ptp(cvodes.y[:, i]), np.max(np.abs(cvodes.y[:, i])))
        assert np.max(np.abs(fast.y[:, i] - cvodes.y[:, i])) <= CVODES_TOLERANCE * span


def test_a_mimo_run_gives_the_same_numbers_alone_and_in_any_batch():
    """10 arm runs with different payload masses and noise (two groups of lanes, the second padded) against
    three of them run alone through simulate_run: bit for bit."""
    plant, design = plant_of(file_data("two_link_arm.yaml", 0.4), "arm")
    loop = fastloop.closed_loop(plant, design)
    base = parameter_values(plant, simulated=True)
    names = [s.name for s in base]
    masses = np.linspace(1.0, 2.0, 10)
    parameters = np.array([[mass if n == "m2" else float(v) for n, v in zip(names, base.values())] for mass in masses])
    x0, u0 = initial_state(plant), steady_inputs(plant, initial_state(plant))
    output = output_function(plant, simulated=True, parametric=True)
    y0 = np.array([output(x0, p).full().ravel() for p in parameters])
    samples = 400
    commands = np.array([[command(channel_simulation(plant.simulation, i), design.sample_time, samples, y[i])
                          for i in range(2)] for y in y0]).transpose(0, 2, 1)
    noise = np.array([np.random.default_rng(seed).uniform(-1e-3, 1e-3, (samples, 2)) for seed in range(10)])
    states = np.array([mimo_law_initial_state(design, y, u0) for y in y0])
    batch = fastloop.run_loops(loop, np.tile(x0, (10, 1)), states, y0, parameters, commands, noise)
    assert batch.u.shape == (10, samples, 2) and batch.y_m.shape == (10, samples, 2)
    assert len({float(batch.u[i, -1, 1]) for i in range(10)}) == 10      # the runs differ
    for i in (0, 7, 9):
        overrides = dict(zip(names, parameters[i]))
        alone = fastloop.simulate_run(plant, design, "tdo", overrides, x0, y0[i], u0, commands[i], noise[i], 1e9)
        assert np.array_equal(alone[0], batch.x[i]) and np.array_equal(alone[3], batch.u[i])
        assert np.array_equal(alone[2], batch.y_measured[i]) and np.array_equal(alone[4], batch.estimates[i])


def test_a_mimo_run_that_diverges_stops_where_the_per_sample_loop_stops():
    """B_hat a tenth of the arm's: the loop blows up; both loops keep the same samples and say diverged."""
    data = file_data("two_link_arm.yaml", 1.0)
    data["design"]["tdc"] = {**data["design"]["tdc"], "b_hat": [[0.544, -0.544], [-0.544, 3.88]]}
    del data["design"]["input_limits"]
    del data["simulation"]["plant"]
    plant, design = plant_of(data, "arm")
    fast, slow = simulate_mimo(plant, design), interpreted(plant, design)
    assert fast.diverged and slow.diverged and 1 < fast.samples < 1000
    assert fast.samples == slow.samples
    assert np.array_equal(fast.u[:-1], slow.u[:-1])


def test_mimo_progress_is_reported_in_stretches():
    plant, design = plant_of(file_data("two_link_arm.yaml", 0.5), "arm")
    seen = []
    simulate_mimo(plant, design, progress=seen.append)
    assert len(seen) >= 10 and seen == sorted(seen) and seen[-1] == 1.0
