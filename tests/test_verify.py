"""verify: the generated C and Python against the CasADi reference law, sample by sample; and the
measurements of the paper study (make paper) that rest on the same reference."""
from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from toolchain.analysis import analyze
from toolchain.cli import main
from toolchain.design import closed_loop_matrix, zoh_integrator_chain
from toolchain.errors import PlantError
from toolchain.loop import loop_linearization, steady_state
from toolchain.metrics import measured_growth, rise_time
from toolchain.pipeline import design_for, load_and_analyze
from toolchain.reference import law_initial_state, law_linearization, law_state_layout, reference_law
from toolchain.spec import parse_plant
from toolchain.simulation import simulate
from toolchain.controllers import compile_controller, load_python_controller, write_fresh
from toolchain.tolerances import DOUBLE_RELATIVE_TOLERANCE, FLOAT_NOISE_REFUSED, FLOAT_NOISE_WARNING, noise_gains
from toolchain.verification import float_tolerance, run_controller, verify

from conftest import PLANTS, ROOT

GCC = shutil.which("gcc") or shutil.which("cc")
needs_gcc = pytest.mark.skipif(GCC is None, reason="no C compiler")
DESIGNED = sorted(p for p in PLANTS.glob("*.yaml") if "\ndesign:" in p.read_text())
CONTRACT = ("passed", "max_abs_u_error_c", "max_abs_u_error_python", "samples")


@pytest.fixture(autouse=True)
def at_the_root(monkeypatch):
    monkeypatch.chdir(ROOT)          # plant paths (and the generated headers' comments) are relative to it


# ---------------------------------------------------------------- every plant with a design

@needs_gcc
@pytest.mark.parametrize("source", ["fresh", "checked-in"])
@pytest.mark.parametrize("plant_path", DESIGNED, ids=[p.stem for p in DESIGNED])
def test_verify_passes_for_every_plant_with_a_design(plant_path, source):
    plant, analysis = load_and_analyze(plant_path.relative_to(ROOT))
    folder = None if source == "fresh" else Path("generated") / plant.name
    if not analysis.well_defined:          # the unicycle: no controller can be designed, verify refuses with the reason
        with pytest.raises(PlantError, match="decoupling matrix b\\(x\\) is singular") as refusal:
            verify(plant, analysis, folder)
        assert refusal.value.key == "h"
        return
    result = verify(plant, analysis, folder)
    assert result.passed and not result.errors, result
    assert result.samples == round(plant.simulation.duration / plant.design.sample_time)
    assert result.max_abs_u > 0
    assert result.max_abs_u_error_python <= DOUBLE_RELATIVE_TOLERANCE * result.max_abs_u
    if result.precision == "double":
        assert result.tolerance_c == DOUBLE_RELATIVE_TOLERANCE * result.max_abs_u
    else:
        # the float C really runs in float (it differs from the double reference) and stays within
        # its rounding model, which is not vacuous: within a factor 100 of what is measured
        assert 0 < result.max_abs_u_error_c <= result.tolerance_c < 100 * result.max_abs_u_error_c


@needs_gcc
def test_verify_command_prints_the_contract_and_says_when_checks_failed(capsys):
    assert main(["verify", "plants/third_order.yaml", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert all(key in out for key in CONTRACT)
    assert out["passed"] is True and out["samples"] == 10_000
    assert out["checks_passed"] is False                      # the paper's design fails its check
    assert out["max_abs_u_error_c"] <= out["tolerance_c"] == pytest.approx(1e-9 * out["max_abs_u"])
    assert main(["verify", "plants/third_order.yaml"]) == 0
    text = capsys.readouterr().out
    assert "fails its checks" in text and text.rstrip().endswith("PASSED")


# ---------------------------------------------------------------- a sequence computed by hand

HAND = """\
name: hand
states: [p, v]
inputs: [u]
outputs: [y]
f: [v, 0]
g: [0, 1]
h: [p]
design:
  sample_time: 0.1
  reference_model: {coefficients: [-1, -2], gain: 1}
  tdc: {b_hat: 2, delay: 0.2}
  tdo: {gains: [-10, -20], alpha: 0.5, delay: 0.1}
simulation:
  duration: 0.4
"""
# ERRATA.md with Ts = 0.1, a_m = (-1, -2), b_m = 1, b_hat = 2, d = 2, ds = 1, K = (-10, -20),
# alpha = 0.5, r = 1, everything 0 before k = 0; y = 0, 1, 1, 1:
# k=0: e = 0 - 0 = 0;   u = 0 + (1/2)(0 - 0 - 0 + 1) = 0.5;   w = 0.5 (0 - 0 + 2 * 0.5) + 0 = 0.5
#      zhat = (0 + 0.1 (0 + 0), 0 + 0.1 * 0.5) = (0, 0.05)
# k=1: e = 0 - 1 = -1;  u = 0 + (1/2)(-0 - 0 - 2 * 0.05 + 1) = 0.45
#      w = 0.5 (0.5 - 2 * 0.5 + 2 * 0.45) - 20 * (-1) = 0.2 + 20 = 20.2
#      zhat = (0 + 0.1 (0.05 + 10), 0.05 + 0.1 * 20.2) = (1.005, 2.07)
# k=2: e = 1.005 - 1 = 0.005;  u = u_0 + (1/2)(-w_0 - 1.005 - 2 * 2.07 + 1) = 0.5 + (1/2)(-4.645) = -1.8225
#      w = 0.5 (20.2 - 2 * 0.45 + 2 * (-1.8225)) - 20 * 0.005 = 7.8275 - 0.1 = 7.7275
#      zhat = (1.005 + 0.1 (2.07 - 0.05), 2.07 + 0.1 * 7.7275) = (1.207, 2.84275)
# k=3: e = 0.207;  u = u_1 + (1/2)(-w_1 - 1.207 - 2 * 2.84275 + 1) = 0.45 + (1/2)(-26.0925) = -12.59625
#      w = 0.5 (7.7275 + 2 * 1.8225 - 2 * 12.59625) - 20 * 0.207 = -6.91 - 4.14 = -11.05
#      zhat = (1.207 + 0.1 (2.84275 - 2.07), 2.84275 + 0.1 * (-11.05)) = (1.284275, 1.73775)
HAND_Y = [0.0, 1.0, 1.0, 1.0]
HAND_U = [0.5, 0.45, -1.8225, -12.59625]
HAND_ZHAT = [1.284275, 1.73775]


@needs_gcc
def test_reference_law_and_generated_code_agree_with_a_hand_computed_sequence(tmp_path):
    plant = parse_plant(HAND, "hand.yaml")
    design = write_fresh(plant, analyze(plant), tmp_path / "generated")
    law, layout = reference_law(design), law_state_layout(design)
    state, reference = np.zeros(layout.size), []
    for y in HAND_Y:
        u, state = law(state, y, 1.0)
        reference.append(float(u))
    np.testing.assert_allclose(reference, HAND_U, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.array(state).ravel()[layout.zhat], HAND_ZHAT, rtol=0, atol=1e-12)
    c = compile_controller(tmp_path / "generated", "hand", "double", tmp_path / "build")
    python = load_python_controller(tmp_path / "generated" / "hand.py")
    for controller in (c, python):
        np.testing.assert_allclose(run_controller(controller, HAND_Y, [1.0] * 4), HAND_U, rtol=0, atol=1e-12)


# The same law started at rest at y0 = 0.5 with u0 = 0.3 (zhat = (0.5, 0), u_{-1} = u_{-2} = 0.3, w 0):
# k=0, y = r = 0.5: e = 0;  u = 0.3 + (1/2)(-0 - 0.5 - 0 + 0.5) = 0.3;  w = 0.5 (0 - 2 * 0.3 + 2 * 0.3) = 0
#      zhat = (0.5, 0): nothing moves (bumpless)
# k=1, y = 0.5, r = 1.5: e = 0;  u = u_{-1} + (1/2)(-0 - 0.5 + 1.5) = 0.8
#      w = 0.5 (0 - 2 * 0.3 + 2 * 0.8) + 0 = 0.5;  zhat = (0.5 + 0.1 (0 + 0), 0 + 0.1 * 0.5) = (0.5, 0.05)
# k=2, y = 0.5, r = 1.5: e = 0;  u = u_0 + (1/2)(-w_0 - 0.5 - 2 * 0.05 + 1.5) = 0.3 + 0.45 = 0.75
HAND_START = (0.5, 0.3)
HAND_START_R = [0.5, 1.5, 1.5]
HAND_START_U = [0.3, 0.8, 0.75]


@needs_gcc
def test_the_start_at_rest_agrees_with_a_hand_computed_sequence(tmp_path):
    plant = parse_plant(HAND, "hand.yaml")
    design = write_fresh(plant, analyze(plant), tmp_path / "generated")
    law, state, reference = reference_law(design), law_initial_state(design, *HAND_START), []
    for r in HAND_START_R:
        u, state = law(state, HAND_START[0], r)
        reference.append(float(u))
    np.testing.assert_allclose(reference, HAND_START_U, rtol=0, atol=1e-12)
    c = compile_controller(tmp_path / "generated", "hand", "double", tmp_path / "build")
    python = load_python_controller(tmp_path / "generated" / "hand.py")
    for controller in (c, python):
        u = run_controller(controller, [HAND_START[0]] * 3, HAND_START_R, HAND_START)
        np.testing.assert_allclose(u, HAND_START_U, rtol=0, atol=1e-12)


# ---------------------------------------------------------------- corrupted generated code

def corrupted_copy(tmp_path: Path, file_name: str, old: str, new: str) -> Path:
    folder = tmp_path / "third_order"
    shutil.copytree(ROOT / "generated" / "third_order", folder)
    path = folder / file_name
    text = path.read_text()
    assert text.count(old) == 1
    path.write_text(text.replace(old, new))
    return folder


@needs_gcc
def test_a_changed_constant_in_the_c_makes_verify_fail(tmp_path, capsys):
    folder = corrupted_copy(tmp_path, "third_order.c", "#define THIRD_ORDER_K_1 (-100.0)",
                            "#define THIRD_ORDER_K_1 (-100.01)")
    assert main(["verify", "plants/third_order.yaml", "--generated", str(folder), "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["passed"] is False and out["errors"] == []
    assert out["max_abs_u_error_c"] > out["tolerance_c"]
    assert out["max_abs_u_error_python"] <= out["tolerance_python"]     # the Python is untouched
    assert out["generated"] == folder.as_posix()


@needs_gcc
def test_a_changed_constant_in_the_python_makes_verify_fail(tmp_path, capsys):
    folder = corrupted_copy(tmp_path, "third_order.py", "ALPHA = 0.8 ", "ALPHA = 0.8001 ")
    assert main(["verify", "plants/third_order.yaml", "--generated", str(folder), "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["passed"] is False
    assert out["max_abs_u_error_c"] <= out["tolerance_c"] < out["max_abs_u_error_python"]


@needs_gcc
@pytest.mark.parametrize("file_name, old, new, what", [
    ("third_order.c", "return u;", "return u", "C: the C does not compile"),
    ("third_order.py", "class Controller:", "class Controller(:", "Python: the generated Python fails to load"),
])
def test_code_that_does_not_build_is_a_failed_verification(tmp_path, capsys, file_name, old, new, what):
    folder = corrupted_copy(tmp_path, file_name, old, new)
    assert main(["verify", "plants/third_order.yaml", "--generated", str(folder), "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["passed"] is False and len(out["errors"]) == 1 and out["errors"][0].startswith(what)
    key = "max_abs_u_error_c" if file_name.endswith(".c") else "max_abs_u_error_python"
    assert out[key] is None


def test_a_missing_generated_file_is_a_located_error(tmp_path, capsys):
    assert main(["verify", "plants/third_order.yaml", "--generated", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "plants/third_order.yaml: --generated:" in err[0] and "third_order.h" in err[0]


# ---------------------------------------------------------------- the float model's pieces

def test_noise_gains_of_a_first_order_lag_are_its_geometric_series():
    """x+ = 0.5 x + e, u = 2 x + 3 e: the l2 norm of (3, 2, 2 * 0.5, 2 * 0.25, ...) over N samples."""
    samples = 40
    gains = noise_gains(np.array([[0.5]]), np.array([[1.0]]), np.array([[2.0]]), np.array([3.0]), samples)
    expected = math.sqrt(9.0 + 4.0 * (1 - 0.25 ** (samples - 1)) / (1 - 0.25))
    assert gains.shape == (1,) and gains[0] == pytest.approx(expected, rel=1e-14)


@pytest.mark.parametrize("ratio", [0.25, 0.5, 1.0])
def test_law_linearization_closes_the_same_loop_as_the_design_check(ratio):
    """The Jacobians of the CasADi reference law, closed around y'' = b u under a zero-order hold, give
    the design check's hand-written closed_loop_matrix (same state order: plant, observer, u and w
    delay lines), plus the law's copy of the last applied input, which nothing reads."""
    plant, analysis = load_and_analyze("plants/third_order.yaml")
    design = design_for(plant, analysis, force=True)
    b = ratio * design.b_hat
    a, b_in, c, d = law_linearization(design)
    ad, bd = zoh_integrator_chain(design.relative_degree, design.sample_time)
    h = np.zeros((1, design.relative_degree))
    h[0, 0] = 1.0
    loop = np.block([[ad + b * np.outer(bd, d[:, :1] @ h), b * np.outer(bd, c)], [b_in[:, :1] @ h, a]])
    np.testing.assert_allclose(loop[:-1, :-1], closed_loop_matrix(design, b), rtol=0, atol=1e-12)
    assert not loop[:, -1].any()


@needs_gcc
def test_float_tolerance_grows_with_the_run():
    """The law's pole at 1 keeps rounding errors: a longer run gets a larger sigma (about sqrt(N))."""
    plant, analysis = load_and_analyze("plants/third_order.yaml")
    plant = dataclasses.replace(plant, design=dataclasses.replace(plant.design, precision="float"))
    short = verify(dataclasses.replace(plant, simulation=dataclasses.replace(plant.simulation, duration=2.5)), analysis)
    long = verify(plant, analysis)
    assert short.passed and long.passed
    assert 1.3 < long.float_bound.sigma / short.float_bound.sigma < 2.5


def test_float_model_delay_lines_start_holding_u0():
    """The runs start at rest with u0 held (NAME_init_at): before the start u_{k-d} and u_{k-ds} are u0, w is 0.
    A run whose recorded values are all 0 but that starts holding u0 = -100 has, by the equations of u_k and
    w_k, M_u = |u0| (u_{k-d} at k < d) and M_w = alpha b_hat (|u_{k-ds}| + M_u) = 2 alpha b_hat |u0|."""
    plant, analysis = load_and_analyze("plants/third_order.yaml")
    design = dataclasses.replace(design_for(plant, analysis, force=True), precision="float")
    run = simulate(dataclasses.replace(plant, simulation=dataclasses.replace(plant.simulation, duration=0.1)),
                   design, "tdo")
    zero = dataclasses.replace(run, u=np.zeros_like(run.u), r=np.zeros_like(run.r),
                               y_measured=np.zeros_like(run.y_measured),
                               derivative_estimates=np.zeros_like(run.derivative_estimates), start_input=-100.0)
    magnitudes = float_tolerance(design, zero).magnitudes
    assert magnitudes["u"] == pytest.approx(100.0, rel=1e-12)
    assert magnitudes["w"] == pytest.approx(2 * design.alpha * design.b_hat * 100.0, rel=1e-12)


# ---------------------------------------------------------------- the float rounding noise against the input range

def offset_spring(offset: float) -> str:
    """The API's spring-mass example in float with its output read as p + c: the larger the offset c,
    the larger every rounding of y (and of the observer's states), against the same input range [-10, 10]."""
    return f"""\
name: offset_spring
states: [p, v]
inputs: [u]
outputs: [y]
parameters: {{m: 2.0, k: 1.0, c: {offset}}}
f: [v, -k/m*p]
g: [0, 1/m]
h: [p + c]
design:
  sample_time: 0.001
  reference_model: {{poles: [-4, -5]}}
  tdc: {{b_hat: 1.25, delay: 0.01}}
  tdo: {{poles: [-100, -120], alpha: 0.8, delay: 0.001}}
  input_limits: [-10, 10]
  precision: float
simulation:
  duration: 2.0
  reference: {{kind: step, value: {offset + 1}}}
"""


@needs_gcc
def test_float_noise_that_is_a_sizeable_share_of_the_input_range_is_warned_of(tmp_path, capsys):
    """At c = 100 the model predicts float rounding noise of 3.55 at u, 18 % of the input range 20 (the
    float C really strays by 1.0, 5 %): verify passes, with a warning in its text and its JSON. At c = 0 it
    predicts 0.18 %: no warning."""
    for offset, warned in ((0.0, False), (100.0, True)):
        path = tmp_path / f"spring_{offset:g}.yaml"
        path.write_text(offset_spring(offset))
        plant, analysis = load_and_analyze(path)
        result = verify(plant, analysis)
        assert result.passed and result.checks_passed
        assert result.float_noise_share == pytest.approx(result.tolerance_c / 20.0, rel=1e-12)
        assert (FLOAT_NOISE_WARNING < result.float_noise_share <= FLOAT_NOISE_REFUSED) is warned
        assert bool(result.warnings) is warned
        if warned:
            assert 0.5 < result.max_abs_u_error_c < result.tolerance_c      # the noise is real, the model above it
            assert main(["verify", str(path)]) == 0
            text = capsys.readouterr().out
            assert "warning: in float the rounding noise at u is predicted at up to 3.5" in text and "18%" in text
            assert main(["verify", str(path), "--json"]) == 0
            out = json.loads(capsys.readouterr().out)
            assert out["warnings"] == list(result.warnings)
            assert out["float_model"]["share_of_input_range"] == result.float_noise_share


@needs_gcc
def test_float_noise_over_half_the_input_range_refuses_float(tmp_path, capsys):
    """At c = 400 the prediction is 14.1 at u, 70 % of the range: float is refused at design.precision, exit 2,
    before anything is compiled; in double the same plant verifies."""
    path = tmp_path / "spring.yaml"
    path.write_text(offset_spring(400.0))
    assert main(["verify", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    line = offset_spring(400.0).splitlines().index("  precision: float") + 1
    assert len(err) == 1 and err[0].startswith(f"iol-gen: error: {path}:{line}: design.precision: in float the "
                                               f"rounding noise at u is predicted at up to 14.")
    assert "70% of the input range 20" in err[0] and "use precision: double" in err[0]
    path.write_text(offset_spring(400.0).replace("precision: float", "precision: double"))
    assert main(["verify", str(path)]) == 0


@needs_gcc
def test_verify_compares_implementations_started_where_the_reference_started(tmp_path):
    """The tank's loop starts at rest at y0 = 0.5 m with the pump's outflow: the C and Python started the
    same way match the reference; the same code started from 0 (NAME_init, reset()) does not."""
    plant, analysis = load_and_analyze("plants/tank_level.yaml")
    result = verify(plant, analysis)
    assert result.passed and result.start_output == 0.5 and result.start_input > 0.4
    design = write_fresh(plant, analysis, tmp_path / "generated")
    reference = simulate(plant, design, "tdo")
    python = load_python_controller(tmp_path / "generated" / "tank_level.py")
    from_zero = run_controller(python, reference.y_measured, reference.r)
    assert np.max(np.abs(from_zero - reference.u)) > 1e3 * result.tolerance_python


# ---------------------------------------------------------------- the paper study's measurements (make paper)

def test_measured_growth_recovers_a_known_growing_oscillation():
    """A transient, then 1e-5 e^(0.3 t) sin(47 t) saturating at 0.01 (a limit cycle), sampled at 1 kHz."""
    t = np.arange(60_000) * 1e-3
    envelope = np.minimum(1e-5 * np.exp(0.3 * t), 0.01)
    error = envelope * np.sin(47.0 * t) + 0.02 * np.exp(-3.0 * t)
    growth = measured_growth(error, 1e-3)
    assert growth.growth_rate == pytest.approx(0.3, rel=0.02)
    assert growth.frequency == pytest.approx(47.0, abs=0.3)
    assert growth.final_amplitude == pytest.approx(0.01, rel=1e-3)
    assert 2 <= growth.window[0] < growth.window[1] <= 60


def test_steady_state_of_the_papers_plant_is_the_root_of_its_cubic():
    """y = 1 at rest: x3 = x2^3 (x1' = 0), u = -x2 (x2' = 0), 1 - x3 + u = 0 (x3' = 0), so
    x2^3 + x2 - 1 = 0, whose one real root numpy finds independently."""
    plant, _ = load_and_analyze("plants/third_order.yaml")
    x, u = steady_state(plant, 1.0, np.array([1.0, 0.5, 0.5]), -0.5)
    roots = np.roots([1.0, 0.0, 1.0, -1.0])
    x2 = float(roots[np.abs(roots.imag) < 1e-12].real[0])
    np.testing.assert_allclose(x, [1.0, x2, 1.0 - x2], rtol=0, atol=1e-12)
    assert u == pytest.approx(-x2, abs=1e-12)


def test_loop_linearization_of_a_double_integrator_is_the_design_checks_loop():
    """For the plant y'' = b u itself, the sampled plant's Jacobians (CVODES) and the reference law give
    the design check's exact discrete loop."""
    plant = parse_plant(HAND.replace("g: [0, 1]", "parameters: {b: 1.5}\ng: [0, b]"), "double_integrator.yaml")
    design = design_for(plant, analyze(plant), force=True)
    loop = loop_linearization(plant, design, np.array([0.3, 0.0]), 0.0)
    np.testing.assert_allclose(loop[:-1, :-1], closed_loop_matrix(design, 1.5), rtol=0, atol=1e-8)


def test_rise_time_is_where_90_percent_of_the_step_is_covered():
    t = np.arange(101) * 0.01
    assert rise_time(t, 0.2 + t, 1.2) == pytest.approx(0.9)
    assert rise_time(t, np.zeros(101), 1.0) is None
