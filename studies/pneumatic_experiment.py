"""The pneumatic servo experiment of Lee and Chang (Sec. 5, Figs. 4-6), rerun in simulation.

The plant is plants/pneumatic_servo.yaml: an input-affine design model for the analysis, the
design checks and the generated code, and a true plant (simulation.plant: sign-dependent choked
and subsonic valve flows, valve saturation, end stops, a 0.04313 mm encoder) for the simulations.
The piston mass M is 0.5 kg nominally (Figs. 4, 5) and 1.0 kg in Fig. 6, with the designs unchanged.

What this module does, each step a function:
1. `search_tdo_designs`: `iol-gen tune`'s search (toolchain.tune) with the experiment's grid over the
   TDC delay d, the TDO delay ds, a triple observer pole and alpha, and its criteria: the checks of
   generate at both masses, a margin of 1.4 either way, the encoder's quantisation noise at the valve
   small; the shortlist is simulated on the true plant at both masses and the best tracking wins.
2. `tune_comparison_pid`: toolchain.tune_pid over the experiment's kp, ki, kd: the smallest ITAE of the
   simulated step at 0.5 kg.
3. `tune_numdiff`: the exact discrete loop of TDC with numerical differentiation (which the
   design check does not cover), and its b_hat chosen by the simulated tracking at 0.5 kg.
4. `run_experiment`: the three controllers at both masses, measured with toolchain.metrics.
5. `experiment_files`: the Fig. 4, 5, 6 analogs and the section of results/README.md
   (templates/pneumatic.md.jinja, fed by `report_numbers`).

Standalone, from the repository: python -m studies.pneumatic_experiment FOLDER (FOLDER/README.md holds
this section alone; `make paper` writes it into results/ with the paper study).
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import casadi as ca
import numpy as np

from toolchain.analysis import Analysis
from toolchain.design import Design, DesignChecks, make_design, zoh_integrator_chain
from toolchain.loop import plant_linearization
from toolchain.metrics import FINAL_WINDOW, RISE_BAND, SETTLING_BAND, StepMetrics, step_metrics
from toolchain.pipeline import design_for, load_and_analyze
from toolchain.plant_model import output_function, plant_function
from toolchain.simulation import SimulationResult, simulate
from toolchain.spec import PlantSpec
from toolchain.tuning import (B_HAT_DIGITS, MARGIN_GOAL, PidOptions, PidTuning, TunedDesign, TuneOptions, Tuning,
                            b_function_at, tune, tune_pid, with_parameters)

from .report import PLANTS, figure_axes, png, relative, render, write_results

PLANT = PLANTS / "pneumatic_servo.yaml"
MASS = "M"                                   # the piston-mass parameter
MASSES = (0.5, 1.0)                          # [kg]: Figs. 4-5, Fig. 6

# 1. the TDO design search: toolchain.tune with the experiment's grid and criteria
TDC_DELAYS = (1, 2)                          # d = L / Ts
TDO_DELAYS = (1, 2, 4, 6, 8, 10, 12)         # ds = L* / Ts
OBSERVER_POLES = (-600.0, -800.0, -1000.0, -1200.0, -1400.0)   # a triple real pole [rad/s]
ALPHAS = (0.1, 0.2, 0.3, 0.4, 0.8)
MIN_MARGIN = 1.4          # b may leave the design model's range by this factor either way (the true
                          # plant's subsonic flows make b smaller than the design model's)
MAX_INPUT_NOISE = 0.15    # predicted std of u from the encoder's quantisation: 1/7 of the valve's half
                          # range, so noise alone does not saturate it
SHORTLIST = 6             # accepted designs (largest margin first) simulated on the true plant
PAPER_DESIGN = (1, 1, 0.8)    # d, ds, alpha of the paper's own TDC + TDO (reported for comparison)

# 2. PID tuning (derivative filter: the numerical-differentiation cutoff)
PID_KP = (8.0, 16.0, 32.0, 64.0)             # [1/m]
PID_KI = (0.0, 4.0)                          # [1/(m s)]
PID_KD = (0.0, 0.05, 0.1, 0.2)               # [s/m]
PID_SHOWN = 5                                # the best trials in the report

# 3. numerical differentiation
NUMDIFF_B_HAT_FACTORS = (1.0, 2.0, 4.0, 8.0, 16.0)   # times the TDO design's b_hat
RATIO_SCAN = (1e-4, 4.0, 400)                         # b/b_hat scanned for the numdiff loop
CUTOFF_SWEEP = (200.0, 400.0, 1000.0, 3000.0)         # [rad/s] the same loop with faster filters

# 4. the comparison (the step metrics are toolchain.metrics')
REST_WINDOW = 0.5                            # [s] "at rest": the last 0.5 s, for estimate noise
LITTLE_FASTER = 1.5                          # "PID a little faster": TDO rise time / PID rise time in (1, 1.5]
BARELY_CHANGED = 0.25                        # "barely changed": rms error (and settling time) within 25 %
CALM_OVERSHOOT = 0.01                        # "little oscillation": overshoot at most 1 % of the step


# ---------------------------------------------------------------- 1. the TDO design search

@dataclass(frozen=True)
class TdoSearch:
    tuning: Tuning                               # toolchain.tune over the grid, at both masses
    widest: TunedDesign                          # the largest margin of the designs that pass the checks,
    widest_run: SimulationResult                 # ... whatever their noise, simulated at MASSES[0]
    seconds: float

    @property
    def pick(self) -> TunedDesign:
        return self.tuning[0]


def mass_sets() -> tuple[dict[str, float], ...]:
    return tuple({MASS: mass} for mass in MASSES)


def search_options(plant: PlantSpec) -> TuneOptions:
    """The experiment's grid and criteria; every design must pass at both masses."""
    low, high = plant.design.input_limits
    return TuneOptions(tdc_delays=TDC_DELAYS, tdo_delays=TDO_DELAYS, observer_poles=OBSERVER_POLES, alphas=ALPHAS,
                       min_margin=MIN_MARGIN, noise_budget=MAX_INPUT_NOISE / (high - low), shortlist=SHORTLIST,
                       max_simulations=SHORTLIST, exhaustive=True, parameter_sets=mass_sets())


def checks_at_masses(plant: PlantSpec, analysis: Analysis, design: Design) -> dict[float, DesignChecks]:
    """The checks of `design` (those of generate: the nominal loop and the loops around the plant) with the
    design model at each mass of MASSES."""
    classification = analysis.zero_dynamics.classification if analysis.zero_dynamics else "none"
    checks = {}
    for mass in MASSES:
        at_mass = with_parameters(plant, {MASS: mass})
        checks[mass] = make_design(at_mass, design.relative_degree, b_function_at(at_mass, analysis), classification,
                                   force=True, linearize=lambda unchecked, p=at_mass: plant_linearization(p, unchecked)
                                   ).checks
    return checks


def search_tdo_designs(plant: PlantSpec, analysis: Analysis,
                       log: Callable[[str], None] = lambda text: None) -> TdoSearch:
    """toolchain.tune over TDC_DELAYS x TDO_DELAYS x OBSERVER_POLES x ALPHAS, tdc and tdo searched."""
    start = time.monotonic()
    log(f"TDO design search (toolchain.tune): {len(TDC_DELAYS) * len(TDO_DELAYS) * len(OBSERVER_POLES) * len(ALPHAS)} "
        f"candidates at {len(MASSES)} masses")
    tuning = tune(plant, free=("tdc", "tdo"), options=search_options(plant), analysis=analysis)
    widest = max((t for t in tuning.checked if all(c.passed for c in t.checks)), key=lambda t: t.margin)
    log("simulating the largest margin of the grid")
    widest_run = simulate(widest.plant, widest.design, "tdo", parameter_overrides={MASS: MASSES[0]})
    return TdoSearch(tuning, widest, widest_run, time.monotonic() - start)


def is_file_design(design: Design, tuned: TunedDesign) -> bool:
    """Whether the plant file's design is `tuned`'s (gains compared to 1e-9 relative)."""
    other = tuned.design
    return (design.tdc_delay_samples == other.tdc_delay_samples and design.tdo_delay_samples == other.tdo_delay_samples
            and design.alpha == other.alpha and design.b_hat == other.b_hat
            and np.allclose(design.tdo_gains, other.tdo_gains, rtol=1e-9, atol=0))


# ---------------------------------------------------------------- 2. PID tuning

def tune_comparison_pid(plant: PlantSpec, analysis: Analysis, log: Callable[[str], None] = lambda text: None
                        ) -> tuple[PidTuning, float]:
    """toolchain.tune_pid over PID_KP x PID_KI x PID_KD at MASSES[0], the file's derivative cutoff held; (trials, s)."""
    start = time.monotonic()
    log(f"PID tuning (toolchain.tune_pid): {len(PID_KP) * len(PID_KI) * len(PID_KD)} runs at {MASSES[0]:g} kg")
    tuning = tune_pid(plant, free=("pid.kp", "pid.ki", "pid.kd"), analysis=analysis,
                      options=PidOptions(kp=PID_KP, ki=PID_KI, kd=PID_KD, parameter_sets=({MASS: MASSES[0]},)))
    return tuning, time.monotonic() - start


# ---------------------------------------------------------------- 3. numerical differentiation

def numdiff_loop_matrix(design: Design, cutoff: float, b: float) -> np.ndarray:
    """State-transition matrix of TDC with numerical differentiation (simulate's 'numdiff' law:
    v_0 = LowPass(y), v_i = LowPass((v_(i-1),k - v_(i-1),k-1) / Ts), Tustin first-order low-passes)
    on the nominal plant y^(r) = b u, ZOH, command 0. Linear: input_limits are ignored.

    State: [y .. y^(r-1) | v_0 .. v_r at k-1 | the filters' inputs at k-1 | u_(k-1) .. u_(k-d) |
    v_r at k-1 .. k-d].
    """
    r, d, ts = design.relative_degree, design.tdc_delay_samples, design.sample_time
    c = cutoff * ts / 2.0
    gain, pole = c / (1.0 + c), (1.0 - c) / (1.0 + c)
    plant = np.arange(r)
    outputs = r + np.arange(r + 1)
    inputs = 2 * r + 1 + np.arange(r + 1)
    u_past = 3 * r + 2 + np.arange(d)
    top_past = 3 * r + 2 + d + np.arange(d)
    size = 3 * r + 2 + 2 * d
    unit = np.eye(size)

    filter_inputs, filter_outputs = [], []
    for i in range(r + 1):
        value = unit[plant[0]] if i == 0 else (filter_outputs[i - 1] - unit[outputs[i - 1]]) / ts
        filter_inputs.append(value)
        filter_outputs.append(pole * unit[outputs[i]] + gain * (value + unit[inputs[i]]))
    model = sum(a * v for a, v in zip(design.reference_coefficients, filter_outputs))
    u = unit[u_past[d - 1]] + (-unit[top_past[d - 1]] + model) / design.b_hat

    ad, bd = zoh_integrator_chain(r, ts)
    matrix = np.zeros((size, size))
    matrix[np.ix_(plant, plant)] = ad
    matrix[plant] += b * np.outer(bd, u)
    for i in range(r + 1):
        matrix[outputs[i]], matrix[inputs[i]] = filter_outputs[i], filter_inputs[i]
    matrix[u_past[0]], matrix[top_past[0]] = u, filter_outputs[r]
    for j in range(1, d):
        matrix[u_past[j]], matrix[top_past[j]] = unit[u_past[j - 1]], unit[top_past[j - 1]]
    return matrix


def numdiff_stable_ratios(design: Design, cutoff: float) -> tuple[float, float, float]:
    """(first, last stable ratio, smallest spectral radius) over the RATIO_SCAN of b/b_hat; the first
    two are NaN when the loop is stable nowhere on the scan. The loop depends on b and b_hat only
    through b/b_hat (scale u by b_hat), so this holds for every b_hat."""
    ratios = np.geomspace(*RATIO_SCAN)
    radii = np.array([np.max(np.abs(np.linalg.eigvals(numdiff_loop_matrix(design, cutoff, q * design.b_hat))))
                      for q in ratios])
    stable = ratios[radii < 1]
    if not stable.size:
        return math.nan, math.nan, float(radii.min())
    return float(stable.min()), float(stable.max()), float(radii.min())


@dataclass(frozen=True)
class NumdiffSearch:
    cutoff: float
    stable_ratios: tuple[float, float, float]    # numdiff_stable_ratios of the loop
    sweep: dict[float, tuple[float, float, float]]   # the same at the cutoffs of CUTOFF_SWEEP
    trials: tuple[tuple[float, float], ...]      # (b_hat, rms |y - y_m| at 0.5 kg), in grid order
    b_hat: float                                 # the best trial's
    seconds: float


def tune_numdiff(plant: PlantSpec, design: Design, log: Callable[[str], None] = lambda text: None) -> NumdiffSearch:
    """The numdiff loop's check, then its b_hat from NUMDIFF_B_HAT_FACTORS by the rms tracking at 0.5 kg."""
    start = time.monotonic()
    cutoff = plant.design.numdiff_cutoff
    stable = numdiff_stable_ratios(design, cutoff)
    sweep = {faster: numdiff_stable_ratios(design, faster) for faster in CUTOFF_SWEEP}
    log(f"numerical differentiation: {len(NUMDIFF_B_HAT_FACTORS)} values of b_hat at {MASSES[0]:g} kg")
    trials = []
    for factor in NUMDIFF_B_HAT_FACTORS:
        b_hat = design.b_hat * factor
        run = simulate(plant, dataclasses.replace(design, b_hat=b_hat), "numdiff",
                       parameter_overrides={MASS: MASSES[0]})
        trials.append((b_hat, math.inf if run.diverged else run.tracking_rms))
    best = min(trials, key=lambda trial: trial[1])[0]
    return NumdiffSearch(cutoff, stable, sweep, tuple(trials), best, time.monotonic() - start)


# ---------------------------------------------------------------- 4. the runs and their metrics

def true_derivatives(plant: PlantSpec, mass: float) -> ca.Function:
    """(x, u) -> (y', y'', y''') of the true plant at `mass`: Lie derivatives along f(x, 0), then f(x, u)."""
    overrides = {MASS: mass}
    f = plant_function(plant, overrides, simulated=True)
    h = output_function(plant, overrides, simulated=True)
    x, u = ca.SX.sym("x", len(plant.states)), ca.SX.sym("u")
    drift = f(x, 0.0)
    first = ca.jtimes(h(x), x, drift)
    second = ca.jtimes(first, x, drift)
    third = ca.jtimes(second, x, f(x, u))
    return ca.Function("true_derivatives", [x, u], [first, second, third])


def true_input_gains(plant: PlantSpec, mass: float) -> ca.Function:
    """x -> (b+, b-): d y''' / d u of the true plant for u > 0 and u < 0 (its flows are linear in |u|)."""
    derivatives = true_derivatives(plant, mass)
    x = ca.SX.sym("x", len(plant.states))
    jerk = lambda u: derivatives(x, u)[2]
    return ca.Function("true_input_gains", [x], [jerk(1.0) - jerk(0.0), jerk(0.0) - jerk(-1.0)])


@dataclass(frozen=True)
class EstimateQuality:
    """How well one loop's estimates of y', y'', y''' follow the true derivatives."""
    rms_error: tuple[float, float, float]        # over the run
    rest_std: tuple[float, float, float]         # std of the estimate over the last REST_WINDOW s
    true_rest_std: tuple[float, float, float]    # std of the true derivative there


@dataclass(frozen=True)
class Experiment:
    plant: PlantSpec
    design: Design                               # the plant file's TDC + TDO design
    checks: dict[float, DesignChecks]            # its checks at each mass
    tdo_search: TdoSearch
    pid_search: PidTuning                        # the PID trials, best first
    pid_seconds: float
    numdiff_search: NumdiffSearch
    runs: dict[tuple[str, float], SimulationResult]          # (controller, mass) -> run
    truth: dict[tuple[str, float], np.ndarray]               # (estimator, mass) -> (N, 3) true y', y'', y'''
    quality: dict[str, EstimateQuality]                      # estimator -> its estimates at MASSES[0]
    true_b: dict[float, tuple[float, float]]                 # mass -> true plant's b along the TDO run
    true_b_region: dict[float, tuple[float, float]]          # mass -> true plant's b over the check region
    seconds: float = 0.0


CONTROLLERS = ("tdo", "numdiff", "pid")
ESTIMATORS = ("tdo", "numdiff")              # the loops that reconstruct the derivatives
TDC_LOOPS = ("tdo", "numdiff")               # the loops with a time-delay controller
DERIVATIVES = ("velocity [m/s]", "acceleration [m/s^2]", "jerk [m/s^3]")
LABELS = {"tdo": "TDC + TDO", "numdiff": "TDC + numerical differentiation", "pid": "PID"}


def _estimate_quality(result: SimulationResult, truth: np.ndarray, sample_time: float) -> EstimateQuality:
    estimates = result.derivative_estimates[:, 1:4]
    rest = slice(len(result.t) - int(round(REST_WINDOW / sample_time)), None)
    return EstimateQuality(tuple(float(v) for v in np.sqrt(np.mean((estimates - truth) ** 2, axis=0))),
                           tuple(float(v) for v in np.std(estimates[rest], axis=0)),
                           tuple(float(v) for v in np.std(truth[rest], axis=0)))


def _region_points(checks: DesignChecks, plant: PlantSpec, per_axis: int = 9) -> np.ndarray:
    """A grid of `per_axis` points along every free axis of the check region."""
    axes = [np.linspace(*checks.region[str(x)], per_axis) if checks.region[str(x)][1] > checks.region[str(x)][0]
            else np.array([checks.region[str(x)][0]]) for x in plant.states]
    return np.stack([a.ravel() for a in np.meshgrid(*axes, indexing="ij")], axis=1)


def run_experiment(plant: PlantSpec, analysis: Analysis, log: Callable[[str], None] = lambda text: None) -> Experiment:
    """The searches, then every controller at every mass (about 30 s in all)."""
    start = time.monotonic()
    design = design_for(plant, analysis)             # must pass its checks: no force
    if plant.design.pid is None:
        raise plant.error("design.pid", "the experiment compares with the PID of design.pid")
    checks = checks_at_masses(plant, analysis, design)
    tdo_search = search_tdo_designs(plant, analysis, log)
    pid_search, pid_seconds = tune_comparison_pid(plant, analysis, log)
    numdiff_search = tune_numdiff(plant, design, log)
    numdiff_design = dataclasses.replace(design, b_hat=numdiff_search.b_hat)

    log("the experiment: 3 controllers x 2 masses")
    runs, truth, true_b, true_b_region = {}, {}, {}, {}
    for mass in MASSES:
        derivatives = true_derivatives(plant, mass)
        for controller in CONTROLLERS:
            run = simulate(plant, numdiff_design if controller == "numdiff" else design, controller,
                           parameter_overrides={MASS: mass})
            runs[controller, mass] = run
            if controller in ESTIMATORS:
                values = derivatives.map(len(run.t))(run.x.T, run.u[np.newaxis, :])
                truth[controller, mass] = np.stack([np.array(v).ravel() for v in values], axis=1)
        gains = true_input_gains(plant, mass)
        tdo = runs["tdo", mass]
        plus, minus = (np.array(v).ravel() for v in gains.map(len(tdo.t))(tdo.x.T))
        along = np.where(tdo.u >= 0, plus, minus)
        true_b[mass] = (float(along.min()), float(along.max()))
        points = _region_points(checks[mass], plant)
        plus, minus = (np.array(v).ravel() for v in gains.map(len(points))(points.T))
        true_b_region[mass] = (float(min(plus.min(), minus.min())), float(max(plus.max(), minus.max())))
    quality = {c: _estimate_quality(runs[c, MASSES[0]], truth[c, MASSES[0]], design.sample_time) for c in ESTIMATORS}
    return Experiment(plant, design, checks, tdo_search, pid_search, pid_seconds, numdiff_search, runs, truth, quality,
                      true_b, true_b_region, time.monotonic() - start)


# ---------------------------------------------------------------- 5. figures

FIGURES = ("fig4_pneumatic_500g.png", "fig5_pneumatic_estimates.png", "fig6_pneumatic_1000g.png")


def step_figure(experiment: Experiment, mass: float) -> bytes:
    """Figs. 4 and 6: the position of the three loops and the reference model; the valve command."""
    figure, axes = figure_axes(2, height=3.2)
    position, command = axes[0, 0], axes[1, 0]
    tdo = experiment.runs["tdo", mass]
    position.plot(tdo.t, tdo.y_m * 1e3, "k--", label="reference model y_m")
    position.axhline(tdo.r[0] * 1e3, color="0.6", lw=0.8)
    for controller in CONTROLLERS:
        run = experiment.runs[controller, mass]
        position.plot(run.t, run.y * 1e3, label=LABELS[controller])
        command.plot(run.t, run.u, lw=0.6, label=LABELS[controller])
    position.set_ylabel("position [mm]")
    command.set_ylabel("valve command u")
    command.set_xlabel("t [s]")
    for axis in (position, command):
        axis.grid(True, alpha=0.3)
        axis.legend(loc="lower right", fontsize=8)
    figure.suptitle(f"step of {tdo.r[0] * 1e3:g} mm, piston mass {mass * 1e3:g} g (true plant, simulated)")
    figure.tight_layout()
    return png(figure)


def estimates_figure(experiment: Experiment) -> bytes:
    """Fig. 5: velocity, acceleration and jerk reconstructed by differentiation and by the TDO at 0.5 kg."""
    figure, axes = figure_axes(3, 2)
    for column, controller in enumerate(("numdiff", "tdo")):
        run, truth = experiment.runs[controller, MASSES[0]], experiment.truth[controller, MASSES[0]]
        for row, name in enumerate(DERIVATIVES):
            axis = axes[row, column]
            axis.plot(run.t, run.derivative_estimates[:, row + 1], lw=0.6, label="estimate")
            axis.plot(run.t, truth[:, row], "k", lw=0.8, label="true plant")
            axis.set_ylabel(name)
            axis.grid(True, alpha=0.3)
            if row == 0:
                axis.set_title(LABELS[controller])
                axis.legend(loc="upper right", fontsize=8)
        axes[2, column].set_xlabel("t [s]")
    figure.suptitle(f"reconstructed derivatives, piston mass {MASSES[0] * 1e3:g} g")
    figure.tight_layout()
    return png(figure)


# ---------------------------------------------------------------- 6. the numbers of the report

def _observer_pole(design: Design) -> float:
    """The real part of the observer's poles (the roots of s^r - K_1 s^(r-1) - ... - K_r) nearest 0."""
    return float(np.max(np.roots([1.0, *(-k for k in design.tdo_gains)]).real))


def _reference_pole_magnitudes(design: Design) -> np.ndarray:
    """|roots| of s^r - a_mr s^(r-1) - ... - a_m1."""
    return np.abs(np.roots([1.0, *(-a for a in reversed(design.reference_coefficients))]))


def _file_design_noise(e: Experiment) -> float:
    """The predicted std of u of the plant file's design (the design checks'), the worst of both masses."""
    return max(checks.input_noise_std for checks in e.checks.values())


def _rest_std(run: SimulationResult, sample_time: float) -> float:
    """Std of the valve command over the last REST_WINDOW s."""
    return float(np.std(run.u[len(run.u) - int(round(REST_WINDOW / sample_time)):]))


def _later(a: float | None, b: float | None) -> bool:
    return (math.inf if a is None else a) > (math.inf if b is None else b)


def _settling_change(before: StepMetrics, after: StepMetrics) -> float:
    if before.settling_time is None or after.settling_time is None or before.settling_time == 0:
        return math.inf
    return abs(after.settling_time / before.settling_time - 1)


def setup_numbers(e: Experiment) -> dict:
    """The plant and the runs."""
    return {"plant_file": relative(PLANT), "quantization": e.plant.simulation.plant.quantization,
            "step": float(e.runs["tdo", MASSES[0]].r[0]), "relative_degree": e.design.relative_degree,
            "sample_time": e.design.sample_time, "duration": e.plant.simulation.duration, "masses": MASSES,
            "seconds": e.seconds, "labels": LABELS, "controllers": CONTROLLERS, "figures": FIGURES}


def _row(tuned: TunedDesign) -> dict:
    """A design of the search as the report's table shows it."""
    c = tuned.candidate
    return {"tdc_delay_samples": c.tdc_delay_samples, "tdo_delay_samples": c.tdo_delay_samples,
            "observer_pole": c.observer_pole, "alpha": c.alpha, "b_hat": tuned.design.b_hat, "interval": c.stable_interval,
            "margin": tuned.margin, "input_noise": tuned.input_noise_std,
            "tracking_rms": tuple(run.tracking_rms for run in tuned.runs) or None}


def search_numbers(e: Experiment) -> dict:
    """The TDO design search: its grid, its criteria and what passed them."""
    search, b_hat = e.tdo_search, e.design.b_hat
    tuning = search.tuning
    passed = [t for t in tuning.checked if all(c.passed for c in t.checks)]
    margin_ok = [t for t in passed if t.margin >= MIN_MARGIN]
    paper = max((c for c in tuning.candidates if (c.tdc_delay_samples, c.tdo_delay_samples, c.alpha) == PAPER_DESIGN),
                key=lambda c: c.bound, default=None)
    paper_checked = next((t for t in tuning.checked if t.candidate == paper), None)
    at_limit = np.abs(search.widest_run.u) >= max(np.abs(e.design.input_limits))
    return {"model_b": [(e.checks[m].b_ratio_min * b_hat, e.checks[m].b_ratio_max * b_hat) for m in MASSES],
            "b_range": tuning.b_range, "b_factor": tuning.b_range[1] / tuning.b_range[0],
            "tdc_delays": list(TDC_DELAYS), "tdo_delays": list(TDO_DELAYS), "poles": [int(p) for p in OBSERVER_POLES],
            "alphas": list(ALPHAS), "candidates": tuning.grid, "b_hat_digits": B_HAT_DIGITS, "goal": MARGIN_GOAL,
            "min_margin": MIN_MARGIN, "max_noise": MAX_INPUT_NOISE, "passing": tuning.nominal,
            "checked": len(tuning.checked), "checks_passed": len(passed), "margin_ok": len(margin_ok),
            "accepted": sum(t.rejected is None for t in tuning.checked), "shortlist": [_row(t) for t in tuning],
            "slowest_pole": max((t.candidate.observer_pole for t in margin_ok), default=math.nan),
            "widest": _row(search.widest), "widest_rms": search.widest_run.tracking_rms,
            "widest_at_limit": float(np.mean(at_limit)),
            "paper": None if paper is None else {
                "tdc_delay_samples": paper.tdc_delay_samples, "alpha": paper.alpha, "observer_pole": paper.observer_pole,
                "margin": paper.bound, "input_noise": paper_checked.input_noise_std if paper_checked else None},
            "shortlist_size": SHORTLIST, "seconds": search.seconds}


def design_numbers(e: Experiment) -> dict:
    """The plant file's design, its checks at both masses, and the true plant's input gain."""
    design = e.design
    lo, hi = design.checks.stable_ratio_interval or (math.nan, math.nan)
    ratios = lambda bounds: [(b_min / design.b_hat, b_max / design.b_hat) for b_min, b_max in bounds]  # noqa: E731
    along = ratios(e.true_b[m] for m in MASSES)
    return {"d": design.tdc_delay_samples, "ds": design.tdo_delay_samples, "gains": design.tdo_gains,
            "alpha": design.alpha, "b_hat": design.b_hat, "is_pick": is_file_design(design, e.tdo_search.pick),
            "interval": (lo, hi), "checks": [e.checks[m] for m in MASSES],
            "true_region": [e.true_b_region[m] for m in MASSES],
            "true_region_ratio": ratios(e.true_b_region[m] for m in MASSES), "true_along_ratio": along,
            "outside": [m for m, (q_min, q_max) in zip(MASSES, along) if not (lo < q_min and q_max < hi)]}


def _stability(ratios: tuple[float, float, float]) -> dict:
    first, last, smallest = ratios
    return {"stable": math.isfinite(first), "first": first, "last": last, "smallest": smallest}


def comparison_numbers(e: Experiment) -> dict:
    """The PID tuning and the numerical-differentiation loop."""
    pid, nd = e.pid_search, e.numdiff_search
    return {"pid": {"kp": PID_KP, "ki": PID_KI, "kd": PID_KD, "best": list(pid)[:PID_SHOWN],
                    "file": e.plant.design.pid, "is_pick": e.plant.design.pid == pid[0].pid, "seconds": e.pid_seconds},
            "numdiff": {"cutoff": nd.cutoff, "stability": _stability(nd.stable_ratios), "ratio_scan": RATIO_SCAN[:2],
                        "fastest_pole": float(np.max(_reference_pole_magnitudes(e.design))),
                        "sweep": [(cutoff, _stability(ratios)) for cutoff, ratios in nd.sweep.items()],
                        "same": dict(nd.trials).get(e.design.b_hat), "factors": NUMDIFF_B_HAT_FACTORS,
                        "trials": nd.trials, "b_hat": nd.b_hat, "seconds": nd.seconds}}


def step_numbers(e: Experiment, metrics: Mapping[tuple[str, float], StepMetrics]) -> dict:
    """The step-response table: the reference model and each loop at each mass."""
    step = e.runs["tdo", MASSES[0]].r[0]
    rows = []
    for mass in MASSES:
        model = e.runs["tdo", mass]
        rows.append({"mass": mass, "reference": step_metrics(model.t, model.y_m, step),
                     "loops": [{"label": LABELS[c], "diverged": e.runs[c, mass].diverged, "metrics": metrics[c, mass],
                                "max_u": e.runs[c, mass].max_abs_input} for c in CONTROLLERS]})
    return {"rise_band": RISE_BAND, "settling_band": SETTLING_BAND, "final_window": FINAL_WINDOW, "rows": rows}


def estimate_numbers(e: Experiment) -> dict:
    """How well each loop reconstructs the derivatives, and the valve at rest."""
    design, nd, ts = e.design, e.numdiff_search, e.design.sample_time
    rest = [(LABELS[c], m, _rest_std(e.runs[c, m], ts)) for m in MASSES for c in ("tdo", "numdiff")]
    predicted = _file_design_noise(e)
    return {"rest_window": REST_WINDOW, "names": DERIVATIVES, "numdiff": e.quality["numdiff"],
            "tdo": e.quality["tdo"], "observer_pole": _observer_pole(design),
            "speedup": abs(_observer_pole(design)) / nd.cutoff, "cutoff": nd.cutoff,
            "b_hat_ratio": nd.b_hat / design.b_hat, "valve_at_rest": rest, "predicted": predicted,
            "noisier": max(std for label, _, std in rest if label == LABELS["tdo"]) > predicted}


def statement_numbers(e: Experiment, metrics: Mapping[tuple[str, float], StepMetrics]) -> dict:
    """The paper's statements about Figs. 4-6 against the simulation, each with its criterion."""
    m0, m1 = MASSES
    rise = {key: m.rise_time for key, m in metrics.items()}
    finite = all(rise[c, m0] is not None for c in CONTROLLERS)
    faster = finite and all(rise["pid", m0] < rise[c, m0] for c in TDC_LOOPS)
    ratio = max(rise[c, m0] / rise["pid", m0] for c in TDC_LOOPS) if finite else math.nan
    qn, qt = e.quality["numdiff"], e.quality["tdo"]
    pid0, pid1 = metrics["pid", m0], metrics["pid", m1]
    loops = []
    for c in TDC_LOOPS:
        before, after = metrics[c, m0], metrics[c, m1]
        change = after.tracking_rms / before.tracking_rms - 1
        loops.append({"label": LABELS[c], "before": before, "after": after, "change": change,
                      "calm": after.overshoot <= CALM_OVERSHOOT and _settling_change(before, after) <= BARELY_CHANGED,
                      "steady": abs(change) <= BARELY_CHANGED})
    return {"rises": [(LABELS[c], rise[c, m0]) for c in CONTROLLERS], "ratio": ratio, "faster": faster,
            "little": faster and ratio <= LITTLE_FASTER, "little_faster": LITTLE_FASTER,
            "slowest_pole": -float(np.min(_reference_pole_magnitudes(e.design))),
            "rest": list(zip(qn.rest_std, qt.rest_std)),
            "smoother": all(t < n for n, t in zip(qn.rest_std, qt.rest_std)), "pid": (pid0, pid1),
            "oscillates": pid1.overshoot > pid0.overshoot and _later(pid1.settling_time, pid0.settling_time),
            "loops": loops, "calm_overshoot": CALM_OVERSHOOT, "barely_changed": BARELY_CHANGED}


def report_numbers(e: Experiment) -> dict:
    """Everything templates/pneumatic.md.jinja prints."""
    metrics = {key: step_metrics(run.t, run.y, run.r[0], run.y_m) for key, run in e.runs.items()}
    return {**setup_numbers(e), "search": search_numbers(e), "design": design_numbers(e), **comparison_numbers(e),
            "steps": step_numbers(e, metrics), "estimates": estimate_numbers(e),
            "statements": statement_numbers(e, metrics)}


def experiment_files(log: Callable[[str], None] = lambda text: None) -> dict[str, bytes | str]:
    """Run the experiment: the Fig. 4, 5, 6 analogs and README.md, its section of results/README.md."""
    experiment = run_experiment(*load_and_analyze(PLANT), log)
    return {FIGURES[0]: step_figure(experiment, MASSES[0]), FIGURES[1]: estimates_figure(experiment),
            FIGURES[2]: step_figure(experiment, MASSES[1]), "README.md": render("pneumatic.md.jinja",
                                                                               report_numbers(experiment))}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m studies.pneumatic_experiment", description=__doc__.splitlines()[0])
    parser.add_argument("output", type=Path, help="the folder to write (replaced whole: README.md and the figures)")
    return write_results("experiment", experiment_files, parser.parse_args(argv).output)


if __name__ == "__main__":
    sys.exit(main())
