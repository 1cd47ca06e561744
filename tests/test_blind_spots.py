"""Where a wrong answer would reach a user silently (issue 28): b(x) touching 0 in the check region, the
identically-zero test's last fallback, the thresholds of the zero-dynamics classifier and of the loop's
spectrum, and the content of the check region (not only that it is not too wide).

Each test was run against the planted bug it names (docs/benchmarks.md, mutation testing) and fails there."""
from __future__ import annotations

import math
import warnings
from itertools import product

import numpy as np
import pytest
import sympy as sp
import yaml

from toolchain.analysis import analysis_json, analyze
from toolchain.dag import Graph
from toolchain.design import (ON_CIRCLE, STABILITY_TOLERANCE, LoopSpectrum, PlantLoopCheck, SampledLoop, SampledPlant,
                              hidden_modes_on_circle, loop_spectrum, make_design, plant_loop_findings)
from toolchain.errors import PlantError
from toolchain.normal_form import classify, identically_zero
from toolchain.pipeline import design_for, load_and_analyze
from toolchain.region import (CORNER_STATES, GRID_POINTS, RANDOM_POINTS, REGION_MARGIN, RUN_STEPS, check_region,
                              ideal_run, run_steps, sample_region)
from toolchain.spec import parse_plant

from conftest import MINIMAL, PLANTS
from test_design import PAPER_PLANT

# plants/third_order.yaml's equations (PAPER_PLANT, from test_design) and design, over a given box
PAPER_DESIGN = {"sample_time": 0.001, "reference_model": {"coefficients": [-4, -2], "gain": 4},
                "tdc": {"b_hat": 4, "delay": 0.01}, "tdo": {"gains": [-100, -1000], "alpha": 0.8, "delay": 0.001},
                "precision": "double"}


def paper(check_region: dict | None = None, extra: str = "") -> object:
    design = dict(PAPER_DESIGN, **({"check_region": check_region} if check_region is not None else {}))
    return parse_plant(PAPER_PLANT + extra + yaml.safe_dump({"design": design}), "test.yaml")


def x2_squared(points: np.ndarray) -> np.ndarray:
    return points[:, 1] ** 2


# ---------------------------------------------------------------- 1. b(x) touching 0 without changing sign
# planted: region_failures' `values.min() <= 0 <= values.max()` weakened to `<` (both): the design passed.

@pytest.mark.parametrize("box", [[-0.5, 0.5], [0.0, 0.5], [-0.5, 0.0]], ids=["through 0", "from 0", "to 0"])
def test_b_that_touches_zero_without_changing_sign_is_refused(box):
    """b(x) = x2^2 is >= 0 over the box and 0 at one point of it (the centre or an end, both on the grid): the
    law divides by about 0 there. One failure at the region key, also without force."""
    plant = paper({"x2": box})
    checks = make_design(plant, 2, x2_squared, "minimum_phase", force=True).checks
    failure, = checks.failures
    assert failure.startswith("b(x) vanishes or changes sign in the check region (it ranges over [0, 0.25]): "
                              f"design.check_region.x2 = [{box[0]:.4g}, {box[1]:.4g}] "
                              f"(line {plant.lines['design.check_region.x2']}) holds a point where b(x) = 0")
    assert checks.b_ratio_min == 0.0 and checks.b_ratio_max == 0.0625
    with pytest.raises(PlantError) as caught:
        make_design(plant, 2, x2_squared, "minimum_phase")
    assert caught.value.key == "design" and "vanishes or changes sign" in caught.value.message


def test_b_that_comes_close_to_zero_but_stays_positive_is_not_called_vanishing():
    """The other side: x2 in [1e-3, 0.5] keeps b(x) = x2^2 >= 1e-6 > 0; the design fails, but as a b/b_hat range
    the loop cannot take, not as a vanishing b(x)."""
    checks = make_design(paper({"x2": [1e-3, 0.5]}), 2, x2_squared, "minimum_phase", force=True).checks
    assert checks.b_ratio_min == pytest.approx(2.5e-7, rel=1e-12)
    assert [f for f in checks.failures if "vanishes" in f] == []
    assert len(checks.failures) == 1 and checks.failures[0].startswith("b(x)/b_hat ranges over [2.5e-07, 0.0625]")


def test_a_plant_whose_b_touches_zero_in_its_region_is_refused_by_generate():
    """The same through the analysis: g = [0, x2^2] on the harmonic oscillator, b(x) = x2^2; the operating point
    x2 = 0.3 (b = 0.09 there) and the box x2 in [-0.5, 0.5] around 0."""
    text = MINIMAL.replace("g: [0, 1]", "g: [0, x2**2]") + "operating_point: {x2: 0.3}\n" + yaml.safe_dump(
        {"design": {"sample_time": 0.001, "reference_model": {"coefficients": [-4, -2], "gain": 4},
                    "tdc": {"b_hat": 0.1, "delay": 0.002}, "tdo": {"gains": [-100, -1000], "alpha": 0.8, "delay": 0.001},
                    "check_region": {"x2": [-0.5, 0.5]}}})
    plant = parse_plant(text, "touch.yaml")
    analysis = analyze(plant)
    assert analysis.relative_degree == 2 and analysis.b_at_operating_point == pytest.approx(0.09, rel=1e-12)
    with pytest.raises(PlantError) as caught:
        design_for(plant, analysis)
    assert "b(x) vanishes or changes sign in the check region (it ranges over [0, 0.25])" in caught.value.message


# ---------------------------------------------------------------- 3. the identically-zero test's last fallback
# planted: identically_zero's last line `"zero" if precise is False else "unproven"` as `"unproven" if precise
# else "zero"` (None, nothing decided, read as zero): r one too high, silently.

UNDECIDED = "asin(1 + x1**2) * (1 + x1 + x2)**64"     # not real off x1 = 0, too swollen for SymPy


def test_what_neither_double_nor_60_digits_decides_is_unproven():
    x1, x2 = sp.symbols("x1 x2", real=True)
    graph = Graph()
    node = graph.from_sympy(sp.sympify(UNDECIDED, locals={"x1": x1, "x2": x2}))
    samples = [{x1: a, x2: b} for a, b in ((0.3, 0.1), (0.7, -0.2), (-0.4, 0.5), (0.9, 0.9))]
    assert identically_zero(graph, node, samples) == "unproven"
    # decided where it can be: at x1 = 0 it is pi/2 (1 + x2)^64, nonzero
    assert identically_zero(graph, node, [{x1: 0.0, x2: 0.1}]) == "nonzero"


def test_an_undecided_input_gain_is_treated_as_nonzero_with_a_warning():
    """L_g h = g1 is the undecided expression: r = 1 (not 2, which reading it as zero gives), with the warning."""
    plant = parse_plant(MINIMAL.replace("g: [0, 1]", f"g: [{UNDECIDED}, 1]"), "undecided.yaml")
    out = analysis_json(analyze(plant))
    assert out["relative_degree"] == 1
    assert "L_g L_f^0 h looks zero at every sample point but could not be proven zero; it is treated as " \
           "nonzero" in out["warnings"]


# ---------------------------------------------------------------- 4. thresholds of the classifier and the spectrum
# planted: classify's tolerance 1e-9 * scale made 1e-6 * scale; STABILITY_TOLERANCE 1e-9 made 1e-6 in
# loop_spectrum and in hidden_modes_on_circle; the verdict's `moved_radius >= 1` made `> 1`.

@pytest.mark.parametrize("eigenvalues, expected", [
    ([-1.0, 1e-7], "non_minimum_phase"),          # the case: +1e-7 is not minimum phase
    ([-1.0, 2e-9], "non_minimum_phase"),          # just beyond the tolerance 1e-9 (scale 1)
    ([-1.0, 0.5e-9], "inconclusive"),             # within it, on either side of 0
    ([-1.0, -0.5e-9], "inconclusive"),
    ([-1.0, 0.0], "inconclusive"),
    ([-1.0, -2e-9], "minimum_phase"),
    ([-1.0, -1e-7], "minimum_phase"),
    ([complex(2e-7, 100), complex(2e-7, -100)], "non_minimum_phase"),   # scale |v| = 100: tolerance 1e-7
    ([complex(0.5e-7, 100), complex(0.5e-7, -100)], "inconclusive"),
    ([complex(-2e-7, 100), complex(-2e-7, -100)], "minimum_phase"),
    ([], "none"),
])
def test_the_zero_dynamics_classifier_at_its_threshold(eigenvalues, expected):
    assert classify(eigenvalues) == expected


def test_an_eigenvalue_of_1e_minus_7_in_the_zero_dynamics_makes_the_design_fail():
    """Through the design: the analysis' classification of +1e-7 is non-minimum-phase, a failure."""
    plant = paper({"x2": [-0.5, 0.5]})
    checks = make_design(plant, 2, lambda p: 3 * p[:, 1] ** 2 + 1, classify([-1.0, 1e-7]), force=True).checks
    assert any("non-minimum-phase" in failure for failure in checks.failures)


def diagonal_loop(eigenvalues, hidden=()) -> SampledLoop:
    """A loop whose matrix is diag(eigenvalues) at every gain, with the plant's hidden modes `hidden`."""
    n = len(eigenvalues)
    return SampledLoop(base=np.diag(np.asarray(eigenvalues, dtype=complex)), input_column=np.zeros(n),
                       input_row=np.zeros(n), noise_column=np.zeros(n), core=n, plant_order=n,
                       hidden_modes=tuple(hidden))


@pytest.mark.parametrize("mode, hidden, verdict", [
    (1.0, (1.0,), "marginal"),                               # on the circle and hidden: fixed
    (1.0 + 0.5 * STABILITY_TOLERANCE, (1.0,), "marginal"),   # within the tolerance of the hidden mode
    (1.0 - 0.5 * STABILITY_TOLERANCE, (1.0,), "marginal"),
    (1.0 + 2 * STABILITY_TOLERANCE, (1.0,), "unstable"),     # beyond it: moved, and outside the circle
    (1.0 + 1e-7, (1.0,), "unstable"),
    (1.0 - 2 * STABILITY_TOLERANCE, (1.0,), "stable"),       # beyond it, inside: a moved mode, stable
    (1.0, (), "unstable"),                                   # on the circle, not hidden
    (1.0 - 1e-12, (), "unstable"),                           # on it to the tolerance (ON_CIRCLE): not stable
    (1.0 - 0.5 * STABILITY_TOLERANCE, (), "unstable"),
    (1.0 - 2 * STABILITY_TOLERANCE, (), "stable"),           # inside, beyond the tolerance
    (-1.0, (-1.0,), "marginal"),
    (complex(0.6, 0.8), (complex(0.6, 0.8),), "marginal"),
    (complex(0.6, 0.8) * (1 + 2 * STABILITY_TOLERANCE), (complex(0.6, 0.8),), "unstable"),
])
def test_the_loop_spectrum_verdict_at_the_fixed_mode_tolerance_and_the_circle(mode, hidden, verdict):
    spectrum = loop_spectrum(diagonal_loop([0.5, mode], hidden), 1.0)
    assert spectrum.verdict == verdict
    assert spectrum.spectral_radius == max(0.5, abs(mode))
    assert len(spectrum.fixed_modes) == (verdict == "marginal")
    assert spectrum.moved_radius == (0.5 if verdict == "marginal" else max(0.5, abs(mode)))


def test_each_hidden_mode_fixes_one_eigenvalue_only():
    """A double eigenvalue at 1 with one hidden mode: one is fixed, the other is on the circle and moved."""
    assert loop_spectrum(diagonal_loop([1.0, 1.0], (1.0,)), 1.0).verdict == "unstable"
    assert loop_spectrum(diagonal_loop([1.0, 1.0], (1.0, 1.0)), 1.0).verdict == "marginal"


@pytest.mark.parametrize("radius, verdict", [(1.0, "unstable"), (1.0 + 1e-15, "unstable"), (1.0 - 1e-15, "unstable"),
                                             (ON_CIRCLE, "unstable"), (ON_CIRCLE - 1e-15, "stable"),
                                             (0.0, "stable")])
def test_the_verdict_at_the_unit_circle(radius, verdict):
    assert LoopSpectrum(radius, complex(radius), (), radius).verdict == verdict
    marginal = LoopSpectrum(1.0, complex(1.0), (complex(1.0),), radius)
    assert marginal.verdict == ("unstable" if verdict == "unstable" else "marginal")
    assert marginal.stable == (verdict != "unstable")


def sampled_plant(ad, bd, c) -> SampledPlant:
    ad = np.array(ad, dtype=float)
    return SampledPlant(ad=ad, bd=np.array(bd, dtype=float), c=np.array(c, dtype=float))


@pytest.mark.parametrize("coupling, hidden", [(0.0, True), (0.9 * math.sqrt(5) * STABILITY_TOLERANCE, True),
                                              (1.1 * math.sqrt(5) * STABILITY_TOLERANCE, False), (1e-7, False)])
def test_a_mode_on_the_circle_is_hidden_when_the_input_reaches_it_within_the_tolerance(coupling, hidden):
    """ad = diag(1, 0.5), bd = (c, s) of norm 1 (as the PBH test scales it): the smallest singular value of
    [1 I - ad, bd] = [[0, 0, c], [0, 0.5, s]] is c / sqrt(5) to first order; the mode at 1 is hidden when that is
    within STABILITY_TOLERANCE (|ad| = 1). The output sees it."""
    bd = np.array([coupling, math.sqrt(1 - coupling ** 2)])
    plant = sampled_plant([[1.0, 0.0], [0.0, 0.5]], bd, [1.0, 1.0])
    assert hidden_modes_on_circle(plant) == ((1.0 + 0j,) if hidden else ())


@pytest.mark.parametrize("offset, on_circle", [(0.5 * STABILITY_TOLERANCE, True), (2 * STABILITY_TOLERANCE, False)])
def test_only_modes_within_the_tolerance_of_the_circle_are_hidden_modes(offset, on_circle):
    """An unreachable mode at 1 - offset: hidden (fixed) only within STABILITY_TOLERANCE of the circle; further in
    it is an ordinary stable mode."""
    plant = sampled_plant([[1.0 - offset, 0.0], [0.0, 0.5]], [0.0, 1.0], [1.0, 1.0])
    assert len(hidden_modes_on_circle(plant)) == on_circle


def test_a_marginal_plant_loop_is_a_warning_and_an_unstable_one_a_failure():
    common = dict(label="operating point", state={"x": 0.0}, input=0.0, spectral_radius=1.0, frequency=0.0,
                  stable_gain_intervals=(), margin=None, noise_to_input=math.nan)
    marginal = PlantLoopCheck(verdict="marginal", fixed_modes=(complex(1.0),), moved_radius=0.5, **common)
    failures, warnings = plant_loop_findings(marginal)
    assert failures == [] and len(warnings) == 1 and "z = 1" in warnings[0]
    unstable = PlantLoopCheck(verdict="unstable", fixed_modes=(), moved_radius=1.0, **common)
    failures, warnings = plant_loop_findings(unstable)
    assert len(failures) == 1 and "is unstable: spectral radius 1" in failures[0]
    assert len(warnings) == 1 and "at the edge of its verdict: the spectral radius 1 lies within 1e-06" in warnings[0]


# ---------------------------------------------------------------- 5. the check region: its content, not only its size
# planted: _tube without its 2^n corners (spread = empty), without its 2n axis points, without x0; sample_region
# without the grid's ends (linspace over the open box), or with an even number of points per axis.

def test_the_tube_is_each_run_point_its_axis_neighbours_and_its_corners():
    """A run of three states and the operating point x0 = 0: the tube is every one of the 4 points, and each moved
    by +-w_i along each axis and to each of the 8 corners, w = REGION_MARGIN of each state's range (here 0.25)."""
    plant = paper(extra="simulation: {duration: 10, reference: {kind: step, value: 1.0}}\n")
    run = np.array([[0.0, 0.0, 0.0], [1.0, -2.0, 0.5], [2.0, -4.0, 1.0]])
    region = check_region(plant, None, run=lambda p, d: run)           # (the design only feeds the run)
    width = REGION_MARGIN * np.array([2.0, 4.0, 1.0])
    offsets = [np.zeros(3)] + [s * width[i] * np.eye(3)[i] for s in (1, -1) for i in range(3)] + \
              [np.array(corner) * width for corner in product((-1.0, 1.0), repeat=3)]
    expected = {tuple(np.round(point + offset, 12)) for point in (*run, np.zeros(3)) for offset in offsets}
    points = region.sample()
    assert len(points) == 4 * (1 + 6 + 8)
    assert {tuple(p) for p in np.round(points, 12)} == expected
    assert dict(region.box) == {"x1": (-0.5, 2.5), "x2": (-5.0, 1.0), "x3": (-0.25, 1.25)}
    moved = region.moved[:15]                      # the first run point: unmoved, one axis each, every corner
    assert moved.sum(axis=1).tolist() == [0] + [1] * 6 + [3] * 8


def test_a_tube_of_more_than_corner_states_has_seeded_random_points_in_each_box():
    """n > CORNER_STATES: 64 seeded uniform points in the box of +-w around each run point, not its 2^n corners."""
    n = CORNER_STATES + 1
    states = [f"x{i + 1}" for i in range(n)]
    text = (f"name: chain\nstates: [{', '.join(states)}]\ninputs: [u]\noutputs: [y]\n"
            f"f: [{', '.join(states[1:] + ['0'])}]\ng: [{', '.join(['0'] * (n - 1) + ['1'])}]\nh: [x1]\n"
            "simulation: {duration: 1, reference: {kind: step, value: 1.0}}\n")
    plant = parse_plant(text, "chain.yaml")
    run = np.vstack((np.zeros(n), np.arange(1.0, n + 1)))
    region = check_region(plant, None, run=lambda p, d: run)           # (the design only feeds the run)
    points = region.sample().reshape(3, 1 + 2 * n + 64, n)            # per point: itself, the axes, the random
    width = REGION_MARGIN * np.arange(1.0, n + 1)
    for row, block in zip((*run, np.zeros(n)), points):
        assert np.array_equal(block[0], row)
        random = block[1 + 2 * n:] - row
        assert np.all(np.abs(random) <= width) and np.all(random.max(axis=0) > 0.8 * width)
        assert np.all(random.min(axis=0) < -0.8 * width)


def test_a_given_box_is_sampled_at_its_corners_its_centre_and_an_odd_grid():
    """design.check_region x1 in [-1, 1], x2 in [-0.5, 0.5] (x3 held at 0): a 63 x 63 grid (odd, <= 4096 points)
    with the box's four corners and its centre on it, then the centre and RANDOM_POINTS uniform points."""
    plant = paper({"x1": [-1, 1], "x2": [-0.5, 0.5]})
    region = check_region(plant, make_design(plant, 2, lambda p: 3 * p[:, 1] ** 2 + 1, "minimum_phase",
                                             force=True))
    points = region.sample()
    per_axis = 63
    assert per_axis ** 2 <= GRID_POINTS < (per_axis + 2) ** 2
    assert len(points) == 1 + per_axis ** 2 + RANDOM_POINTS
    grid = points[1:1 + per_axis ** 2]
    assert sorted(set(grid[:, 0])) == pytest.approx(np.linspace(-1, 1, per_axis), abs=1e-15)
    assert sorted(set(grid[:, 1])) == pytest.approx(np.linspace(-0.5, 0.5, per_axis), abs=1e-15)
    rows = {tuple(p) for p in points}
    for corner in product((-1.0, 1.0), (-0.5, 0.5)):
        assert (*corner, 0.0) in rows
    assert np.array_equal(points[0], [0.0, 0.0, 0.0]) and (0.0, 0.0, 0.0) in {tuple(p) for p in grid}
    assert np.all(points[:, 2] == 0.0)
    random = points[1 + per_axis ** 2:]
    assert np.all((np.abs(random[:, 0]) <= 1) & (np.abs(random[:, 1]) <= 0.5))
    assert len({tuple(p) for p in random}) == RANDOM_POINTS


def test_the_interacting_tanks_tube_comes_to_45_mm_of_equal_levels_at_its_corner():
    """coupled_tanks: the run starts at the operating point (h1 - h2 = 76.5 mm, its closest); the tube's closest
    point is that start moved to the corner h1 - w1, h2 + w2 (w = a quarter of each level's range over the run):
    45.15 mm. Without the corners the closest would be 57.7 mm (the axis points)."""
    plant, analysis = load_and_analyze(PLANTS / "coupled_tanks.yaml")
    design = design_for(plant, analysis)
    run = ideal_run(plant, design)
    points = np.vstack((run, [plant.x0]))
    width = REGION_MARGIN * (points.max(axis=0) - points.min(axis=0))
    closest_run = float((points[:, 0] - points[:, 1]).min())
    assert closest_run == pytest.approx(plant.x0[0] - plant.x0[1], rel=1e-12)
    tube = check_region(plant, design).sample()
    gap = tube[:, 0] - tube[:, 1]
    assert gap.min() == pytest.approx(closest_run - width[0] - width[1], rel=1e-12)
    assert gap.min() == pytest.approx(0.04515, abs=1e-5)
    assert design.checks.b_ratio_min == pytest.approx(0.0870127, rel=1e-5)
    assert design.checks.b_ratio_max == pytest.approx(0.154588, rel=1e-5)


def test_the_ideal_run_follows_the_reference_model_to_rk4_precision():
    """The paper plant's ideal run (RK4 at the sample time, 1 ms, over 10 s): y = x1 and y' = x3 - x2^3 are the
    reference model's step response y'' = -4 y - 2 y' + 4 from rest, in closed form, to 1e-10 (measured 1.1e-12
    and 5.1e-12); a wrong RK4 weight or stage is first order in the step, about 1e-6 or more. The run starts
    at the initial state and has one row per step."""
    plant = paper(extra="simulation: {duration: 10, reference: {kind: step, value: 1.0}}\n")
    run = ideal_run(plant, make_design(plant, 2, lambda p: 3 * p[:, 1] ** 2 + 1, "minimum_phase", force=True))
    assert run.shape == (10_001, 3) and np.array_equal(run[0], [0.0, 0.0, 0.0])
    t = np.arange(len(run)) * 1e-3
    w = math.sqrt(3.0)
    y = 1 - np.exp(-t) * (np.cos(w * t) + np.sin(w * t) / w)
    y_dot = 4 / w * np.exp(-t) * np.sin(w * t)
    assert np.abs(run[:, 0] - y).max() < 1e-10
    assert np.abs(run[:, 2] - run[:, 1] ** 3 - y_dot).max() < 1e-10


# ---------------------------------------------------------------- survivors of make mutate (docs/benchmarks.md)

@pytest.mark.parametrize("free, per_axis", [(1, 4095), (2, 63), (3, 15), (4, 7), (5, 5), (6, 3), (7, 3), (9, 2),
                                            (12, 2)])
def test_the_grid_has_an_odd_number_of_points_per_axis_where_it_can(free, per_axis):
    """At most GRID_POINTS: the largest count per axis, made odd (so a symmetric box's centre is on the grid)
    where that leaves at least 3; 2 per axis (the box's corners) from 9 free states on. 5 free states: 5 (odd
    already, kept); 9: the 512 corners."""
    box = [(-1.0, 1.0)] * free + [(0.5, 0.5)]
    points = sample_region(box)
    assert len(points) == 1 + per_axis ** free + RANDOM_POINTS
    grid = points[1:1 + per_axis ** free]
    assert sorted(set(grid[:, 0])) == pytest.approx(np.linspace(-1, 1, per_axis), abs=1e-15)
    assert np.all(points[:, free] == 0.5)
    assert (tuple([-1.0] * free + [0.5]) in {tuple(p) for p in grid}) and (
        tuple([1.0] * free + [0.5]) in {tuple(p) for p in grid})


def test_run_steps_take_the_sample_time_or_the_duration_over_run_steps():
    """One step at least (a run shorter than a sample), the sample time up to RUN_STEPS of them, then longer."""
    simulation = lambda duration: type("Simulation", (), {"duration": duration})()
    assert run_steps(simulation(0.0004), 0.001, [[-4.0, -2.0]]) == (1, 0.001)
    assert run_steps(simulation(10.0), 0.001, [[-4.0, -2.0]]) == (10_000, 0.001)
    assert run_steps(simulation(100.0), 0.001, [[-4.0, -2.0]]) == (RUN_STEPS, 100.0 / RUN_STEPS)
    assert run_steps(simulation(100.0), 0.001, [[-4e4, -400.0]]).startswith(
        "its steps of 0.005 s are too long for the reference model's pole at 200 rad/s")


def test_without_an_ideal_run_the_box_of_the_operating_point_and_the_initial_state_is_widened():
    """No run (its reason kept in the source): the box of x0 = 0 and the initial state (1, -2, 0.5), widened by a
    quarter of each state's range (x3: of its value where only one point moves it)."""
    plant = paper(extra="simulation: {duration: 10, reference: {kind: step, value: 1.0}, "
                        "initial_state: {x1: 1, x2: -2, x3: 0.5}}\n")
    region = check_region(plant, None, run=lambda p, d: "no run here")
    assert dict(region.box) == {"x1": (-0.25, 1.25), "x2": (-2.5, 0.5), "x3": (-0.125, 0.625)}
    assert region.source == ("the box of the operating point and the initial state, widened by 25% of each "
                             "state's range or value (no ideal run: no run here)")


def test_a_box_that_overflows_is_the_operating_point_alone_without_a_warning():
    """x0 and the initial state 1e308 apart: the widened box overflows; the region is the point x0 itself, and
    numpy says nothing on stderr."""
    plant = paper(extra="operating_point: {x1: 1.0e+308}\nsimulation: {duration: 10, reference: {kind: step, "
                        "value: 1.0}, initial_state: {x1: -1.0e+308}}\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        region = check_region(plant, None, run=lambda p, d: "no run here")
    assert dict(region.box) == {"x1": (1e308, 1e308), "x2": (0.0, 0.0), "x3": (0.0, 0.0)}


@pytest.mark.parametrize("text", ["log(1 + 1e-20*x1)", "log(1 + 1e-20*x1) * (1 + x1 + x2)**64"])
def test_what_only_60_digits_resolve_is_nonzero(text):
    """Zero in double (1 + 1e-20 x1 rounds to 1), 1e-20 x1 in 60 digits: nonzero; the swollen form, which SymPy is
    not asked about, would be called zero if the 60-digit evidence were dropped."""
    x1, x2 = sp.symbols("x1 x2", real=True)
    graph = Graph()
    node = graph.from_sympy(sp.sympify(text, locals={"x1": x1, "x2": x2}))
    samples = [{x1: a, x2: b} for a, b in ((0.3, 0.1), (0.7, -0.2), (-0.4, 0.5))]
    assert identically_zero(graph, node, samples) == "nonzero"
