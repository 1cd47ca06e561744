"""iol-gen sweep (toolchain/sweeps.py): draws from (seed, run) only, the same numbers on every engine,
the worst run reproduced by simulate, the statistics, the command line and its errors."""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

import toolchain
from toolchain.api import EXAMPLE_PLANT
from toolchain.cli import main
from toolchain.errors import PlantError
from toolchain.sweeps import ParameterRange, parse_range, run_draws, run_sweep, sweep_job
from toolchain.pipeline import design_for
from toolchain.analysis import analyze

REPRODUCED = 1e-9            # relative: simulate's y_m and the loop's differ in the last bits (docs/sweep.md)
NOISY = {**EXAMPLE_PLANT, "simulation": {**EXAMPLE_PLANT["simulation"], "duration": 0.5,
                                         "noise": {"kind": "uniform", "amplitude": 0.002, "seed": 0}}}


@pytest.fixture(scope="module")
def spring():
    plant = toolchain.plant_from_dict(NOISY)
    return plant, design_for(plant, analyze(plant), force=True)


def job_of(spring, runs=40, seed=5):
    plant, design = spring
    return sweep_job(plant, design, runs, [ParameterRange("m", 1.0, 3.0), ParameterRange("k", 0.5, 1.5)], seed)


def test_draws_depend_on_the_seed_and_the_run_only(spring):
    small, large = job_of(spring, runs=3), job_of(spring, runs=300)
    assert [run_draws(small, i) for i in range(3)] == [run_draws(large, i) for i in range(3)]
    assert run_draws(small, 0) != run_draws(small, 1)
    assert run_draws(job_of(spring, seed=6), 0) != run_draws(small, 0)
    draws = [run_draws(large, i)[0] for i in range(300)]
    m, k = (np.array([draw[name] for draw in draws]) for name in ("m", "k"))
    assert np.all((m >= 1.0) & (m <= 3.0)) and np.all((k >= 0.5) & (k <= 1.5))
    assert np.ptp(m) > 1.9 and np.ptp(k) > 0.95                    # spread over the ranges


def fields(result):
    return [result.parameters, result.noise_seeds, result.tracking_rms, result.tracking_max, result.diverged,
            result.samples, result.settled, result.saturated_fraction, result.max_abs_input, result.envelope]


def test_the_same_numbers_on_one_process_two_processes_and_dask(spring):
    """Chunks of 64 runs: 70 runs are two chunks, on one process, on two, and on a Dask LocalCluster."""
    from distributed import LocalCluster
    job = job_of(spring, runs=70)
    alone = run_sweep(job, workers=1)
    pool = run_sweep(job, workers=2)
    with LocalCluster(n_workers=2, processes=False, threads_per_worker=1, dashboard_address=None) as cluster:
        dask = run_sweep(job, scheduler=cluster.scheduler_address)
    assert (alone.engine, pool.engine, dask.engine[:4]) == ("in-process", "processes (2)", "dask")
    for a, b, c in zip(fields(alone), fields(pool), fields(dask)):
        assert np.array_equal(a, b, equal_nan=True) and np.array_equal(a, c, equal_nan=True)


def test_the_worst_run_is_what_simulate_gives(spring):
    result = run_sweep(job_of(spring), workers=1)
    worst = result.worst
    assert result.tracking_rms[worst] == np.max(result.tracking_rms) and not result.diverged.any()
    again = toolchain.api.simulate_worst(result)
    assert again.plant_parameters == result.worst_parameters()
    assert abs(again.tracking_rms - result.tracking_rms[worst]) <= REPRODUCED * result.tracking_rms[worst]
    assert again.samples == result.samples[worst] and again.settled == result.settled[worst]
    # the envelope holds every run, the worst too
    assert np.all(result.envelope[0, 0] <= again.y + 1e-12) and np.all(again.y <= result.envelope[0, 1] + 1e-12)
    summary = result.to_json()
    assert summary["worst"]["tracking_rms"] == result.tracking_rms[worst]
    assert f"--noise-seed {summary['worst']['noise_seed']}" in summary["worst"]["command"]
    rms = result.tracking_rms
    assert summary["tracking_rms"] == {"median": float(np.median(rms)), "p95": float(np.percentile(rms, 95)),
                                       "max": float(np.max(rms))}


def test_diverged_runs_count_and_the_worst_is_the_first_to_blow_up():
    """b_hat far too small: the loop blows up faster the lighter the mass (a larger b = 1/m)."""
    plant = toolchain.with_values(toolchain.plant_from_dict(EXAMPLE_PLANT), tdc_b_hat=0.05, duration=1.0)
    result = toolchain.api.sweep(plant, runs=16, parameters={"m": (1.0, 3.0)}, workers=1)
    summary = result.to_json()
    assert summary["diverged"] == int(result.diverged.sum()) > 0
    assert summary["tracking_rms"]["max"] is None            # inf: a diverged run
    worst = result.worst
    assert result.diverged[worst] and result.samples[worst] == result.samples[result.diverged].min()


@pytest.fixture
def spring_file(tmp_path):
    path = tmp_path / "spring.yaml"
    path.write_text(json.dumps(NOISY))
    return path


def test_cli_sweep_json_and_plot(tmp_path, spring_file, capsys):
    path = spring_file
    plot = tmp_path / "sweep.png"
    assert main(["sweep", str(path), "--runs", "16", "--param", "m=1:3", "--workers", "1", "--json",
                 "--plot", str(plot)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert {"runs", "diverged", "tracking_rms", "worst"} <= set(summary) and summary["runs"] == 16
    assert set(summary["tracking_rms"]) == {"median", "p95", "max"}
    assert set(summary["worst"]["parameters"]) == {"m"}
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the worst run again, through the command line, as the summary says
    words = summary["worst"]["command"].split()[2:]
    assert main(["simulate", *words, "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert abs(again["tracking_rms"] - summary["worst"]["tracking_rms"]) <= REPRODUCED * again["tracking_rms"]


@pytest.mark.parametrize("arguments, message", [
    (["--runs", "4", "--param", "mass=1:2"], "--param: unknown parameter 'mass'"),
    (["--runs", "4", "--param", "m=2:2"], "--param: m=2.0:2.0 is an empty range"),
    (["--runs", "4", "--param", "m=3:1"], "--param: m=3.0:1.0 is an inverted range"),
    (["--runs", "4", "--param", "m=1:2", "--param", "m=2:3"], "--param: m is given twice"),
])
def test_bad_sweep_arguments_are_one_line_errors(spring_file, capsys, arguments, message):
    assert main(["sweep", str(spring_file), *arguments]) == 2
    error = capsys.readouterr().err
    assert message in error and error.count("\n") == 1 and "Traceback" not in error


@pytest.mark.parametrize("arguments, message", [
    (["--runs", "0"], "--runs: must be a whole number >= 1"),
    (["--runs", "4", "--param", "m"], "expected NAME=LOW:HIGH"),
    (["--runs", "4", "--param", "m=a:2"], "'a' in 'm=a:2' is not a number"),
    (["--runs", "4", "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], "not allowed with argument"),
])
def test_bad_sweep_options_are_usage_errors(spring_file, capsys, arguments, message):
    with pytest.raises(SystemExit) as exit_:
        main(["sweep", str(spring_file), *arguments])
    assert exit_.value.code == 2 and message in capsys.readouterr().err


def test_a_cvodes_plant_is_refused_with_the_key(spring):
    plant = toolchain.with_values(spring[0], integrator="cvodes")
    with pytest.raises(PlantError) as failure:
        sweep_job(plant, spring[1], 4, [])
    assert failure.value.key == "simulation.integrator" and "integrator: rk4" in str(failure.value)


def test_parse_range():
    assert parse_range(" Ps = 4e5:7e5") == ParameterRange("Ps", 4e5, 7e5)
    with pytest.raises(ValueError, match="not a finite number"):
        parse_range("m=1:inf")


# ---------------------------------------------------------------- MIMO plants

ARM = Path(__file__).resolve().parent.parent / "plants" / "two_link_arm.yaml"


@pytest.fixture(scope="module")
def arm():
    """The two-link arm's file for 0.6 s (its shoulder step), with noise on both joint angles."""
    data = yaml.safe_load(ARM.read_text())
    data["simulation"] = {**data["simulation"], "duration": 0.6,
                          "noise": {"kind": "uniform", "amplitude": 1e-4, "seed": 0}}
    plant = toolchain.plant_from_dict(data, file="two_link_arm.yaml")
    return data, plant, design_for(plant, analyze(plant), force=True)


def arm_job(arm, runs=70):
    _, plant, design = arm
    return sweep_job(plant, design, runs, [ParameterRange("m2", 1.0, 2.0), ParameterRange("I2", 0.0075, 0.02)], 3)


def test_a_mimo_sweep_gives_the_same_numbers_on_one_process_two_processes_and_dask(arm):
    from distributed import LocalCluster
    job = arm_job(arm)
    alone = run_sweep(job, workers=1)
    pool = run_sweep(job, workers=2)
    with LocalCluster(n_workers=2, processes=False, threads_per_worker=1, dashboard_address=None) as cluster:
        dask = run_sweep(job, scheduler=cluster.scheduler_address)
    assert alone.envelope.shape == (3, 2, 600, 2) and len(set(alone.tracking_rms)) == 70
    for a, b, c in zip(fields(alone), fields(pool), fields(dask)):
        assert np.array_equal(a, b, equal_nan=True) and np.array_equal(a, c, equal_nan=True)


def test_the_worst_run_of_a_mimo_sweep_is_what_simulate_gives(arm):
    """The run's tracking rms is the largest over the joints, as simulate's; noise on joint i seeded seed + i."""
    result = run_sweep(arm_job(arm, runs=16), workers=1)
    worst = result.worst
    assert not result.diverged.any() and result.tracking_rms[worst] == np.max(result.tracking_rms)
    again = toolchain.api.simulate_worst(result)
    assert again.tracking_rms == max(again.tracking_rms_per_output)
    assert abs(again.tracking_rms - result.tracking_rms[worst]) <= REPRODUCED * result.tracking_rms[worst]
    assert abs(again.tracking_max - result.tracking_max[worst]) <= REPRODUCED * result.tracking_max[worst]
    assert again.samples == result.samples[worst] and again.settled == result.settled[worst]
    assert result.max_abs_input[worst] == max(again.max_abs_input)
    assert result.saturated_fraction[worst] == again.saturated_fraction
    for i in range(2):                   # the envelope holds every run, the worst too, output by output
        assert np.all(result.envelope[0, 0, :, i] <= again.y[:, i] + 1e-12)
        assert np.all(again.y[:, i] <= result.envelope[0, 1, :, i] + 1e-12)
        assert np.all(result.envelope[2, 0, :, i] <= again.u[:, i])
        assert np.all(again.u[:, i] <= result.envelope[2, 1, :, i])


def test_cli_sweep_of_a_mimo_plant(arm, tmp_path, capsys):
    """--json with the contract's keys, the plot with a row per output's y and error and per input, and the worst
    run again through `iol-gen simulate --plant-param ... --noise ... --noise-seed ...`."""
    path, plot = tmp_path / "arm.yaml", tmp_path / "sweep.png"
    path.write_text(json.dumps(arm[0]))
    assert main(["sweep", str(path), "--runs", "8", "--param", "m2=1:2", "--workers", "1", "--json",
                 "--plot", str(plot)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert {"runs", "diverged", "tracking_rms", "worst", "settled", "samples"} <= set(summary)
    assert summary["runs"] == 8 and summary["samples"] == 600 and set(summary["worst"]["parameters"]) == {"m2"}
    image = plot.read_bytes()
    assert image[:8] == b"\x89PNG\r\n\x1a\n"
    assert int.from_bytes(image[20:24], "big") == 2 * 750           # six rows of 2.5 in at 100 dpi (one input: three)
    words = summary["worst"]["command"].split()[2:]
    assert "--noise-seed" in words
    assert main(["simulate", *words, "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["tracking_rms"] == max(again["tracking_rms_per_output"])
    assert abs(again["tracking_rms"] - summary["worst"]["tracking_rms"]) <= REPRODUCED * again["tracking_rms"]


def test_a_mimo_sweep_near_the_double_range_warns_nothing(arm):
    """Commands of +-1e308 on the arm: the divergence bound 100 (1 + 1e308) overflows to inf and the design's
    steady-state Newton meets inf norms; both are expected there (the runs diverge or fail, as simulate's), and
    numpy printed 'RuntimeWarning: overflow' for them on stderr."""
    data = {**arm[0], "simulation": {**arm[0]["simulation"], "reference": {"kind": "step", "value": [1e308, -1e308]}}}
    plant = toolchain.plant_from_dict(data, file="two_link_arm.yaml")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        design = design_for(plant, analyze(plant), force=True)
        result = run_sweep(sweep_job(plant, design, 8, [ParameterRange("m2", 1.0, 2.0)], 3), workers=1)
    assert result.runs == 8
    assert [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)] == []


def test_plots_of_a_mimo_run_near_the_double_range(arm, tmp_path, capsys):
    """The arm started at q1 = 1e308: y_1 stays there, and matplotlib's autoscale overflowed on it (simulate --plot:
    OverflowError, sweep --plot: ValueError, exit 3). Values beyond 1e300 are left out of a figure (a gap)."""
    data = {**arm[0], "simulation": {**arm[0]["simulation"], "duration": 0.05,
                                     "initial_state": {"q1": 1e308, "q2": 0, "dq1": 0, "dq2": 0}}}
    path = tmp_path / "arm.yaml"
    path.write_text(json.dumps(data))
    assert main(["simulate", str(path), "--plot", str(tmp_path / "run.png")]) == 0
    assert main(["sweep", str(path), "--runs", "4", "--param", "m2=1:2", "--workers", "1",
                 "--plot", str(tmp_path / "sweep.png")]) == 0
    for name in ("run.png", "sweep.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "internal error" not in capsys.readouterr().err
