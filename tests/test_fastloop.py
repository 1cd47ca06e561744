"""The compiled closed loop (toolchain/fastloop.py) against CVODES, against the interpreted RK4 it
replaces, run by run in any batch, with simulate's divergence, its cache and a broken compiler."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import yaml

import toolchain
from toolchain import fastloop
from toolchain.analysis import analyze
from toolchain.api import EXAMPLE_PLANT
from toolchain.commands import command, initial_state
from toolchain.errors import CompilerError
from toolchain.pipeline import design_for
from toolchain.plant_model import make_integrator, output_function, parameter_values
from toolchain.reference import law_initial_state
from toolchain.simulation import simulate, steady_input
from toolchain.spec import load_plant

import toolchain.simulation as simulate_module

ROOT = Path(__file__).resolve().parent.parent
# plants/ files that the loop can run: a design and a simulation block
DESIGNED = sorted(path.name for path in (ROOT / "plants").glob("*.yaml")
                  if "\ndesign:" in path.read_text() and "\nsimulation:" in path.read_text())
ALL_PLANTS = sorted(path.name for path in (ROOT / "plants").glob("*.yaml"))
CVODES_TOLERANCE = 1e-5      # of the output's scale (ranges of r and y, largest |y|): docs/sweep.md (measured at most 1.2e-6, CVODES's own error)
RK4_TOLERANCE = 1e-9         # relative: the interpreted RK4 and the compiled one differ by libmvec's last bits


def loaded(name: str, duration: float | None = None):
    plant = load_plant(ROOT / "plants" / name)
    if duration is not None:
        plant = dataclasses.replace(plant, simulation=dataclasses.replace(plant.simulation, duration=duration))
    return plant, design_for(plant, without_a_controller_skipped(plant, analyze(plant)), force=True)


def without_a_controller_skipped(plant, analysis):
    """The analysis; a plant no controller can be designed for (the unicycle: its decoupling matrix is
    singular) has no loop to run, and is skipped (test_generated and test_verify check the refusal)."""
    if not analysis.well_defined:
        pytest.skip(f"{plant.name}: not well defined, no controller and so no loop")
    return analysis


def with_integrator(plant, integrator: str):
    return dataclasses.replace(plant, simulation=dataclasses.replace(plant.simulation, integrator=integrator))


def interpreted(plant, design, controller="tdo"):
    """simulate sample by sample with the interpreted RK4 (make_integrator) and simulate's own
    controllers: the path the compiled loop replaces."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(simulate_module, "fits", lambda *args: False)
        return simulate(plant, design, controller)


def test_every_designed_plant_is_covered():
    assert {"third_order.yaml", "pneumatic_servo.yaml"} <= set(DESIGNED)


@pytest.mark.parametrize("name", DESIGNED)
def test_compiled_loop_against_cvodes(name):
    """The fixed-step loop against the CVODES reference (abstol 1e-12, reltol 1e-10, one call per
    sample) over the first 1000 samples of each designed plant's run, relative to the output's scale."""
    plant, design = loaded(name)
    plant, design = loaded(name, duration=min(plant.simulation.duration, 1000 * design.sample_time))
    fast = simulate(with_integrator(plant, "rk4"), design)
    reference = simulate(with_integrator(plant, "cvodes"), design)
    assert fast.samples == reference.samples and fast.diverged == reference.diverged
    span = max(np.ptp(reference.r), np.ptp(reference.y), np.max(np.abs(reference.y)))
    assert np.max(np.abs(fast.y - reference.y)) <= CVODES_TOLERANCE * span


ONE_STEP_TOLERANCE = 1e-8    # of 1 + |x|, per sample: CVODES's own error (reltol 1e-10) and RK4's local error


def with_a_loop(name: str) -> tuple:
    """Every plant of plants/, closed for 300 samples: its own design and simulation block, or a cautious
    one (b_hat ten times b(x0), 1 ms, a command step of 0.01)."""
    data = yaml.safe_load((ROOT / "plants" / name).read_text())
    plant = toolchain.plant_from_dict(data, file=name)
    analysis = without_a_controller_skipped(plant, analyze(plant))
    r = analysis.relative_degree
    if "design" not in data:
        b0 = abs(float(analysis.b_function()(np.array([plant.x0]))[0]))
        data["design"] = {"sample_time": 0.001, "reference_model": {"poles": [-5.0 - i for i in range(r)]},
                          "tdc": {"b_hat": 10 * b0 if b0 > 0 else 100.0, "delay": 0.002},
                          "tdo": {"poles": [-200.0 - 10 * i for i in range(r)], "alpha": 0.8, "delay": 0.001}}
    simulation = dict(data.get("simulation") or {"reference": {"kind": "step", "value": 0.01}})
    simulation["duration"] = min(simulation.get("duration", 1.0), 300 * data["design"]["sample_time"])
    data["simulation"] = {**simulation, "integrator": "rk4"}
    plant = toolchain.plant_from_dict(data, file=name)
    return plant, design_for(plant, analyze(plant), force=True)


@pytest.mark.parametrize("name", ALL_PLANTS)
def test_every_sample_of_the_compiled_loop_is_one_cvodes_sample(name):
    """The compiled run's state at k + 1 against CVODES started from its state at k with its u_k, for
    every sample of every plant of plants/: the plant's integration, whatever the loop does with it."""
    plant, design = with_a_loop(name)
    run = simulate(plant, design)
    assert run.samples > 100 and not run.diverged
    step = make_integrator(plant, design.sample_time, "cvodes", simulated=True)
    for k in range(run.samples - 1):
        reference = np.array(step(run.x[k], run.u[k])).ravel()
        assert np.all(np.abs(run.x[k + 1] - reference) <= ONE_STEP_TOLERANCE * (1 + np.abs(reference))), k


@pytest.mark.parametrize("name, controller", [("third_order.yaml", "tdo"), ("third_order.yaml", "numdiff"),
                                              ("pneumatic_servo.yaml", "tdo"), ("pneumatic_servo.yaml", "numdiff"),
                                              ("pneumatic_servo.yaml", "pid")])
def test_compiled_loop_is_the_interpreted_rk4(name, controller):
    """The same RK4 and controllers, interpreted by CasADi and Python sample by sample: the same
    numbers (the pneumatic servo: its quantized encoder, end stops and saturation too), with noise."""
    plant, design = loaded(name, duration=0.5)
    plant = toolchain.with_values(with_integrator(plant, "rk4"), noise_amplitude=1e-4)
    slow = interpreted(plant, design, controller)
    fast = simulate(plant, design, controller)
    assert fast.samples == slow.samples
    assert np.max(np.abs(fast.u - slow.u)) <= RK4_TOLERANCE * np.max(np.abs(slow.u))
    assert np.max(np.abs(fast.x - slow.x) / (1 + np.abs(slow.x))) <= RK4_TOLERANCE
    assert np.max(np.abs(fast.y_measured - slow.y_measured)) <= RK4_TOLERANCE * (1 + np.max(np.abs(fast.y)))
    assert fast.derivative_estimates.shape == slow.derivative_estimates.shape
    estimates = np.abs(fast.derivative_estimates - slow.derivative_estimates)
    assert np.all(estimates <= RK4_TOLERANCE * (1 + np.max(np.abs(slow.derivative_estimates), axis=0)))


def runs_of(plant, design, masses, seeds):
    """run_loops over the pneumatic servo at these piston masses and noise seeds."""
    loop = fastloop.closed_loop(plant, design)
    base = parameter_values(plant, simulated=True)
    names = [s.name for s in base]
    parameters = np.array([[m if n == "M" else float(v) for n, v in zip(names, base.values())] for m in masses])
    x0 = initial_state(plant)
    y0 = np.array([float(output_function(plant, simulated=True, parametric=True)(x0, p)) for p in parameters])
    samples = int(round(plant.simulation.duration / design.sample_time))
    commands = np.array([command(plant.simulation, design.sample_time, samples, y) for y in y0])
    noise = np.array([np.random.default_rng(seed).uniform(-1e-4, 1e-4, samples) for seed in seeds])
    states = np.array([law_initial_state(design, y, steady_input(plant, x0)) for y in y0])
    return fastloop.run_loops(loop, np.tile(x0, (len(masses), 1)), states, y0, parameters, commands, noise)


def test_a_run_gives_the_same_numbers_alone_and_in_any_batch():
    """11 runs (two groups of lanes, the second padded) and each of three of them alone: bit for bit."""
    plant, design = loaded("pneumatic_servo.yaml", duration=0.2)
    masses = np.linspace(0.4, 1.2, 11)
    batch = runs_of(plant, design, masses, range(11))
    for i in (0, 7, 10):
        alone = runs_of(plant, design, masses[i:i + 1], [i])
        assert np.array_equal(alone.records[0], batch.records[i])
    assert not np.array_equal(batch.records[0], batch.records[1])       # the parameters do reach the plant


# the spring-mass plant with a cubic spring whose exponent is a parameter: the compiled substep runs
# p ** n as exp(n log p), which is not pow where p <= 0; the run starts at p = -0.5 and crosses 0
POWER_PLANT = {**EXAMPLE_PLANT, "simulation": {
    **EXAMPLE_PLANT["simulation"], "duration": 0.5, "integrator": "rk4", "initial_state": {"p": -0.5},
    "plant": {"parameters": {"n": 3, "c": 0.5}, "f": ["v", "(u - k*p - c*p**n)/m"]}}}


def test_a_power_of_a_negative_base_is_pow_itself():
    """p ** n at p < 0 (n = 3, a parameter): the lanes where exp(n log p) is not pow run pow itself,
    so the run is the interpreted RK4's (where exp-log alone gives NaN and the run diverges)."""
    plant = toolchain.plant_from_dict(POWER_PLANT)
    design = design_for(plant, analyze(plant), force=True)
    assert "exp(" in fastloop.closed_loop(plant, design).program.source
    slow, fast = interpreted(plant, design), simulate(plant, design)
    assert np.min(slow.x[:, 0]) < 0 < np.max(slow.x[:, 0]) and not slow.diverged
    assert fast.samples == slow.samples and not fast.diverged
    assert np.max(np.abs(fast.x - slow.x) / (1 + np.abs(slow.x))) <= RK4_TOLERANCE
    assert np.max(np.abs(fast.u - slow.u)) <= RK4_TOLERANCE * np.max(np.abs(slow.u))


def test_a_lane_that_runs_pow_leaves_the_others_alone():
    """A batch of the power plant where some runs start below 0 (pow) and others above (exp-log
    throughout): each run alone gives the same numbers as in the batch, bit for bit."""
    plant = toolchain.plant_from_dict(POWER_PLANT)
    design = design_for(plant, analyze(plant), force=True)
    loop = fastloop.closed_loop(plant, design)
    starts = np.array([-0.5, 0.5, 0.25, -0.1, 0.75, 0.5, 0.3, 0.6, 0.1, -0.2])
    x0 = np.stack([starts, np.zeros_like(starts)], axis=1)
    values = np.array(list(parameter_values(plant, simulated=True).values()))
    samples = 200
    state = np.array([law_initial_state(design, p, 0.0) for p in starts])
    commands, noise = np.ones((len(starts), samples)), np.zeros((len(starts), samples))

    def runs(i):
        return fastloop.run_loops(loop, x0[i], state[i], starts[i], np.tile(values, (len(i), 1)), commands[i], noise[i])
    batch = runs(np.arange(len(starts)))
    assert np.all(np.isfinite(batch.records))
    for i in range(len(starts)):
        assert np.array_equal(runs(np.array([i])).records[0], batch.records[i]), i


def test_divergence_stops_where_simulate_stops():
    """A b_hat far too small blows the spring-mass loop up: the compiled run reports the same
    sample of divergence as the per-sample loop, and the same numbers up to it."""
    plant = toolchain.with_values(toolchain.plant_from_dict(EXAMPLE_PLANT), tdc_b_hat=0.05, duration=2.0,
                                  integrator="rk4")
    design = design_for(plant, analyze(plant), force=True)
    slow, fast = interpreted(plant, design), simulate(plant, design)
    assert slow.diverged and fast.diverged
    assert fast.samples == slow.samples < 2000
    assert np.allclose(fast.u[:-1], slow.u[:-1], rtol=1e-9, atol=0)


def test_quantizer_rounds_ties_to_even_as_python():
    value = ca.SX.sym("v")
    quantize = ca.Function("q", [value], [fastloop._quantized(value, 0.5)])
    rng = np.random.default_rng(3)
    values = [0.25, 0.75, -0.25, -0.75, 1.25, 0.0, 0.49999999999999994 * 0.5, 1e300, -1e300, 3.7e-5,
              *rng.normal(0, 10, 200)]
    for v in values:
        assert float(quantize(v)) == 0.5 * round(v / 0.5), v
    assert np.isinf(float(quantize(np.inf))) and np.isnan(float(quantize(np.nan)))


def test_compiled_once_per_content(tmp_path, monkeypatch):
    """A new cache folder: compiled once (timed), then found in memory, then on disk by a fresh load."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(fastloop, "_loaded", {})
    plant, design = loaded("third_order.yaml")
    first = fastloop.closed_loop(plant, design)
    assert first.compile_seconds > 0 and first.library.parent == tmp_path / "iol-gen" / "loops"
    assert fastloop.closed_loop(plant, design) is first
    monkeypatch.setattr(fastloop, "_loaded", {})
    again = fastloop.closed_loop(plant, design)
    assert again.library == first.library and again.compile_seconds == 0
    other = fastloop.closed_loop(*loaded("third_order_tuned.yaml"))
    assert other.library != first.library
    assert [p.name for p in (tmp_path / "iol-gen" / "loops").iterdir() if p.name.startswith(".")] == []


def test_a_cache_others_may_write_is_not_loaded_from(tmp_path, monkeypatch):
    """ctypes runs a library's constructors when it loads it: a library in a cache folder that another user
    can write (a shared XDG_CACHE_HOME) could be anyone's. Such a folder is passed over: the library is kept
    apart (in a 0700 folder of its own, removed once it is open), and one that others may write is compiled
    again, never loaded. tests/test_loop_cache.py has the rest of the cache's tests."""
    import os
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(fastloop, "_loaded", {})
    shared = tmp_path / "iol-gen" / "loops"
    shared.mkdir(parents=True)
    shared.chmod(0o777)
    plant, design = loaded("third_order.yaml")
    loop = fastloop.closed_loop(plant, design)
    assert loop.library.parent != shared and not any(shared.iterdir())
    assert not loop.library.parent.exists()
    shared.chmod(0o700)                         # private again: the cache is used
    monkeypatch.setattr(fastloop, "_loaded", {})
    cached = fastloop.closed_loop(plant, design)
    assert cached.library.parent == shared and not cached.library.stat().st_mode & 0o022
    cached.library.chmod(0o777)                 # a library others may write: compiled again, not loaded
    monkeypatch.setattr(fastloop, "_loaded", {})
    again = fastloop.closed_loop(plant, design)
    assert again.compile_seconds > 0 and not again.library.stat().st_mode & 0o022
    assert os.stat(again.library).st_uid == os.getuid()


def test_a_broken_compiler_is_a_compiler_error(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(fastloop, "_loaded", {})
    plant, design = loaded("third_order.yaml")
    with pytest.raises(CompilerError) as failure:
        fastloop.closed_loop(plant, design, compiler="/bin/false")
    assert failure.value.key == "CC"
