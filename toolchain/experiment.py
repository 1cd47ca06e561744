"""The pneumatic servo experiment of Lee and Chang (Sec. 5, Figs. 4-6), rerun in simulation.

The plant is plants/pneumatic_servo.yaml: an input-affine design model for the analysis, the
design checks and the generated code, and a true plant (simulation.plant: sign-dependent choked
and subsonic valve flows, valve saturation, end stops, a 0.04313 mm encoder) for the simulations.
The piston mass M is 0.5 kg nominally (Figs. 4, 5) and 1.0 kg in Fig. 6, with the designs unchanged.

What this module does, each step a function:
1. `search_tdo_designs`: a grid over the TDC delay d, the TDO delay ds, a triple observer pole and
   alpha. Each candidate must pass the exact discrete loop check of toolchain.design for b/b_hat
   over the check region at both masses, with a gain margin, and keep the encoder's quantisation
   noise at the valve small; the shortlist is simulated on the true plant and the best tracking wins.
2. `tune_pid`: a grid search of kp, ki, kd minimising the ITAE of the simulated step at 0.5 kg.
3. `tune_numdiff`: the exact discrete loop of TDC with numerical differentiation (which the
   design check does not cover), and its b_hat chosen by the simulated tracking at 0.5 kg.
4. `run_experiment`: the three controllers at both masses; `step_metrics` for the table.
5. `write_experiment`: the Fig. 4, 5, 6 analogs and the markdown for results/README.md.

Standalone: python -m toolchain.experiment results/
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import casadi as ca
import numpy as np
import sympy as sp

from .analysis import Analysis
from .design import (Design, DesignChecks, check_design, closed_loop_matrix, stable_ratio_intervals,
                     zoh_integrator_chain)
from .output import write_file
from .pipeline import design_for, load_and_analyze
from .reference import output_function, plant_function
from .simulate import SimulationResult, simulate
from .spec import PidSpec, PlantSpec

PLANT = Path("plants/pneumatic_servo.yaml")
MASS = "M"                                   # the piston-mass parameter
MASSES = (0.5, 1.0)                          # [kg]: Figs. 4-5, Fig. 6

# 1. the TDO design search
TDC_DELAYS = (1, 2)                          # d = L / Ts
TDO_DELAYS = (1, 2, 4, 6, 8, 10, 12)         # ds = L* / Ts
OBSERVER_POLES = (-600.0, -800.0, -1000.0, -1200.0, -1400.0)   # a triple real pole [rad/s]
ALPHAS = (0.1, 0.2, 0.3, 0.4, 0.8)
MIN_MARGIN = 1.4          # b may leave the design model's range by this factor either way (the true
                          # plant's subsonic flows make b smaller than the design model's)
MAX_INPUT_NOISE = 0.15    # std of u from the encoder's quantisation, linear loop: 1/7 of the valve's
                          # half range, so noise alone does not saturate it
NOISE_RATIOS = 9          # b/b_hat points over the range where that std is evaluated (the worst counts)
SHORTLIST = 6             # accepted candidates (largest margin first) simulated on the true plant
B_HAT_DIGITS = 3          # b_hat: the geometric centre of the stable interval, to 3 significant digits

# 2. PID tuning (derivative filter: the numerical-differentiation cutoff)
PID_KP = (8.0, 16.0, 32.0, 64.0)             # [1/m]
PID_KI = (0.0, 4.0)                          # [1/(m s)]
PID_KD = (0.0, 0.05, 0.1, 0.2)               # [s/m]

# 3. numerical differentiation
NUMDIFF_B_HAT_FACTORS = (1.0, 2.0, 4.0, 8.0, 16.0)   # times the TDO design's b_hat
RATIO_SCAN = (1e-4, 4.0, 400)                         # b/b_hat scanned for the numdiff loop
CUTOFF_SWEEP = (200.0, 400.0, 1000.0, 3000.0)         # [rad/s] the same loop with faster filters

# 4. step metrics
RISE_BAND = (0.1, 0.9)                       # rise time from 10 % to 90 % of the step
SETTLING_BAND = 0.02                         # settled: within 2 % of the step for good
FINAL_WINDOW = 0.1                           # steady state: the mean over the last 10 % of the run
REST_WINDOW = 0.5                            # [s] "at rest": the last 0.5 s, for estimate noise
LITTLE_FASTER = 1.5                          # "PID a little faster": TDO rise time / PID rise time in (1, 1.5]
BARELY_CHANGED = 0.25                        # "barely changed": rms error (and settling time) within 25 %
CALM_OVERSHOOT = 0.01                        # "little oscillation": overshoot at most 1 % of the step


# ---------------------------------------------------------------- 1. the TDO design search

@dataclass(frozen=True)
class Candidate:
    """One TDC + TDO design of the search grid and what the search measured about it."""
    tdc_delay_samples: int
    tdo_delay_samples: int
    observer_pole: float                         # triple real pole of the TDO gains [rad/s]
    alpha: float
    interval: tuple[float, float] | None         # widest stable b/b_hat interval of the exact loop
    b_hat: float | None                          # centred in it for the b range of both masses
    margin: float                                # factor b may leave that range by, either way
    input_noise: float | None                    # worst std of u from the encoder quantisation
    tracking_rms: tuple[float, ...] | None = None    # per mass, simulated on the true plant [m]

    @property
    def accepted(self) -> bool:
        return self.margin >= MIN_MARGIN and self.input_noise is not None and self.input_noise <= MAX_INPUT_NOISE


@dataclass(frozen=True)
class TdoSearch:
    b_range: tuple[float, float]                 # b over the check region, both masses
    candidates: tuple[Candidate, ...]            # the whole grid
    shortlist: tuple[Candidate, ...]             # simulated, largest margin first
    pick: Candidate | None                       # the shortlisted one with the smallest worst rms
    widest: Candidate                            # the largest margin of the grid, whatever its noise ...
    widest_run: SimulationResult                 # ... simulated at MASSES[0]
    seconds: float


def mass_plant(plant: PlantSpec, mass: float) -> PlantSpec:
    """The plant with the nominal value of M changed (for b(x) of the analysis at that mass)."""
    symbol = _parameter(plant, MASS)
    return dataclasses.replace(plant, parameters={**plant.parameters, symbol: mass})


def _parameter(plant: PlantSpec, name: str) -> sp.Symbol:
    for symbol in plant.parameters:
        if symbol.name == name:
            return symbol
    raise plant.error("parameters", f"the experiment needs the parameter {name!r}")


def b_function_at(plant: PlantSpec, analysis: Analysis) -> Callable[[np.ndarray], np.ndarray]:
    """b(x) of the analysis with `plant`'s parameter values (e.g. another mass)."""
    evaluate = analysis.graph.numeric_function([analysis.b], plant.states, plant.parameters)
    return lambda points: evaluate(points)[:, 0]


def checks_at_masses(plant: PlantSpec, analysis: Analysis, design: Design) -> dict[float, DesignChecks]:
    """toolchain.design.check_design of `design` with b(x) at each mass of MASSES."""
    classification = analysis.zero_dynamics.classification if analysis.zero_dynamics else "none"
    checks = {}
    for mass in MASSES:
        at_mass = mass_plant(plant, mass)
        checks[mass] = check_design(at_mass, design, b_function_at(at_mass, analysis), classification)
    return checks


def b_range(checks: Mapping[float, DesignChecks], b_hat: float) -> tuple[float, float]:
    """(min, max) of b(x) over the check region and every mass."""
    return (min(c.b_ratio_min for c in checks.values()) * b_hat, max(c.b_ratio_max for c in checks.values()) * b_hat)


def candidate_design(base: Design, d: int, ds: int, pole: float, alpha: float, b_hat: float) -> Design:
    """`base` with the TDC/TDO numbers of a candidate; gains K from prod(s - pole) = s^r - K_1 s^(r-1) - ... - K_r."""
    r = base.relative_degree
    gains = tuple(-float(c) for c in np.poly(np.full(r, pole))[1:])
    return dataclasses.replace(base, tdc_delay_samples=d, tdo_delay_samples=ds, tdo_gains=gains, alpha=alpha,
                               b_hat=b_hat)


def input_noise(design: Design, ratio: float, quantization: float) -> float:
    """Std of u_k in the exact discrete loop (b = ratio * b_hat) when y carries white noise of
    variance q^2 / 12 (uniform rounding to the encoder step q).

    closed_loop_matrix's state holds u_{k-1} at index 2r and the measured y enters only through
    e = zhat_1 - y: the noise input is the y column of the controller rows. The variance is
    sum_j (C A^j B)^2 sigma^2, summed by doubling: P <- P + A P A^T, A <- A^2.
    """
    matrix = closed_loop_matrix(design, ratio * design.b_hat)
    r = design.relative_degree
    noise_input = matrix[:, 0].copy()
    noise_input[:r] = 0.0                        # the plant rows see the true y, not the measured one
    output = matrix[2 * r]
    covariance, power = np.outer(noise_input, noise_input), matrix.copy()
    for _ in range(60):
        covariance = covariance + power @ covariance @ power.T
        power = power @ power
        if not np.all(np.isfinite(power)):
            return math.inf
        if np.max(np.abs(power)) < 1e-16:
            break
    else:
        return math.inf
    return float(math.sqrt(max(output @ covariance @ output, 0.0)) * quantization / math.sqrt(12.0))


def _round(value: float, digits: int) -> float:
    return float(f"{value:.{digits}g}")


def evaluate_candidate(base: Design, b_lo: float, b_hi: float, quantization: float,
                       d: int, ds: int, pole: float, alpha: float) -> Candidate:
    """Stable interval, centred b_hat, margin and quantisation noise of one grid point."""
    intervals = stable_ratio_intervals(candidate_design(base, d, ds, pole, alpha, 1.0))
    if not intervals:
        return Candidate(d, ds, pole, alpha, None, None, 0.0, None)
    lo, hi = max(intervals, key=lambda interval: interval[1] / interval[0])
    b_hat = _round(math.sqrt(b_lo * b_hi / (lo * hi)), B_HAT_DIGITS)
    margin = min(b_lo / b_hat / lo, hi / (b_hi / b_hat))
    noise = None
    if margin >= 1:
        design = candidate_design(base, d, ds, pole, alpha, b_hat)
        noise = max(input_noise(design, ratio, quantization)
                    for ratio in np.geomspace(b_lo / b_hat, b_hi / b_hat, NOISE_RATIOS))
    return Candidate(d, ds, pole, alpha, (lo, hi), b_hat, float(margin), noise)


def tracking_at_masses(plant: PlantSpec, design: Design, controller: str = "tdo") -> tuple[SimulationResult, ...]:
    return tuple(simulate(plant, design, controller, parameter_overrides={MASS: mass}) for mass in MASSES)


def search_tdo_designs(plant: PlantSpec, analysis: Analysis,
                       log: Callable[[str], None] = lambda text: None) -> TdoSearch:
    """The grid TDC_DELAYS x TDO_DELAYS x OBSERVER_POLES x ALPHAS (about 20 s, then the shortlist's runs)."""
    start = time.monotonic()
    base = design_for(plant, analysis, force=True)
    b_lo, b_hi = b_range(checks_at_masses(plant, analysis, base), base.b_hat)
    quantization = plant.simulation.plant.quantization if plant.simulation.plant else None
    if not quantization:
        raise plant.error("simulation.plant.quantization", "the design search needs the encoder step")
    log(f"TDO design search: {len(TDC_DELAYS) * len(TDO_DELAYS) * len(OBSERVER_POLES) * len(ALPHAS)} candidates")
    candidates = [evaluate_candidate(base, b_lo, b_hi, quantization, d, ds, pole, alpha)
                  for d, ds, pole, alpha in itertools.product(TDC_DELAYS, TDO_DELAYS, OBSERVER_POLES, ALPHAS)]
    accepted = sorted((c for c in candidates if c.accepted), key=lambda c: -c.margin)
    shortlist = []
    for candidate in accepted[:SHORTLIST]:
        log(f"simulating d = {candidate.tdc_delay_samples}, ds = {candidate.tdo_delay_samples}, "
            f"pole {candidate.observer_pole:g}, alpha {candidate.alpha:g}")
        design = candidate_design(base, candidate.tdc_delay_samples, candidate.tdo_delay_samples,
                                  candidate.observer_pole, candidate.alpha, candidate.b_hat)
        runs = tracking_at_masses(plant, design)
        rms = tuple(math.inf if run.diverged else run.tracking_rms for run in runs)
        shortlist.append(dataclasses.replace(candidate, tracking_rms=rms))
    pick = min(shortlist, key=lambda c: max(c.tracking_rms)) if shortlist else None
    widest = max(candidates, key=lambda c: c.margin)
    log("simulating the largest margin of the grid")
    widest_run = simulate(plant, candidate_design(base, widest.tdc_delay_samples, widest.tdo_delay_samples,
                                                  widest.observer_pole, widest.alpha, widest.b_hat),
                          "tdo", parameter_overrides={MASS: MASSES[0]})
    return TdoSearch((b_lo, b_hi), tuple(candidates), tuple(shortlist), pick, widest, widest_run,
                     time.monotonic() - start)


def is_file_design(design: Design, candidate: Candidate | None) -> bool:
    """Whether the plant file's design is `candidate` (gains compared to 1e-9 relative)."""
    if candidate is None:
        return False
    expected = candidate_design(design, candidate.tdc_delay_samples, candidate.tdo_delay_samples,
                                candidate.observer_pole, candidate.alpha, candidate.b_hat)
    return (design.tdc_delay_samples == expected.tdc_delay_samples
            and design.tdo_delay_samples == expected.tdo_delay_samples
            and design.alpha == expected.alpha and design.b_hat == expected.b_hat
            and np.allclose(design.tdo_gains, expected.tdo_gains, rtol=1e-9, atol=0))


# ---------------------------------------------------------------- 2. PID tuning

@dataclass(frozen=True)
class PidTrial:
    pid: PidSpec
    itae: float                                  # integral of t |r - y| dt at 0.5 kg [m s^2]


@dataclass(frozen=True)
class PidSearch:
    trials: tuple[PidTrial, ...]                 # best first
    seconds: float

    @property
    def pick(self) -> PidSpec:
        return self.trials[0].pid


def itae(result: SimulationResult, sample_time: float) -> float:
    """Integral of t |r - y| dt (rectangle rule); infinite for a run that diverged."""
    if result.diverged:
        return math.inf
    return float(np.sum(result.t * np.abs(result.r - result.y)) * sample_time)


def with_pid(plant: PlantSpec, pid: PidSpec) -> PlantSpec:
    return dataclasses.replace(plant, design=dataclasses.replace(plant.design, pid=pid))


def tune_pid(plant: PlantSpec, design: Design, log: Callable[[str], None] = lambda text: None) -> PidSearch:
    """PID_KP x PID_KI x PID_KD, derivative filtered at design.numdiff.cutoff; ITAE at MASSES[0]."""
    start = time.monotonic()
    cutoff = plant.design.numdiff_cutoff
    log(f"PID tuning: {len(PID_KP) * len(PID_KI) * len(PID_KD)} runs at {MASSES[0]:g} kg")
    trials = []
    for kp, ki, kd in itertools.product(PID_KP, PID_KI, PID_KD):
        pid = PidSpec(kp=kp, ki=ki, kd=kd, cutoff=cutoff)
        run = simulate(with_pid(plant, pid), design, "pid", parameter_overrides={MASS: MASSES[0]})
        trials.append(PidTrial(pid, itae(run, design.sample_time)))
    trials.sort(key=lambda trial: trial.itae)
    return PidSearch(tuple(trials), time.monotonic() - start)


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

@dataclass(frozen=True)
class StepMetrics:
    """Step-response figures of y from y(0) towards the command (times in s, errors in the output's unit)."""
    rise_time: float | None          # 10 % -> 90 % of the step; None if 90 % is never reached
    overshoot: float                 # (max y - command) / step, >= 0
    settling_time: float | None      # from which y stays within 2 % of the step; None if never
    steady_state_error: float        # command - mean y over the last 10 % of the run
    tracking_rms: float              # rms of y - y_m


def step_metrics(t: np.ndarray, y: np.ndarray, command: float, y_m: np.ndarray | None = None) -> StepMetrics:
    """The StepMetrics of y(t) from y[0] towards `command`; the rms against y_m when given (else NaN)."""
    step = command - y[0]
    progress = (y - y[0]) / step
    low, high = (np.flatnonzero(progress >= level) for level in RISE_BAND)
    rise = float(t[high[0]] - t[low[0]]) if high.size else None
    outside = np.flatnonzero(np.abs(y - command) > SETTLING_BAND * abs(step))
    if not outside.size:
        settling = float(t[0])
    elif outside[-1] + 1 < len(t):
        settling = float(t[outside[-1] + 1])
    else:
        settling = None
    tail = y[int(len(y) * (1 - FINAL_WINDOW)):]
    rms = float(np.sqrt(np.mean((y - y_m) ** 2))) if y_m is not None else math.nan
    return StepMetrics(rise, float(max(0.0, (np.max(progress) - 1.0))), settling,
                       float(command - np.mean(tail)), rms)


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
    pid_search: PidSearch
    numdiff_search: NumdiffSearch
    runs: dict[tuple[str, float], SimulationResult]          # (controller, mass) -> run
    truth: dict[tuple[str, float], np.ndarray]               # (estimator, mass) -> (N, 3) true y', y'', y'''
    quality: dict[str, EstimateQuality]                      # estimator -> its estimates at MASSES[0]
    true_b: dict[float, tuple[float, float]]                 # mass -> true plant's b along the TDO run
    true_b_region: dict[float, tuple[float, float]]          # mass -> true plant's b over the check region
    seconds: float = 0.0


CONTROLLERS = ("tdo", "numdiff", "pid")
ESTIMATORS = ("tdo", "numdiff")              # the loops that reconstruct the derivatives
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
    pid_search = tune_pid(plant, design, log)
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
    return Experiment(plant, design, checks, tdo_search, pid_search, numdiff_search, runs, truth, quality,
                      true_b, true_b_region, time.monotonic() - start)


# ---------------------------------------------------------------- 5. figures

def _save(figure, path: Path) -> None:
    """savefig through a temporary sibling and a rename."""
    handle = tempfile.NamedTemporaryFile("wb", delete=False, dir=path.parent, prefix=f".{path.name}.")
    try:
        with handle:
            figure.savefig(handle, format="png", dpi=100)
        os.chmod(handle.name, 0o644)
        os.replace(handle.name, path)
    except BaseException:
        Path(handle.name).unlink(missing_ok=True)
        raise


def _figure(rows: int, columns: int = 1, height: float = 2.6):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    figure = Figure(figsize=(8 if columns == 1 else 11, height * rows))
    FigureCanvasAgg(figure)
    return figure, figure.subplots(rows, columns, sharex=True, squeeze=False)


def step_figure(experiment: Experiment, mass: float, path: Path) -> None:
    """Figs. 4 and 6: the position of the three loops and the reference model; the valve command."""
    figure, axes = _figure(2, height=3.2)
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
    _save(figure, path)


def estimates_figure(experiment: Experiment, path: Path) -> None:
    """Fig. 5: velocity, acceleration and jerk reconstructed by differentiation and by the TDO at 0.5 kg."""
    figure, axes = _figure(3, 2)
    names = ("velocity [m/s]", "acceleration [m/s^2]", "jerk [m/s^3]")
    for column, controller in enumerate(("numdiff", "tdo")):
        run, truth = experiment.runs[controller, MASSES[0]], experiment.truth[controller, MASSES[0]]
        for row, name in enumerate(names):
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
    _save(figure, path)


FIGURES = ("fig4_pneumatic_500g.png", "fig5_pneumatic_estimates.png", "fig6_pneumatic_1000g.png")


# ---------------------------------------------------------------- 6. the report

def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value * 1e3:.0f}"


def _mm(value: float, digits: int = 2) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value * 1e3:.{digits}f}"


def _yes(flag: bool) -> str:
    return "yes" if flag else "no"


def _candidate_row(c: Candidate) -> str:
    rms = " / ".join(_mm(v) for v in c.tracking_rms) if c.tracking_rms else "-"
    return (f"| {c.tdc_delay_samples} | {c.tdo_delay_samples} | {c.observer_pole:g} | {c.alpha:g} | {c.b_hat:.3g} "
            f"| ({c.interval[0]:.4f}, {c.interval[1]:.3f}) | {c.margin:.2f} | {c.input_noise:.3f} | {rms} |")


def markdown(experiment: Experiment) -> list[str]:
    """The section of results/README.md: searches, the table, the comparison with the paper."""
    e, design = experiment, experiment.design
    search, pid_search, nd = e.tdo_search, e.pid_search, e.numdiff_search
    m0, m1 = MASSES
    step = e.runs["tdo", m0].r[0]
    metrics = {key: step_metrics(run.t, run.y, run.r[0], run.y_m) for key, run in e.runs.items()}
    reference = {mass: step_metrics(e.runs["tdo", mass].t, e.runs["tdo", mass].y_m, step) for mass in MASSES}
    b_lo, b_hi = search.b_range
    accepted = [c for c in search.candidates if c.accepted]
    margin_ok = [c for c in search.candidates if c.margin >= MIN_MARGIN]
    lo, hi = design.checks.stable_ratio_interval or (math.nan, math.nan)
    file_pid, q = e.plant.design.pid, e.plant.simulation.plant.quantization
    widest, widest_run = search.widest, search.widest_run
    paper = max((c for c in search.candidates if c.alpha == 0.8 and c.tdc_delay_samples == c.tdo_delay_samples == 1),
                key=lambda c: c.margin, default=None)
    paper_text = ("" if paper is None else
                  f" With d = ds = 1 and the paper's alpha = 0.8 the best margin is {paper.margin:.2f} (pole "
                  f"{paper.observer_pole:g}), with {_g3(paper.input_noise)} of noise at the valve.")
    lines = [
        "## The pneumatic servo (Sec. 5, Figs. 4-6), simulated",
        "",
        f"`{e.plant.file}`: the rodless cylinder with the standard model of Richer and Hurmuzlu (the paper's "
        "Liu and Bobrow model is not at hand; the assumed values are listed in the file's description). The analysis, "
        "the design checks and the generated code use its input-affine design model (the u > 0 flow paths, "
        "choked); the simulations use `simulation.plant`: both flow paths chosen by the sign of u, choked or "
        "subsonic, the valve saturating at +-1, end stops at the stroke, and the encoder rounding y to "
        f"{q * 1e3:g} mm. "
        f"The position is counted from the start (an incremental encoder), so the {step * 1e3:g} mm step starts "
        f"from 0. Relative degree {design.relative_degree}, Ts = {design.sample_time * 1e3:g} ms, "
        f"{e.plant.simulation.duration:g} s runs. The piston mass is {m0:g} kg, then {m1:g} kg with every controller "
        f"unchanged. This section took {e.seconds:.0f} s.",
        "",
        "### The TDC + TDO design, chosen with the design checks",
        "",
        f"b(x) of the design model over the check region is [{e.checks[m0].b_ratio_min * design.b_hat:.4g}, "
        f"{e.checks[m0].b_ratio_max * design.b_hat:.4g}] at {m0:g} kg and "
        f"[{e.checks[m1].b_ratio_min * design.b_hat:.4g}, "
        f"{e.checks[m1].b_ratio_max * design.b_hat:.4g}] at {m1:g} kg, so the loop must be stable for b over "
        f"[{b_lo:.4g}, {b_hi:.4g}], a factor {b_hi / b_lo:.3g}. The search (`search_tdo_designs` in "
        f"`toolchain/experiment.py`) tries d in {list(TDC_DELAYS)}, ds in {list(TDO_DELAYS)}, a triple observer "
        "pole in "
        f"{[int(p) for p in OBSERVER_POLES]} rad/s and alpha in {list(ALPHAS)}: {len(search.candidates)} designs. For "
        "each, `stable_ratio_intervals` (the exact discrete loop of toolchain.design) gives the widest stable "
        "interval of b/b_hat; b_hat goes to its geometric centre for that b range (3 significant digits); the "
        "margin is the factor by which b could leave the range, up or down, before the loop is unstable. The "
        "encoder noise at the valve is the standard deviation of u in the same linear loop when y carries white "
        f"noise of variance q^2/12 (q = {q * 1e3:g} mm), the worst over the b range. Accepted: margin >= "
        f"{MIN_MARGIN:g} (the true plant's b is smaller than the design model's near the supply pressure, below) and "
        f"noise <= {MAX_INPUT_NOISE:g}. {sum(c.margin >= 1 for c in search.candidates)} designs pass the check over "
        f"both masses (margin >= 1), {len(margin_ok)} with margin >= {MIN_MARGIN:g}, {len(accepted)} are accepted; "
        f"the {len(search.shortlist)} with the largest margin are simulated on the true plant at both masses and the "
        "smallest worst rms tracking error picks the design:",
        "",
        "| d | ds | observer pole | alpha | b_hat | stable b/b_hat | margin | noise std of u | rms \\|y - y_m\\| "
        f"[mm], {m0:g} / {m1:g} kg |",
        "|---:|---:|---:|---:|---:|---|---:|---:|---|",
        *(_candidate_row(c) for c in search.shortlist),
        "",
        "Wider stable intervals need faster observers, and faster observers carry more of the encoder's rounding "
        f"to the valve: the slowest observer pole with margin >= {MIN_MARGIN:g} is "
        f"{max((c.observer_pole for c in margin_ok), default=math.nan):g} rad/s. The largest margin of the grid, "
        f"{widest.margin:.2f} (d = {widest.tdc_delay_samples}, ds = {widest.tdo_delay_samples}, pole "
        f"{widest.observer_pole:g}, alpha {widest.alpha:g}), comes with {_g3(widest.input_noise)} of noise at the "
        f"valve; simulated at {m0:g} kg it gives rms \\|y - y_m\\| = {_mm(widest_run.tracking_rms)} mm with the valve "
        f"at a limit in {np.mean(np.abs(widest_run.u) >= 1):.0%} of the samples.{paper_text} "
        f"Search time {search.seconds:.0f} s.",
        "",
        f"The plant file's design: d = {design.tdc_delay_samples}, ds = {design.tdo_delay_samples}, "
        f"K = ({', '.join(f'{k:.4g}' for k in design.tdo_gains)}), alpha = {design.alpha:g}, b_hat = {design.b_hat:g}; "
        f"it is the search's pick: **{_yes(is_file_design(design, search.pick))}**. `iol-gen` generates it without "
        f"--force: its exact discrete loop is stable for b/b_hat in ({lo:.4f}, {hi:.4f}); over the check region "
        f"b/b_hat is [{e.checks[m0].b_ratio_min:.4f}, {e.checks[m0].b_ratio_max:.4f}] at {m0:g} kg (check "
        f"{_passed(e.checks[m0])}) and [{e.checks[m1].b_ratio_min:.4f}, {e.checks[m1].b_ratio_max:.4f}] at {m1:g} kg "
        f"(check {_passed(e.checks[m1])}).",
        "",
        "The true plant is not the design model. Its input gain d y'''/d u (for the sign of u applied) over the "
        f"check region spans [{e.true_b_region[m0][0]:.4g}, {e.true_b_region[m0][1]:.4g}] at {m0:g} kg "
        f"(b/b_hat [{e.true_b_region[m0][0] / design.b_hat:.4f}, {e.true_b_region[m0][1] / design.b_hat:.4f}]) and "
        f"[{e.true_b_region[m1][0]:.4g}, {e.true_b_region[m1][1]:.4g}] at {m1:g} kg "
        f"(b/b_hat [{e.true_b_region[m1][0] / design.b_hat:.4f}, {e.true_b_region[m1][1] / design.b_hat:.4f}]): "
        "the supply flow turns subsonic and vanishes as a chamber pressure approaches the supply pressure, which "
        "the choked design model does not see. Along the simulated TDO steps b/b_hat stays in "
        f"[{e.true_b[m0][0] / design.b_hat:.4f}, {e.true_b[m0][1] / design.b_hat:.4f}] ({m0:g} kg) and "
        f"[{e.true_b[m1][0] / design.b_hat:.4f}, {e.true_b[m1][1] / design.b_hat:.4f}] ({m1:g} kg): "
        f"{_inside_text(e.true_b, design.b_hat, (lo, hi))}",
        "",
        "### The comparison controllers",
        "",
        f"PID (`tune_pid`): u = kp e + ki int e + kd de/dt, e = r - y, the derivative filtered at {file_pid.cutoff:g} "
        f"rad/s (the differentiation cutoff), clipped to the valve range. Grid kp in {_list(PID_KP)}, ki in "
        f"{_list(PID_KI)}, kd in {_list(PID_KD)}; the smallest ITAE (integral of t \\|r - y\\| dt over "
        f"{e.plant.simulation.duration:g} s) of the simulated step on the true plant at {m0:g} kg wins; it is "
        f"kept for {m1:g} kg. Best five:",
        "",
        "| kp [1/m] | ki [1/(m s)] | kd [s/m] | ITAE [m s^2] |",
        "|---:|---:|---:|---:|",
        *(f"| {t.pid.kp:g} | {t.pid.ki:g} | {t.pid.kd:g} | {t.itae:.4g} |" for t in pid_search.trials[:5]),
        "",
        f"The plant file's `design.pid` (kp {file_pid.kp:g}, ki {file_pid.ki:g}, kd {file_pid.kd:g}, cutoff "
        f"{file_pid.cutoff:g}) is the pick: **{_yes(file_pid == pid_search.pick)}** ({pid_search.seconds:.0f} s).",
        "",
        *numdiff_lines(e),
        "",
        "### Step responses (Figs. 4 and 6)",
        "",
        f"{step * 1e3:g} mm step. Rise time {RISE_BAND[0]:.0%} -> {RISE_BAND[1]:.0%}; overshoot in % of the step; "
        f"settling: into +-{SETTLING_BAND:.0%} of the step for good; steady-state error: command - mean y over the "
        f"last {FINAL_WINDOW:.0%} of the run (one encoder count is {q * 1e3:g} mm); rms against the reference model "
        "y_m, the TDC loops' target (the PID has none).",
        "",
        "| mass | controller | rise [ms] | overshoot [%] | settling [ms] | steady-state error [mm] "
        "| rms \\|y - y_m\\| [mm] | max \\|u\\| |",
        "|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    for mass in MASSES:
        ref = reference[mass]
        lines.append(f"| {mass * 1e3:g} g | reference model | {_ms(ref.rise_time)} | {ref.overshoot * 100:.1f} | "
                     f"{_ms(ref.settling_time)} | {_mm(ref.steady_state_error, 3)} | - | - |")
        for controller in CONTROLLERS:
            m, run = metrics[controller, mass], e.runs[controller, mass]
            label = LABELS[controller] + (" (diverged)" if run.diverged else "")
            lines.append(f"| {mass * 1e3:g} g | {label} | {_ms(m.rise_time)} | {m.overshoot * 100:.1f} | "
                         f"{_ms(m.settling_time)} | {_mm(m.steady_state_error, 3)} | {_mm(m.tracking_rms)} | "
                         f"{run.max_abs_input:.2f} |")
    qn, qt = e.quality["numdiff"], e.quality["tdo"]
    lines += [
        "",
        "### Reconstructed derivatives (Fig. 5)",
        "",
        f"At {m0:g} kg, each loop's estimates against the true plant's derivatives along its own run; \"at rest\": "
        f"the standard deviation over the last {REST_WINDOW:g} s, where the piston has nearly stopped.",
        "",
        "| derivative | rms error: differentiation | rms error: TDO | at rest: differentiation (true) "
        "| at rest: TDO (true) |",
        "|---|---:|---:|---:|---:|",
        *(f"| {name} | {qn.rms_error[i]:.3g} | {qt.rms_error[i]:.3g} | "
          f"{qn.rest_std[i]:.3g} ({qn.true_rest_std[i]:.3g}) "
          f"| {qt.rest_std[i]:.3g} ({qt.true_rest_std[i]:.3g}) |"
          for i, name in enumerate(("velocity [m/s]", "acceleration [m/s^2]", "jerk [m/s^3]"))),
        "",
        f"The TDO's observer (triple pole {_observer_pole(design):.4g} rad/s) is "
        f"{abs(_observer_pole(design)) / nd.cutoff:.3g} times faster than the {nd.cutoff:g} rad/s differentiation "
        "filters, because the b range of the check demands it (above); it passes the encoder's rounding on to its "
        "acceleration and jerk estimates and, through u, to the valve, which in turn makes the true jerk of the TDO "
        "loop noisy. The differentiation loop, with its slow filters and a b_hat "
        f"{nd.b_hat / design.b_hat:.3g} times the TDO's, gives smooth estimates that lag the true derivatives. "
        f"The valve command over the same last {REST_WINDOW:g} s: std "
        + ", ".join(f"{_rest_std(e.runs[c, m], design.sample_time):.3f} ({LABELS[c]}, {m * 1e3:g} g)"
                    for m in MASSES for c in ("tdo", "numdiff"))
        + f"; the linear loop of the design check predicts at most {_file_design_noise(e):.3f} for the TDO: "
        "the simulated true plant is noisier at rest (the linear model leaves out friction and the sign-dependent "
        "flows).",
        "",
        *comparison(e, metrics),
        "",
        f"Figures: `{FIGURES[0]}` (Fig. 4: position and valve command at {m0 * 1e3:g} g), `{FIGURES[1]}` (Fig. 5: "
        "velocity, acceleration and jerk by differentiation and by the TDO, with the true plant's), "
        f"`{FIGURES[2]}` (Fig. 6: the same controllers at {m1 * 1e3:g} g).",
        "",
        "Reproduce: `make paper`, or this section alone: `python -m toolchain.experiment results/` (writes "
        "`results/pneumatic.md` and the three figures).",
    ]
    return lines


def numdiff_lines(e: Experiment) -> list[str]:
    """The numerical-differentiation loop: its exact discrete loop, its b_hat."""
    nd, design = e.numdiff_search, e.design

    def stability(ratios: tuple[float, float, float]) -> str:
        first, last, smallest = ratios
        if math.isfinite(first):
            return f"stable for b/b_hat from {first:.3g} to {last:.3g}"
        return (f"unstable for every b/b_hat in [{RATIO_SCAN[0]:g}, {RATIO_SCAN[1]:g}] (smallest spectral radius "
                f"{smallest:.6f})")
    faster = "; ".join(f"{cutoff:g} rad/s: {stability(ratios)}" for cutoff, ratios in nd.sweep.items())
    same = dict(nd.trials).get(design.b_hat)
    same_text = ("" if same is None else
                 f" With the TDO's b_hat it tracks with rms \\|y - y_m\\| = {_mm(same)} mm at {MASSES[0]:g} kg.")
    lines = [
        f"TDC with numerical differentiation (`design.numdiff.cutoff` = {nd.cutoff:g} rad/s: a Tustin low-pass after "
        "each backward difference; the paper does not give its structure). The design check covers the TDO loop; "
        f"the same exact discrete loop with the differentiator in place of the observer (`numdiff_loop_matrix`, "
        f"d = {design.tdc_delay_samples}) is {stability(nd.stable_ratios)} on y''' = b u, where the reference model's "
        f"fastest pole is {_fastest_pole(design):.3g} rad/s. With faster filters: {faster}.{same_text} A larger "
        "b_hat slows the time-delay estimation, which then cancels less of the plant's own damping (our reading "
        "of why it helps "
        "on the true plant); its b_hat is chosen like the PID's gains: the "
        f"smallest rms \\|y - y_m\\| at {MASSES[0]:g} kg over {_list(NUMDIFF_B_HAT_FACTORS)} times the TDO's b_hat "
        f"({nd.seconds:.0f} s):",
        "",
        "| b_hat | rms \\|y - y_m\\| [mm] |",
        "|---:|---:|",
        *(f"| {b:.4g} | {_mm(rms)} |" for b, rms in nd.trials),
        "",
        f"The numerical-differentiation loop runs with b_hat = {nd.b_hat:.4g}, everything else as the TDO design "
        "(an experiment-only choice: the plant file has one b_hat, the TDO's).",
    ]
    return lines


def _file_design_noise(e: Experiment) -> float:
    """input_noise of the plant file's design, the worst over the b range of both masses."""
    b_lo, b_hi = e.tdo_search.b_range
    quantization = e.plant.simulation.plant.quantization
    return max(input_noise(e.design, ratio, quantization)
               for ratio in np.geomspace(b_lo / e.design.b_hat, b_hi / e.design.b_hat, NOISE_RATIOS))


def _rest_std(run: SimulationResult, sample_time: float) -> float:
    """Std of the valve command over the last REST_WINDOW s."""
    return float(np.std(run.u[len(run.u) - int(round(REST_WINDOW / sample_time)):]))


def _list(values: Sequence[float]) -> str:
    return "[" + ", ".join(f"{v:g}" for v in values) + "]"


def _passed(checks: DesignChecks) -> str:
    return "passed" if checks.passed else "FAILED: " + " ".join(checks.failures)


def _observer_pole(design: Design) -> float:
    """The real part of the observer's poles (the roots of s^r - K_1 s^(r-1) - ... - K_r) nearest 0."""
    return float(np.max(np.roots([1.0, *(-k for k in design.tdo_gains)]).real))


def _g3(value: float | None) -> str:
    return "-" if value is None else f"{value:.3g}"


def _reference_poles(design: Design) -> np.ndarray:
    """Roots of s^r - a_mr s^(r-1) - ... - a_m1."""
    return np.roots([1.0, *(-a for a in reversed(design.reference_coefficients))])


def _fastest_pole(design: Design) -> float:
    return float(np.max(np.abs(_reference_poles(design))))


def _slowest_pole(design: Design) -> float:
    return float(np.min(np.abs(_reference_poles(design))))


def _inside_text(true_b: Mapping[float, tuple[float, float]], b_hat: float, interval: tuple[float, float]) -> str:
    lo, hi = interval
    outside = [mass for mass, (b_min, b_max) in true_b.items() if not (lo < b_min / b_hat and b_max / b_hat < hi)]
    if not outside:
        return "inside the design's stable interval throughout."
    return ("outside the design's stable interval at " + ", ".join(f"{m:g} kg" for m in outside)
            + " for part of the run.")


def comparison(e: Experiment, metrics: Mapping[tuple[str, float], StepMetrics]) -> list[str]:
    """The paper's statements about Figs. 4-6 against the simulation, each with its criterion."""
    m0, m1 = MASSES
    rise = {key: m.rise_time for key, m in metrics.items()}
    tdc = ("tdo", "numdiff")
    finite = all(rise[c, m0] is not None for c in CONTROLLERS)
    faster = finite and all(rise["pid", m0] < rise[c, m0] for c in tdc)
    ratio = max(rise[c, m0] / rise["pid", m0] for c in tdc) if finite else math.nan
    little = faster and ratio <= LITTLE_FASTER
    qn, qt = e.quality["numdiff"], e.quality["tdo"]
    smoother = all(qt.rest_std[i] < qn.rest_std[i] for i in range(3))
    pid0, pid1 = metrics["pid", m0], metrics["pid", m1]
    oscillates = pid1.overshoot > pid0.overshoot and _later(pid1.settling_time, pid0.settling_time)
    change = {c: metrics[c, m1].tracking_rms / metrics[c, m0].tracking_rms - 1 for c in tdc}
    calm = {c: metrics[c, m1].overshoot <= CALM_OVERSHOOT and _settling_change(metrics[c, m0], metrics[c, m1])
            <= BARELY_CHANGED for c in tdc}
    steady = {c: abs(change[c]) <= BARELY_CHANGED for c in tdc}
    return [
        "### The paper's statements against the simulation",
        "",
        "| statement (Sec. 5) | simulated | holds? |",
        "|---|---|---|",
        f"| At 500 g the three perform alike, PID rising a little faster | rise times "
        + ", ".join(f"{LABELS[c]} {_ms(rise[c, m0])} ms" for c in CONTROLLERS)
        + f"; the slower TDC loop takes {ratio:.3g} times the PID's (\"a little\": at most {LITTLE_FASTER:g} times). "
        f"The TDC loops follow the reference model, whose slowest pole ({-_slowest_pole(e.design):.3g} rad/s) sets "
        "their pace; the ITAE-tuned "
        f"PID drives the valve to its limit | PID faster: {_yes(faster)}; a little: {_yes(little)} |",
        f"| The TDO reconstructs velocity, acceleration and jerk smoothly; differentiation amplifies the encoder noise "
        "| at rest, std of the estimates (differentiation / TDO): "
        f"velocity {qn.rest_std[0]:.3g} / {qt.rest_std[0]:.3g} "
        f"m/s, acceleration {qn.rest_std[1]:.3g} / {qt.rest_std[1]:.3g} m/s^2, jerk {qn.rest_std[2]:.3g} / "
        f"{qt.rest_std[2]:.3g} m/s^3 | TDO smoother on all three: {_yes(smoother)} |",
        f"| At 1000 g the PID response becomes more oscillatory | overshoot {pid0.overshoot * 100:.1f} % -> "
        f"{pid1.overshoot * 100:.1f} %, settling {_ms(pid0.settling_time)} -> {_ms(pid1.settling_time)} ms "
        f"(criterion: both grow) | {_yes(oscillates)} |",
        "| The TDC loops barely change at 1000 g, little oscillation | "
        + "; ".join(f"{LABELS[c]}: overshoot {metrics[c, m0].overshoot * 100:.1f} -> "
                    f"{metrics[c, m1].overshoot * 100:.1f} %, "
                    f"settling {_ms(metrics[c, m0].settling_time)} -> {_ms(metrics[c, m1].settling_time)} ms, rms "
                    f"\\|y - y_m\\| {_mm(metrics[c, m0].tracking_rms)} -> {_mm(metrics[c, m1].tracking_rms)} mm "
                    f"({change[c]:+.0%})" for c in tdc)
        + f" (criteria: little oscillation = overshoot at most {CALM_OVERSHOOT:.0%} and settling within "
        f"{BARELY_CHANGED:.0%}; barely changed = rms within {BARELY_CHANGED:.0%}) | "
        + "; ".join(f"{LABELS[c]}: little oscillation {_yes(calm[c])}, barely changed {_yes(steady[c])}" for c in tdc)
        + " |",
    ]


def _later(a: float | None, b: float | None) -> bool:
    return (math.inf if a is None else a) > (math.inf if b is None else b)


def _settling_change(before: StepMetrics, after: StepMetrics) -> float:
    if before.settling_time is None or after.settling_time is None or before.settling_time == 0:
        return math.inf
    return abs(after.settling_time / before.settling_time - 1)


def write_experiment(results_dir: Path, log: Callable[[str], None] = lambda text: None) -> list[str]:
    """Run the experiment, write the Fig. 4, 5, 6 analogs into `results_dir`, return the README lines."""
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    plant, analysis = load_and_analyze(PLANT)
    experiment = run_experiment(plant, analysis, log)
    step_figure(experiment, MASSES[0], results_dir / FIGURES[0])
    estimates_figure(experiment, results_dir / FIGURES[1])
    step_figure(experiment, MASSES[1], results_dir / FIGURES[2])
    return markdown(experiment)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m toolchain.experiment", description=__doc__.splitlines()[0])
    parser.add_argument("results", type=Path, nargs="?", default=Path("results"), help="folder (default %(default)s)")
    args = parser.parse_args(argv)
    start = time.monotonic()
    lines = write_experiment(args.results, log=lambda text: print(f"experiment: {text}", file=sys.stderr, flush=True))
    write_file("\n".join(lines) + "\n", args.results / "pneumatic.md")
    print(f"wrote {args.results}/pneumatic.md and {', '.join(FIGURES)} ({time.monotonic() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
