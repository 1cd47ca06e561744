"""verify for MIMO plants (toolchain.mimo.verification): the generated C and Python against the CasADi MIMO law, input
by input; the float rounding model at m = 1 against the single-input one; the command line's JSON."""
from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest

from conftest import ROOT, paper_design
from test_mimo_simulate import channel_of, mimo_design, mimo_text
from toolchain import api
from toolchain.analysis import analyze
from toolchain.cli import main
from toolchain.mimo.simulation import simulate_mimo
from toolchain.mimo.verification import mimo_float_tolerance, mimo_law_linearization, verify_mimo
from toolchain.reference import law_linearization
from toolchain.simulation import CONTRACT_KEYS, simulate
from toolchain.spec import load_plant
from toolchain.tolerances import DOUBLE_RELATIVE_TOLERANCE
from toolchain.verification import float_tolerance, verify

GCC = shutil.which("gcc") or shutil.which("cc")
needs_gcc = pytest.mark.skipif(GCC is None, reason="no C compiler")


@pytest.fixture(scope="module")
def paper_runs():
    """The paper's plant over 2 s: the single-input run and the MIMO run of its m = 1 design, both float."""
    plant = load_plant(ROOT / "plants" / "third_order.yaml")
    plant = dataclasses.replace(plant, simulation=dataclasses.replace(plant.simulation, duration=2.0,
                                                                      integrator="cvodes"))
    siso = paper_design(precision="float")
    design = dataclasses.replace(mimo_design([channel_of(siso, "y")], np.array([[siso.b_hat]]),
                                             d=siso.tdc_delay_samples), precision="float", inputs=("u",))
    return siso, simulate(plant, siso, "tdo"), design, simulate_mimo(plant, design, "tdo")


def test_one_output_runs_as_the_single_input_loop(paper_runs):
    """simulate_mimo of a single-input plant with its m = 1 design is simulate's run (both per-sample CVODES)."""
    _, single, _, mimo = paper_runs
    assert mimo.samples == single.samples == 2000
    np.testing.assert_allclose(mimo.u[:, 0], single.u, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(mimo.y[:, 0], single.y, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(mimo.derivative_estimates, single.derivative_estimates, rtol=1e-9, atol=1e-9)
    assert mimo.tracking_rms == pytest.approx(single.tracking_rms, rel=1e-9)


def test_law_linearization_of_one_output_is_the_single_input_one(paper_runs):
    siso, _, design, _ = paper_runs
    for mine, theirs in zip(mimo_law_linearization(design), law_linearization(siso)):
        np.testing.assert_array_equal(mine, theirs)


@pytest.mark.parametrize("u0", [0.0, 50.0])
def test_float_model_of_one_output_is_the_single_input_model(paper_runs, u0):
    """m = 1: the same roundings, magnitudes, noise gains and sigma as verify.float_tolerance, also where the delay
    lines start holding u0 != 0 (the bumpless start; both models once differed there)."""
    siso, single, design, mimo = paper_runs
    single, mimo = dataclasses.replace(single, start_input=u0), dataclasses.replace(mimo, start_input=(u0,))
    theirs, (mine,) = float_tolerance(siso, single), mimo_float_tolerance(design, mimo)
    assert theirs.magnitudes["u"] >= u0
    assert mine.roundings == theirs.roundings == siso.relative_degree + 7
    assert list(mine.magnitudes.values()) == pytest.approx(list(theirs.magnitudes.values()), rel=1e-9)
    assert list(mine.noise_gains.values()) == pytest.approx(list(theirs.noise_gains.values()), rel=1e-12)
    assert mine.sigma == pytest.approx(theirs.sigma, rel=1e-9)


# ---------------------------------------------------------------- the generated code against the reference

ARM = ROOT / "plants" / "two_link_arm.yaml"


@pytest.fixture(scope="module")
def two_masses_file(tmp_path_factory):
    """The decoupled two-mass plant of test_mimo_simulate (diagonal B_hat, saturating), with measurement noise."""
    path = tmp_path_factory.mktemp("two_masses") / "two_masses.yaml"
    path.write_text(mimo_text(0.002))
    return path


@needs_gcc
def test_verify_compares_every_input_of_the_arm():
    """The arm over its 2 s run (both joints step, the shoulder saturates): the generated C and Python within
    1e-9 of the largest |u_ref| on each input; the JSON has the contract's keys and one entry per input."""
    plant = load_plant(ARM)
    result = verify(plant, analyze(plant))
    assert result.passed and not result.errors
    assert result.samples == 2000 and [c.input for c in result.channels] == ["tau1", "tau2"]
    for channel in result.channels:
        assert channel.max_abs_u > 1.0
        assert channel.max_abs_u_error_c <= channel.tolerance_c == DOUBLE_RELATIVE_TOLERANCE * result.max_abs_u
        assert channel.max_abs_u_error_python <= channel.tolerance_python
    summary = result.to_json()
    assert set(("passed", "max_abs_u_error_c", "max_abs_u_error_python", "samples")) <= set(summary)
    assert summary["max_abs_u_error_c"] == max(c["max_abs_u_error_c"] for c in summary["channels"])


@needs_gcc
def test_float_build_stays_within_each_inputs_rounding_model():
    """The arm in float: the C differs from the double reference (it runs in float) and stays within each input's
    model, which is not vacuous (within a factor 100 of what is measured)."""
    plant = load_plant(ARM)
    plant = dataclasses.replace(plant, design=dataclasses.replace(plant.design, precision="float"))
    result = verify(plant, analyze(plant))
    assert result.passed
    for channel in result.channels:
        assert 0 < channel.max_abs_u_error_c <= channel.tolerance_c < 100 * channel.max_abs_u_error_c
        assert channel.float_bound.roundings == 2 + 2 + 6
    assert "float_model" in result.to_json()["channels"][1]


@needs_gcc
def test_a_wrong_constant_of_one_channel_fails_that_input_only(two_masses_file, tmp_path):
    """B_hat diagonal: the channels of the law are independent, so output y2's alpha changed in the C shows in
    u2 of the C only; the Python (unchanged) and u1 pass."""
    plant = load_plant(two_masses_file)
    analysis = analyze(plant)
    api.generate(plant, force=True, analysis=analysis).write(tmp_path / "code")
    source = tmp_path / "code" / "two_masses.c"
    text = source.read_text()
    assert text.count("#define TWO_MASSES_Y2_ALPHA 0.9 ") == 1
    source.write_text(text.replace("#define TWO_MASSES_Y2_ALPHA 0.9 ", "#define TWO_MASSES_Y2_ALPHA 0.91 "))
    result = verify_mimo(plant, analysis, tmp_path / "code")
    first, second = result.channels
    assert not result.passed and first.passed and not second.passed
    assert second.max_abs_u_error_c > 1e3 * second.tolerance_c
    assert second.max_abs_u_error_python <= second.tolerance_python


@needs_gcc
@pytest.mark.parametrize("implementation", ["c", "python"])
def test_arm_tracks_a_step_of_both_joints_with_the_generated_code_in_the_loop(implementation):
    """The arm's run (0.5 kg payload in the simulated plant, not in the design) with the generated code in the loop:
    each joint within 2 % of its step of the reference model (measured: rms 8.6e-4 and 1.6e-3 rad), settled, and
    the same run as the reference law's."""
    plant = load_plant(ARM)
    analysis = analyze(plant)
    code = api.simulate(plant, implementation=implementation, analysis=analysis)
    reference = api.simulate(plant, analysis=analysis)
    assert code.settled and not code.diverged and code.samples == 2000
    steps = (0.5, 1.0 - np.pi / 2)
    for i, step in enumerate(steps):
        assert code.tracking_max_per_output[i] < 0.02 * abs(step)
        assert abs(code.final_output[i] - plant.simulation.reference_value[i]) < 0.01 * abs(step)
    np.testing.assert_allclose(code.u, reference.u, rtol=0, atol=1e-9 * np.max(np.abs(reference.u)))
    assert code.to_json()["implementation"] == implementation


# ---------------------------------------------------------------- the command line

def test_cli_simulate_json_of_a_mimo_plant(two_masses_file, tmp_path, capsys):
    args = ["simulate", str(two_masses_file), "--json"]
    assert main(args) == 0
    nominal = json.loads(capsys.readouterr().out)
    assert set(CONTRACT_KEYS) | {"tracking_rms_per_output", "implementation", "plant_parameters"} <= set(nominal)
    assert nominal["tracking_rms"] == max(nominal["tracking_rms_per_output"])
    assert len(nominal["final_output"]) == len(nominal["max_abs_input"]) == 2
    table, figure = tmp_path / "run.csv", tmp_path / "run.png"
    assert main([*args, "--plant-param", "m1=2.6", "--csv", str(table), "--plot", str(figure)]) == 0
    heavier = json.loads(capsys.readouterr().out)
    assert heavier["plant_parameters"] == {"m1": 2.6}
    assert heavier["tracking_rms_per_output"][0] != nominal["tracking_rms_per_output"][0]
    assert heavier["tracking_rms_per_output"][1] == nominal["tracking_rms_per_output"][1]   # channel 2 has no m1
    assert table.read_text().startswith("t,r_y1,y1,y1_measured,y1_m,r_y2,") and figure.stat().st_size > 0
    assert main(["simulate", str(two_masses_file)]) == 0
    text = capsys.readouterr().out
    assert "y1: tracking y1 - y1_m rms" in text and "y2: tracking" in text


def test_cli_simulate_of_a_mimo_plant_refuses_an_unknown_plant_param(two_masses_file, capsys):
    assert main(["simulate", str(two_masses_file), "--plant-param", "m3=1"]) == 2
    assert "parameters: cannot override unknown parameter 'm3'" in capsys.readouterr().err


@needs_gcc
def test_cli_verify_json_of_a_mimo_plant(two_masses_file, capsys):
    assert main(["verify", str(two_masses_file), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["passed"] and summary["samples"] == 400
    assert [c["input"] for c in summary["channels"]] == ["u1", "u2"]
    assert all(c["passed"] and c["max_abs_u_error_c"] <= c["tolerance_c"] for c in summary["channels"])
    assert main(["verify", str(two_masses_file)]) == 0
    assert "u2: largest |u_ref|" in capsys.readouterr().out
