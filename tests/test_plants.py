"""The plants added with designs written by `iol-gen tune`: each generates without --force, its loop settles at
the command, and each shows what it was added for: the loop around the plant deciding b_hat (the motor with
a flexible shaft), a default check region clear of the coil's singularity (the levitated ball), the tube
around the ideal run against the box around it (the interacting tanks), constant expressions in number
fields (the robot joint). That their generated code matches the reference is test_verify's, every plant's."""
from __future__ import annotations

import math

import mpmath
import numpy as np
import pytest

from toolchain.api import with_values
from toolchain.pipeline import design_for, load_and_analyze
from toolchain.region import check_region
from toolchain.simulation import simulate
from toolchain.spec import parse_plant

from conftest import PLANTS
from test_loop import MOTOR_ABC, measured_growth

ADDED = ["motor_shaft", "maglev", "coupled_tanks", "robot_joint"]


@pytest.mark.parametrize("name", ADDED)
def test_the_design_passes_and_the_loop_settles_at_the_command(name):
    plant, analysis = load_and_analyze(PLANTS / f"{name}.yaml")
    design = design_for(plant, analysis)                 # raises (exit 2) where a check fails, as generate does
    checks = design.checks
    assert checks.passed and not checks.warnings and checks.margin >= 1.1
    assert checks.region_source.startswith("the states of the ideal run")
    run = simulate(plant, design)
    step = plant.simulation.reference_value - run.start_output
    assert run.settled and run.saturated_fraction == 0
    assert abs(run.final_output - plant.simulation.reference_value) <= 0.01 * abs(step)
    # what check 1 claims: b(x)/b_hat along the loop's own run stays in the range it checked
    along = analysis.b_function()(run.x) / design.b_hat
    assert checks.b_ratio_min <= along.min() and along.max() <= checks.b_ratio_max


def test_the_loop_around_the_motor_decides_which_b_hat_is_stable(tmp_path):
    """b = Kt / (Jm L) is constant, so the nominal loop y''' = b u allows b_hat from b / hi to b / lo; the loop
    around the motor with its swinging load allows less. A b_hat between the two upper ends passes the
    nominal check, fails the check on the plant, and the generated controller run against the sampled motor
    grows; the plant file's own b_hat does not."""
    plant, analysis = load_and_analyze(PLANTS / "motor_shaft.yaml")
    design = design_for(plant, analysis)
    b = float(analysis.b_function()(np.zeros((1, 5)))[0])
    (low, high), = design.checks.stable_ratio_intervals
    (gain_low, _), = design.checks.plant_loops[0].stable_gain_intervals
    nominal_top, plant_top = b / low, design.b_hat / gain_low        # the largest b_hat each loop allows
    assert plant_top < nominal_top
    b_hat = math.sqrt(plant_top * nominal_top)
    changed = with_values(plant, tdc_b_hat=b_hat)
    checks = design_for(changed, analysis, force=True).checks
    assert checks.b_margin is not None                                # y''' = b u alone: stable
    assert len(checks.failures) == 2 and all("around the plant's linearization" in f for f in checks.failures)
    assert measured_growth(changed, analysis, MOTOR_ABC, tmp_path, 40_000) > 2
    assert measured_growth(plant, analysis, MOTOR_ABC, tmp_path, 40_000) < 1e-2


def with_region(name: str, region: str) -> tuple:
    """The plant file with design.check_region given, and its analysis."""
    text = (PLANTS / f"{name}.yaml").read_text()
    anchor = "  input_limits:"
    assert text.count(anchor) == 1
    plant = parse_plant(text.replace(anchor, f"  check_region: {region}\n{anchor}"), f"plants/{name}.yaml")
    return plant, load_and_analyze(PLANTS / f"{name}.yaml")[1]


def test_the_levitated_balls_default_region_keeps_clear_of_the_coil_and_bad_boxes_are_named():
    plant, analysis = load_and_analyze(PLANTS / "maglev.yaml")
    design = design_for(plant, analysis)
    low, high = design.checks.region["x"]
    assert 0 < low < 0.008 < 0.009 < high < 0.01                      # the 8 to 9 mm step, widened
    # the default before: the operating point +- 1 in every state. b = -2 k i / (m L x^2) is 0 at i = 0 and
    # unbounded at x = 0 (which the grid's points miss here)
    old, analysis = with_region("maglev", "{x: [-0.992, 1.008], v: [-1, 1], i: [-0.2076, 1.7924]}")
    failure, = design_for(old, analysis, force=True).checks.failures
    line = old.lines["design.check_region.i"]
    assert failure.startswith("b(x) vanishes or changes sign in the check region")
    assert f"design.check_region.i = [-0.2076, 1.792] (line {line}) holds a point where b(x) = 0" in failure
    assert "check_region.x" not in failure and "check_region.v" not in failure
    # a box whose grid holds the gap 0 (its centre)
    across, analysis = with_region("maglev", "{x: [-0.016, 0.016]}")
    failure, = [f for f in design_for(across, analysis, force=True).checks.failures if "not finite" in f]
    line = across.lines["design.check_region.x"]
    assert failure.startswith("b(x) is not finite at ") and "(for example at x = 0, " in failure
    assert f"design.check_region.x = [-0.016, 0.016] (line {line}) holds a point where b(x) is singular; narrow " \
           f"design.check_region.x to a range where b(x) is finite" in failure


def test_the_interacting_tanks_need_the_tube_not_the_box_around_the_ideal_run():
    """b(x) grows without bound where the levels are equal: the box around the run holds h1 = h2, the tube
    does not."""
    plant, analysis = load_and_analyze(PLANTS / "coupled_tanks.yaml")
    design = design_for(plant, analysis)
    region = check_region(plant, design)
    tube = region.sample()
    assert (tube[:, 0] - tube[:, 1]).min() > 0.04                    # 45 mm at the closest
    (h1_low, h1_high), (h2_low, h2_high) = region.box.values()
    assert h1_low < h2_high                                          # the box holds equal levels
    assert design.checks.b_ratio_max / design.checks.b_ratio_min < 2
    box, analysis = with_region("coupled_tanks", f"{{h1: [{h1_low!r}, {h1_high!r}], h2: [{h2_low!r}, {h2_high!r}]}}")
    checks = design_for(box, analysis, force=True).checks
    assert checks.b_ratio_max / checks.b_ratio_min > 100
    assert not checks.passed and "b(x)/b_hat ranges over" in checks.failures[0]


def test_the_robot_joints_angles_are_constant_expressions():
    plant, _ = load_and_analyze(PLANTS / "robot_joint.yaml")
    assert plant.operating_point[plant.states[0]] == math.pi / 4
    with mpmath.workdps(50):                                          # the double nearest pi/3, which
        assert plant.simulation.reference_value == float(mpmath.pi / 3) != math.pi / 3   # math.pi / 3 is not
    assert plant.simulation.plant.quantization == 2 * math.pi / 16384
