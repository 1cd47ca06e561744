"""iol-gen tune (toolchain/tuning.py): the search, what it holds, the plant file it writes, its failures.

Every search here runs on a small grid (TuneOptions) or on a file that fixes most keys, so the work
is a few candidates and a few short runs. Expected values come from the construction of each test
(a b range and an interval whose margins are worked out by hand, the ITAE summed here from the
run), never from the code under test.
"""
from __future__ import annotations

import difflib
import json
import math

import numpy as np
import pytest
import yaml

import toolchain
from toolchain.api import EXAMPLE_PLANT
from toolchain.cli import main
from toolchain.errors import PlantError
from toolchain.pipeline import load_and_analyze
from toolchain.tuning import (MARGIN_GOAL, PidOptions, TuneOptions, _choose_b_hat, _top_level_chunks, changed_values,
                            read_source, tune, tune_pid, tuned_text, write_tuned)

from conftest import PLANTS

SMALL = TuneOptions(tdc_delays=(1, 2), tdo_delays=(1, 4), alphas=(0.6,), shortlist=2, max_simulations=3)

# The paper plant (plants/third_order.yaml) with its design keys left out and a 3 s run; comments in and
# around the design block, a block sequence and a flow mapping elsewhere, to see them kept.
PAPER_UNTUNED = """\
# the paper's plant, Sec. 4
name: third_order
states: [x1, x2, x3]
inputs: [u]
outputs: [y]
f: [x3 - x2**3, -x2, x1**2 - x3]
g:
  - 0
  - -1
  - 1
h: [x1]
internal_coordinates: [x2 + x3]
# the behaviour wanted; tune chooses the rest
design:   # only what the engineer chooses
  sample_time: 0.001        # Ts
  reference_model:
    coefficients: [-4, -2]  # a_m1, a_m2
    gain: 4
  # end of the design block
simulation:
  duration: 3
  reference: {kind: step, value: 1.0}   # a unit step
"""

# A mass on a nonlinear spring with an input gain that grows with p: b = (1 + 0.3 p^2) / m.
SPRING = """\
name: spring
states: [p, v]
inputs: [u]
outputs: [y]
parameters: {m: 2.0, k: 1.0}
f: [v, -k/m*p]
g: [0, (1 + 0.3*p**2)/m]
h: [p]
design:
  sample_time: 0.001
  reference_model: {poles: [-4, -5]}
  check_region: {p: [-1, 1], v: [-1, 1]}
{extra}"""
SPRING_RUN = """\
simulation:
  duration: 1.5
  reference: {kind: step, value: 0.5}
"""


@pytest.fixture(scope="module")
def paper_tuning(tmp_path_factory):
    path = tmp_path_factory.mktemp("tune") / "third_order.yaml"
    path.write_text(PAPER_UNTUNED)
    return path, tune(path, options=SMALL)


# ---------------------------------------------------------------- b_hat from the stable intervals

def test_b_hat_centres_a_scarce_margin_geometrically():
    """b in [1, 4] (a factor 4), stable for b/b_hat in (0.5, 2.5) (a factor 5): the most margin either way is
    sqrt(5 / 4), at b_hat = 2 / sqrt(0.5 * 2.5) (b's geometric mean over the interval's)."""
    b_hat, interval, margin = _choose_b_hat([(0.5, 2.5)], (1.0, 4.0), None, MARGIN_GOAL)
    assert interval == (0.5, 2.5)
    assert b_hat == pytest.approx(2 / math.sqrt(1.25), rel=5e-3)            # to 3 digits
    assert margin == pytest.approx(math.sqrt(5 / 4), rel=5e-3)


def test_b_hat_is_b_itself_where_the_margin_is_ample():
    """Stable for b/b_hat in (0.1, 10): b_hat = 2 (b / b_hat over [0.5, 2], its geometric mean 1) leaves a
    factor 5 either way, beyond the goal: b_hat is not moved off b to widen it further."""
    b_hat, interval, margin = _choose_b_hat([(0.1, 10.0)], (1.0, 4.0), None, MARGIN_GOAL)
    assert (b_hat, interval) == (2.0, (0.1, 10.0))
    assert margin == pytest.approx(5.0)


def test_b_hat_keeps_the_goal_where_b_itself_would_not():
    """Stable for b/b_hat in (0.1, 2.5), b in [1, 4]: b_hat = 2 leaves only 2.5 / 2 = 1.25 up; the goal 2
    (with 10 % to spare) puts the top of b / b_hat at 2.5 / 2.2."""
    b_hat, _, margin = _choose_b_hat([(0.1, 2.5)], (1.0, 4.0), None, MARGIN_GOAL)
    assert 4 / b_hat == pytest.approx(2.5 / 2.2, rel=5e-3)
    assert margin == pytest.approx(2.2, rel=5e-3)


def test_a_negative_b_gets_a_negative_b_hat_and_a_held_b_hat_is_kept():
    b_hat, _, margin = _choose_b_hat([(0.1, 10.0)], (-4.0, -1.0), None, MARGIN_GOAL)
    assert b_hat == -2.0 and margin == pytest.approx(5.0)
    assert _choose_b_hat([(0.1, 10.0)], (1.0, 4.0), 8.0, MARGIN_GOAL)[:2] == (8.0, (0.1, 10.0))
    assert _choose_b_hat([(0.1, 10.0)], (1.0, 4.0), -8.0, MARGIN_GOAL)[2] == 0.0      # the wrong sign: none


# ---------------------------------------------------------------- the chosen design

def test_the_chosen_design_passes_generate_without_force_and_tracks(paper_tuning, tmp_path, capsys):
    path, tuning = paper_tuning
    out = tmp_path / "tuned.yaml"
    write_tuned(tuning, out)
    assert main(["generate", str(out), "-o", str(tmp_path / "code")]) == 0        # no --force
    capsys.readouterr()
    run = toolchain.simulate(toolchain.load_plant(out))                           # what simulate runs
    best = tuning[0]
    assert not run.diverged and run.design.checks.passed
    assert run.tracking_rms == pytest.approx(best.tracking_rms, rel=1e-9)         # the run tune ranked by
    assert run.tracking_rms < 0.01 and abs(run.final_output - 1.0) < 0.01


def test_designs_come_best_first_by_tracking_among_those_that_settled(paper_tuning):
    _, tuning = paper_tuning
    kept = [d for d in tuning if d.rejected is None]
    assert kept and kept[0] is tuning[0]
    assert [d.tracking_rms for d in kept] == sorted(d.tracking_rms for d in kept)
    assert all(d.settled and d.margin >= SMALL.min_margin for d in kept)
    assert all(d.checks[0].passed for d in kept)


def test_the_best_first_search_ranks_as_checking_every_candidate(plant_file):
    """Without a simulation block the designs are the best by rank; checking only as many as the order
    needs gives the same designs as checking all of them."""
    path = plant_file(SPRING.replace("{extra}", ""))
    options = TuneOptions(tdc_delays=(1, 2, 3), tdo_delays=(1, 2), alphas=(0.4, 0.8), shortlist=4)
    lazy = tune(path, options=options)
    full = tune(path, options=TuneOptions(**{**options.__dict__, "exhaustive": True}))
    assert [d.candidate for d in lazy] == [d.candidate for d in full]
    assert len(lazy.checked) < len(full.checked)
    assert lazy.notes and "not simulated" in lazy.notes[0]


def test_the_same_file_gives_the_same_result(paper_tuning):
    path, tuning = paper_tuning
    assert tune(path, options=SMALL).to_json() == tuning.to_json()


def test_parameter_sets_must_all_pass_and_the_worst_run_counts(plant_file):
    path = plant_file(SPRING.replace("{extra}", SPRING_RUN))
    options = TuneOptions(tdc_delays=(1,), tdo_delays=(1,), alphas=(0.8,), shortlist=1, max_simulations=2,
                          parameter_sets=({"m": 2.0}, {"m": 4.0}))
    tuning = tune(path, options=options)
    best = tuning[0]
    # b = (1 + 0.3 p^2) / m over p in [-1, 1] and m in {2, 4}: [1/4, 1.3/2]
    assert tuning.b_range == pytest.approx((0.25, 0.65))
    assert len(best.checks) == 2 and len(best.runs) == 2
    assert best.tracking_rms == max(run.tracking_rms for run in best.runs)
    assert best.checks[1].b_ratio_max * best.design.b_hat == pytest.approx(1.3 / 4, rel=1e-3)


# ---------------------------------------------------------------- what the file fixes

def test_keys_the_file_gives_are_held(plant_file):
    extra = "  tdc: {delay: 0.002}\n  tdo: {alpha: 0.7}\n" + SPRING_RUN
    tuning = tune(plant_file(SPRING.replace("{extra}", extra)), options=SMALL)
    assert tuning.fixed == ("design.tdc.delay", "design.tdo.alpha")
    assert "design.tdc.b_hat" in tuning.searched and "design.tdo.poles" in tuning.searched
    assert {(d.design.tdc_delay_samples, d.design.alpha) for d in tuning} == {(2, 0.7)}


def test_free_releases_a_held_key_and_a_plant_spec_holds_everything(tmp_path):
    plant = toolchain.plant_from_dict(EXAMPLE_PLANT)
    assert read_source(plant).fixed == {"tdc.b_hat", "tdc.delay", "tdo.observer", "tdo.alpha", "tdo.delay"}
    assert read_source(plant, free=["tdo"]).fixed == {"tdc.b_hat", "tdc.delay"}
    assert read_source(plant, free=["tdo.poles", "tdc.b_hat"]).fixed == {"tdc.delay", "tdo.alpha", "tdo.delay"}
    with pytest.raises(PlantError, match="unknown key 'tdo.speed'"):
        read_source(plant, free=["tdo.speed"])


def test_the_api_holds_a_key_set_by_keyword():
    small = TuneOptions(tdc_delays=(1, 2), tdo_delays=(1,), alphas=(0.8,), shortlist=1, max_simulations=2)
    tuning = toolchain.tune(toolchain.plant_from_dict(EXAMPLE_PLANT), free=["tdc", "tdo"], options=small,
                            tdo_alpha=0.5)
    assert "design.tdo.alpha" in tuning.fixed and tuning[0].design.alpha == 0.5


# ---------------------------------------------------------------- the written file

def test_write_keeps_comments_and_every_other_key(paper_tuning, tmp_path):
    path, tuning = paper_tuning
    out = tmp_path / "tuned.yaml"
    written = write_tuned(tuning, out, name="third_order_tuned")
    assert out.read_text() == written
    old, new = PAPER_UNTUNED.splitlines(), written.splitlines()
    changed = [line for line in difflib.ndiff(old, new) if line[:1] in "+-"]
    # outside the design block (and the renamed name) every line is as it was, comments included
    assert [line for line in changed if not line[2:].startswith("  ")] == \
        ["- name: third_order", "+ name: third_order_tuned"]
    assert all(line.startswith("+ ") for line in changed[2:])                     # design lines only added
    for comment in ("# the paper's plant, Sec. 4", "design:   # only what the engineer chooses",
                    "  sample_time: 0.001        # Ts", "    coefficients: [-4, -2]  # a_m1, a_m2",
                    "  # end of the design block", "  - -1", "  reference: {kind: step, value: 1.0}   # a unit step"):
        assert comment in new
    plant, _ = load_and_analyze(out)
    best = tuning[0].design
    assert (plant.name, plant.design.tdc.b_hat, plant.design.tdo.alpha) == ("third_order_tuned", best.b_hat, best.alpha)


def test_write_changes_only_the_design_keys_it_searched():
    """Every plant file with a design block: unchanged when nothing changes; one key changed, every
    top-level key but design byte for byte as it was, and the design block re-read with the new value."""
    for path in sorted(PLANTS.glob("*.yaml")):
        text = path.read_text()
        if "\ndesign:" not in text:
            continue
        assert tuned_text(text, {}) == text, path.name
        changed = tuned_text(text, {("tdo", "alpha"): 0.25})
        old, new = _top_level_chunks(text), _top_level_chunks(changed)
        assert list(old) == list(new)
        assert all(old[key] == new[key] for key in old if key != "design"), path.name
        assert [line for line in difflib.ndiff(old["design"].splitlines(), new["design"].splitlines())
                if line[:1] in "+-"] == [f"- {line}" for line in old["design"].splitlines() if "alpha:" in line] + \
            [f"+ {line.split('alpha:')[0]}alpha: 0.25{_comment(line)}" for line in old["design"].splitlines()
             if "alpha:" in line], path.name


def _comment(line: str) -> str:
    """The end-of-line comment of a YAML line, with the spaces before it."""
    value = line.split("alpha:")[1]
    return value[len(value.split("#")[0].rstrip()):] if "#" in value else ""


def test_observer_gains_given_and_freed_become_poles(plant_file):
    text = SPRING.replace("{extra}", "  tdc: {b_hat: 0.5, delay: 0.001}\n  tdo:\n    gains: [-100, -1000]   # K\n"
                                     "    alpha: 0.8\n    delay: 0.001\n")
    written = tuned_text(text, {("tdo", "poles"): [-50, -50]})
    line = next(line for line in written.splitlines() if "poles: [-50" in line)
    assert line.startswith("    poles: [-50, -50] ") and line.endswith("# K") and "gains" not in written


def test_write_refuses_the_plant_file_itself(paper_tuning, capsys):
    path, _ = paper_tuning
    before = path.read_bytes()
    assert main(["tune", str(path), "--write", str(path)]) == 2
    assert "the output is the input" in capsys.readouterr().err
    assert path.read_bytes() == before


# ---------------------------------------------------------------- the command line

def test_json_has_the_contract_keys(plant_file, capsys):
    extra = "  tdc: {delay: 0.001}\n  tdo: {alpha: 0.8, delay: 0.001}\n" + SPRING_RUN   # 5 candidates: the poles
    path = plant_file(SPRING.replace("{extra}", extra))
    out = path.parent / "out.yaml"
    assert main(["tune", str(path), "--json", "--write", str(out)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["chosen"] == 0 and report["controller"] == "tdo"
    first = report["designs"][0]
    for key in ("design", "stable_interval", "margin", "noise_to_input", "input_noise_std", "tracking_rms", "settled"):
        assert key in first, key
    lo, hi = first["stable_interval"]
    assert 0 < lo < hi and first["margin"] >= 1.1 and first["settled"] is True
    written, _ = load_and_analyze(out)
    assert first["design"]["tdc"] == {"b_hat": written.design.tdc.b_hat, "delay": 0.001}
    assert first["design"]["tdo"]["poles"] == list(written.design.tdo.poles)


def test_the_table_says_why_the_winner_won(plant_file, capsys):
    extra = "  tdc: {delay: 0.001}\n  tdo: {alpha: 0.8, delay: 0.001}\n" + SPRING_RUN
    assert main(["tune", str(plant_file(SPRING.replace("{extra}", extra)))]) == 0
    out = capsys.readouterr().out
    assert "b_hat" in out and "stable b/b_hat" in out and "rms y-y_m" in out
    assert "chosen: #1, the smallest tracking error" in out


# ---------------------------------------------------------------- no design passes: exit 2 and why

@pytest.mark.parametrize("plant, extra, message", [
    ("ball_and_beam", None, "tune needs design.sample_time and design.reference_model"),
    ("ball_and_beam", "design: {sample_time: 0.001, reference_model: {poles: [-2, -3, -4]}}\n",
     "relative degree is not well defined"),
    ("cart_pole", "design: {sample_time: 0.001, reference_model: {poles: [-2, -3]}}\n", "non-minimum-phase"),
    ("slotine_li_state_dependent", "design: {sample_time: 0.001, reference_model: {poles: [-2, -3]},\n"
                                   "         check_region: {x1: [-1, 1]}}\n", "narrow design.check_region"),
])
def test_plants_no_design_can_pass_exit_2_with_the_reason(plant, extra, message, plant_file, capsys):
    text = (PLANTS / f"{plant}.yaml").read_text() + (extra or "")
    assert main(["tune", str(plant_file(text))]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_a_held_design_that_fails_says_what_to_relax(capsys):
    assert main(["tune", str(PLANTS / "third_order.yaml")]) == 2             # the paper's design, all held
    err = capsys.readouterr().err
    assert "no design passes" in err and "relax: search b_hat (--free tdc.b_hat)" in err
    assert "held as the file gives them" in err


def test_a_region_too_wide_for_every_design_says_narrow_it_or_sample_faster(plant_file):
    """b = 3 x2^2 + 1 over x2 in [-100, 100] varies by a factor 30001: no stable interval of the grid is that wide."""
    text = PAPER_UNTUNED.replace("  # end of the design block\n", "  check_region: {x2: [-100, 100]}\n")
    with pytest.raises(PlantError) as error:
        tune(plant_file(text), options=SMALL)
    assert error.value.key == "design"
    assert "varies by a factor 3e+04" in str(error.value)
    assert "relax: narrow design.check_region, or widen the stable interval with a faster sample time" in str(error.value)


def test_designs_that_pass_the_checks_but_not_the_run_are_not_chosen(plant_file):
    """x2 in [-10, 10]: b varies by a factor 301; designs with a stable interval that wide pass the linear
    checks, but their b_hat (166 times b(x0) = 1 for the best) leaves the run from x = 0 unsettled after 3 s."""
    text = PAPER_UNTUNED.replace("  # end of the design block\n", "  check_region: {x2: [-10, 10]}\n")
    with pytest.raises(PlantError) as error:
        tune(plant_file(text), options=SMALL)
    assert "diverged or did not settle on the simulated plant" in str(error.value)
    assert "relax: a slower reference model, a narrower design.check_region" in str(error.value)


# ---------------------------------------------------------------- the comparison PID

def test_pid_is_tuned_by_itae_and_written_for_simulate(plant_file, tmp_path):
    extra = "  tdc: {b_hat: 0.5, delay: 0.001}\n  tdo: {poles: [-100, -100], alpha: 0.8, delay: 0.001}\n" + SPRING_RUN
    path = plant_file(SPRING.replace("{extra}", extra))
    options = PidOptions(kp=(5.0, 20.0), ki=(0.0,), kd=(1.0, 4.0))
    tuning = tune_pid(path, options=options)
    assert len(tuning) == 4
    assert tuning.searched == ("design.pid.kp", "design.pid.ki", "design.pid.kd", "design.pid.cutoff")
    assert {trial.pid.cutoff for trial in tuning} == {100.0}            # the numdiff filter's (its default)
    values = [trial.itae for trial in tuning]
    assert values == sorted(values)
    best = tuning[0]
    run = best.runs[0]
    assert best.itae == pytest.approx(float(np.sum(run.t * np.abs(run.r - run.y))) * 0.001, rel=1e-12)
    out = tmp_path / "with_pid.yaml"
    write_tuned(tuning, out)
    assert changed_values(tuning) == {("pid", "kp"): best.pid.kp, ("pid", "ki"): 0, ("pid", "kd"): best.pid.kd,
                                      ("pid", "cutoff"): 100}
    run = toolchain.simulate(toolchain.load_plant(out), controller="pid")        # what simulate --controller pid runs
    assert float(np.sum(run.t * np.abs(run.r - run.y))) * 0.001 == pytest.approx(best.itae, rel=1e-12)


def test_pid_default_grid_scales_with_the_plant(plant_file):
    """kp0 = 1 / |G| at the reference model's slowest pole: for m p'' = -k p + u near rest, G = 1 / (m s^2 + k)."""
    extra = "  tdc: {b_hat: 0.5, delay: 0.001}\n  tdo: {poles: [-100, -100], alpha: 0.8, delay: 0.001}\n" + SPRING_RUN
    tuning = tune_pid(plant_file(SPRING.replace("{extra}", extra)), options=PidOptions(ki=(0.0,), kd=(0.0,)))
    s = 4j                                                   # the slowest pole of (s + 4)(s + 5)
    kp0 = abs(2.0 * s ** 2 + 1.0)
    assert sorted(t.pid.kp for t in tuning) == pytest.approx([kp0 * f for f in (0.25, 0.5, 1, 2, 4)], rel=1e-2)


def test_a_design_whose_noise_cannot_be_predicted_is_not_within_the_noise_budget(monkeypatch):
    """With input limits and measurement noise in the file, a design whose predicted std of u is NaN
    (not computable) must not pass the noise budget: NaN > budget is False, which let it through."""
    import dataclasses
    import toolchain.tuning as tune_module
    original = tune_module.make_design

    def unpredictable(*args, **kwargs):
        design = original(*args, **kwargs)
        return dataclasses.replace(design, checks=dataclasses.replace(design.checks, input_noise_std=math.nan))
    monkeypatch.setattr(tune_module, "make_design", unpredictable)
    noisy = PAPER_UNTUNED.replace("    gain: 4\n", "    gain: 4\n  input_limits: [-100, 100]\n") \
        + "  noise: {kind: uniform, amplitude: 0.001, seed: 0}\n"
    monkeypatch.undo()
    assert tune(yaml.safe_load(noisy), options=SMALL).designs       # predictable, it passes
    monkeypatch.setattr(tune_module, "make_design", unpredictable)
    with pytest.raises(PlantError, match="noise budget"):
        tune(yaml.safe_load(noisy), options=SMALL)


@pytest.mark.parametrize("controller", ["tdo", "pid"])
def test_a_mimo_plant_is_refused_at_inputs(controller, capsys):
    """tune searches single-input designs: a square MIMO plant gets one located error (exit 2), from the
    command line and from the API (file and PlantSpec alike)."""
    arm = PLANTS / "two_link_arm.yaml"
    assert main(["tune", str(arm), "--controller", controller]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ":16: inputs: tune searches single-input designs; this plant has 2 inputs" in err
    for source in (arm, toolchain.load_plant(arm)):
        with pytest.raises(PlantError) as caught:
            toolchain.tune(source, controller=controller)
        assert caught.value.key == "inputs" and caught.value.line == 16
