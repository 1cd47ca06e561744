"""`make paper`: the simulation study of Lee and Chang (Sec. 4) rerun, written to results/ from scratch.

Figures 1 and 2 of the paper (TDO against numerical differentiation, without and with measurement
noise), a sweep of the noise amplitude, ERRATA.md's alpha sweep, and the stability finding of the
design check carried into a 60 s run: the steady state, the linearized loop there, and what the
simulation measures. Every number in results/README.md is computed by this run from the commands'
functions (simulate, the design checks, the reference); the text around them only fills them in.
The folder is built beside results/ and swapped in by renames, so it appears whole or not at all.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .analysis import Analysis
from .design import Design, closed_loop_matrix
from .experiment import write_experiment
from .loop import Mode, dominant_mode, loop_linearization, steady_state
from .pipeline import design_for, generate, load_and_analyze
from .report import analysis_json
from .simulate import SimulationResult, plot_result, simulate
from .spec import PlantSpec

PLANT = Path("plants/third_order.yaml")
NOISE_AMPLITUDES = (0.0, 0.001, 0.003, 0.01, 0.03, 0.1)       # uniform, +-A
FIGURE_2_NOISE = ("gaussian", 0.001)                          # the caption of Fig. 2: sigma = 0.001
ALPHAS = (0.8, 0.9, 0.95, 1.0)
LONG_RUN = 60.0                                               # [s]
REMEDY_B_HAT = 8.0                                            # inside the range the design check suggests
FOLLOWS = 0.05         # "follows y_d": max |y - y_m| below 5 % of the unit step
SLUGGISH = 1.05        # "sluggish": the 90 % rise time longer by more than 5 %
RISE = 0.9             # rise time: first sample where y has covered 90 % of the step


# ---------------------------------------------------------------- measurements

def with_simulation(plant: PlantSpec, **changes) -> PlantSpec:
    """The plant with simulation keys changed (duration, noise_kind, noise_amplitude, ...)."""
    return dataclasses.replace(plant, simulation=dataclasses.replace(plant.simulation, **changes))


def rise_time(t: np.ndarray, y: np.ndarray, command: float) -> float | None:
    """The first t_k at which y has covered RISE of the way from y(0) to the command; None if never."""
    reached = np.flatnonzero((y - y[0]) >= RISE * (command - y[0]))
    return float(t[reached[0]]) if reached.size else None


@dataclass(frozen=True)
class Growth:
    """The oscillation of y - y_m measured in a long run."""
    seconds: np.ndarray        # start of each one-second window
    amplitude: np.ndarray      # max |e - mean(e)| in each window
    window: tuple[float, float]    # where the growth was fitted [s]
    growth_rate: float         # least-squares slope of ln(amplitude) [1/s]
    frequency: float           # dominant frequency of e in the fitted window [rad/s]
    final_amplitude: float     # max |y - y_m| over the last 10 s


def measured_growth(error: np.ndarray, sample_time: float) -> Growth:
    """The growth of an oscillating error sampled every `sample_time`: fitted from the quietest
    second after the transient (t >= 2 s) to the first second where the amplitude (half the range
    within the second) exceeds a tenth of its value over the last 10 s."""
    per_second = int(round(1.0 / sample_time))
    windows = len(error) // per_second
    amplitude = np.array([np.ptp(error[k * per_second:(k + 1) * per_second]) / 2 for k in range(windows)])
    final = float(np.max(np.abs(error[-10 * per_second:])))
    start = 2 + int(np.argmin(amplitude[2:]))
    above = np.flatnonzero(amplitude[start:] > final / 10)
    end = start + int(above[0]) if above.size else windows - 1
    seconds = np.arange(windows, dtype=float)
    slope = float(np.polyfit(seconds[start:end + 1], np.log(amplitude[start:end + 1]), 1)[0])
    segment = error[start * per_second:(end + 1) * per_second]
    segment = segment - np.polyval(np.polyfit(np.arange(len(segment)), segment, 1), np.arange(len(segment)))
    padded = 16 * len(segment)
    spectrum = np.abs(np.fft.rfft(segment * np.hanning(len(segment)), padded))
    frequency = float(2 * np.pi * np.fft.rfftfreq(padded, sample_time)[np.argmax(spectrum)])
    return Growth(seconds, amplitude, (float(start), float(end + 1)), slope, frequency, final)


# ---------------------------------------------------------------- the study

@dataclass(frozen=True)
class Study:
    plant: PlantSpec
    design: Design
    b_text: str                          # b(x) as the analysis prints it
    operation_counts: dict
    figure_1: tuple[SimulationResult, SimulationResult]          # tdo, numdiff; no noise
    figure_2: tuple[SimulationResult, SimulationResult]          # tdo, numdiff; FIGURE_2_NOISE
    sweep: dict[float, tuple[SimulationResult, SimulationResult]]   # uniform amplitude -> (tdo, numdiff)
    alphas: dict[float, SimulationResult]
    long_tdo: SimulationResult
    long_numdiff: SimulationResult
    steady_x: np.ndarray
    steady_u: float
    steady_ratio: float                  # b(x*) / b_hat
    nominal_mode: Mode                   # the design check's loop y^(r) = b(x*) u
    linearized_mode: Mode                # the whole sampled loop linearized at x*
    growth: Growth
    remedy: Design                       # b_hat = REMEDY_B_HAT
    remedy_long: SimulationResult


def run_study(plant: PlantSpec, analysis: Analysis, log=lambda text: None) -> Study:
    """Every simulation of the study (about a minute)."""
    design = design_for(plant, analysis, force=True)
    counts = generate(plant, analysis, force=True).summary["operations_per_step"]
    pair = lambda p: (simulate(p, design, "tdo"), simulate(p, design, "numdiff"))
    log("figure 1 and the noise sweep")
    quiet = with_simulation(plant, noise_kind="uniform", noise_amplitude=0.0)
    sweep = {amplitude: pair(with_simulation(quiet, noise_amplitude=amplitude)) for amplitude in NOISE_AMPLITUDES}
    log("figure 2")
    kind, amplitude = FIGURE_2_NOISE
    figure_2 = pair(with_simulation(plant, noise_kind=kind, noise_amplitude=amplitude))
    log("alpha sweep")
    alphas = {alpha: simulate(quiet, dataclasses.replace(design, alpha=alpha), "tdo") for alpha in ALPHAS}
    log(f"{LONG_RUN:g} s runs")
    long_plant = with_simulation(quiet, duration=LONG_RUN)
    long_tdo, long_numdiff = pair(long_plant)

    tdo = sweep[0.0][0]
    command = plant.simulation.reference_value
    steady_x, steady_u = steady_state(plant, command, tdo.x[-1], float(tdo.u[-1]))
    b_function = analysis.b_function()
    b_star = float(b_function(steady_x[np.newaxis, :])[0])

    log("the remedy the design check suggests")
    tdc = dataclasses.replace(plant.design.tdc, b_hat=REMEDY_B_HAT)
    remedy_plant = dataclasses.replace(long_plant, design=dataclasses.replace(plant.design, tdc=tdc))
    remedy = design_for(remedy_plant, analysis, force=True)
    return Study(
        plant=plant, design=design, b_text=analysis_json(analysis)["b"], operation_counts=counts, figure_1=sweep[0.0], figure_2=figure_2, sweep=sweep,
        alphas=alphas, long_tdo=long_tdo, long_numdiff=long_numdiff, steady_x=steady_x, steady_u=steady_u,
        steady_ratio=b_star / design.b_hat,
        nominal_mode=dominant_mode(closed_loop_matrix(design, b_star), design.sample_time),
        linearized_mode=dominant_mode(loop_linearization(plant, design, steady_x, steady_u), design.sample_time),
        growth=measured_growth(long_tdo.y - long_tdo.y_m, design.sample_time),
        remedy=remedy, remedy_long=simulate(remedy_plant, remedy, "tdo"))


# ---------------------------------------------------------------- the report

def _g(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}g}"


def _verdict(holds: bool) -> str:
    return "**holds**" if holds else "**does not hold**"


def _run_cells(result: SimulationResult) -> str:
    rise = rise_time(result.t, result.y, float(result.r[0]))
    if result.diverged:
        return f"diverged at t = {result.t[-1]:.3g} s | | | |"
    return f"{result.tracking_rms:.4f} | {result.tracking_max:.4f} | {result.max_abs_input:.3g} | {_g(rise, 4)} |"


def _max_error(result: SimulationResult, start: int, stop: int) -> float:
    return float(np.max(np.abs((result.y - result.y_m)[start:stop])))


def _swing(result: SimulationResult, state: int, seconds: float, sample_time: float, before: float = 0.0) -> float:
    """Half the range of a state over `seconds`, ending `before` seconds ahead of the run's end."""
    per_second = int(round(1.0 / sample_time))
    stop = len(result.t) - int(before * per_second)
    return float(np.ptp(result.x[stop - int(seconds * per_second):stop, state])) / 2


def _ratio_text(intervals: Sequence[tuple[float, float]]) -> str:
    return " and ".join(f"({lo:.4g}, {hi:.4g})" for lo, hi in intervals) or "none"


def readme(study: Study) -> str:
    """results/README.md, every number from `study`."""
    s, design = study, study.design
    tdo0, num0 = s.figure_1
    tdo2, num2 = s.figure_2
    command = float(tdo0.r[0])
    rise = lambda result: rise_time(result.t, result.y, command)
    step = abs(command - tdo0.y[0])
    kind, sigma = FIGURE_2_NOISE
    intervals = design.checks.stable_ratio_intervals
    inside = any(lo < s.steady_ratio < hi for lo, hi in intervals)
    counts = s.operation_counts
    r = design.relative_degree
    per_second = int(round(1.0 / design.sample_time))
    remedy_tail = float(np.max(np.abs((s.remedy_long.y - s.remedy_long.y_m)[-10 * per_second:])))

    swing = lambda result, before: _swing(result, 1, 1.0, design.sample_time, before)
    follows = [not run.diverged and run.tracking_max < FOLLOWS * step for run in (tdo0, num0)]
    bounded = max(float(np.max(np.abs(run.x[:, 1:]))) for run in (tdo0, num0))
    sluggish = rise(num2) is not None and rise(num0) is not None and rise(num2) > SLUGGISH * rise(num0)
    tdo_increase, num_increase = tdo2.tracking_rms - tdo0.tracking_rms, num2.tracking_rms - num0.tracking_rms
    tdo_stable = [a for a, (run, _) in s.sweep.items() if not run.diverged]
    tdo_diverged = [a for a, (run, _) in s.sweep.items() if run.diverged]
    noise_claim = all(a in tdo_stable for a in NOISE_AMPLITUDES if a <= 0.03) and 0.1 in tdo_diverged
    a08, a09, a095, a1 = (s.alphas[a] for a in ALPHAS)
    alpha_claim = (not a08.diverged and a08.tracking_max < FOLLOWS * step and not a09.diverged
                   and a09.tracking_max > a08.tracking_max and a095.diverged and a1.diverged)
    growth = s.growth

    lines = [
        "# The paper's simulation study, rerun",
        "",
        "Written by `make paper` (`python -m toolchain.paper`). Every number below is computed "
        "in that run by iol-gen's own functions (`simulate`, the design checks, the CasADi reference); nothing is "
        "typed in by hand. Plant and design: `plants/third_order.yaml` (Lee and Chang, Sec. 4, Eq. 25: "
        f"Ts = {design.sample_time:g} s, a_m = {list(design.reference_coefficients)}, b_m = {design.reference_gain:g}, "
        f"b_hat = {design.b_hat:g}, L = {design.tdc_delay_samples} samples, K = {list(design.tdo_gains)}, "
        f"alpha = {design.alpha:g}, L* = {design.tdo_delay_samples} sample), a unit step from rest, "
        f"{s.plant.simulation.duration:g} s, the plant integrated by CVODES (abstol 1e-12, reltol 1e-10). "
        "Tracking error: y(t_k) - y_m(t_k), y_m the reference model's response; rise: the first time y "
        f"covers {RISE:.0%} of the step (the reference model itself: {_g(rise_time(tdo0.t, tdo0.y_m, command), 4)} s). "
        f"Numerical differentiation: the same TDC fed with backward differences through "
        f"{s.plant.design.numdiff_cutoff:g} rad/s first-order low-passes (the paper's comparison).",
        "",
        "## The paper's claims, point by point",
        "",
        "| claim (source) | measured | verdict |",
        "|---|---|---|",
        f"| Without noise both loops follow y_d (Fig. 1) | max \\|y - y_m\\| = {tdo0.tracking_max:.4f} (TDO), "
        f"{num0.tracking_max:.4f} (numerical differentiation); criterion: below {FOLLOWS:.0%} of the step "
        f"| {_verdict(all(follows))} |",
        f"| x2 and x3 stay bounded (Fig. 1) | largest \\|x2\\|, \\|x3\\| over both runs: {bounded:.3g}. "
        f"But x2 oscillates in the numerical-differentiation loop, and grows: half its range over the last "
        f"second {swing(num0, 0):.3f}, over the second before {swing(num0, 1):.3f} (TDO: {swing(tdo0, 0):.2g}) "
        f"| {_verdict(math.isfinite(bounded) and not (tdo0.diverged or num0.diverged))} over the 10 s |",
        f"| With noise the numerical-differentiation loop becomes sluggish (Fig. 2, {kind} noise sigma = {sigma:g}) "
        f"| {RISE:.0%} rise time {_g(rise(num0), 4)} s without noise, {_g(rise(num2), 4)} s with; criterion: "
        f"longer by more than {SLUGGISH - 1:.0%} (iol-gen's numerical differentiation: a first-order low-pass "
        f"after each backward difference; the paper does not give its structure). Its error grows instead: rms {num0.tracking_rms:.4f} -> "
        f"{num2.tracking_rms:.4f}, largest \\|u\\| {num0.max_abs_input:.3g} -> {num2.max_abs_input:.3g} "
        f"| {_verdict(sluggish)} |",
        f"| The TDO loop is barely affected by noise, less than numerical differentiation (Fig. 2, Sec. 6) "
        f"| rms error {tdo0.tracking_rms:.4f} -> {tdo2.tracking_rms:.4f} (+{tdo_increase:.4f}) against "
        f"{num0.tracking_rms:.4f} -> {num2.tracking_rms:.4f} (+{num_increase:.4f}); rise time "
        f"{_g(rise(tdo0), 4)} -> {_g(rise(tdo2), 4)} s; criterion: the smaller increase "
        f"| {_verdict(tdo_increase < num_increase)} |",
        f"| TDO stays stable for uniform noise up to about 0.03 and diverges at 0.1 (ERRATA.md) "
        f"| stable at {', '.join(f'{a:g}' for a in tdo_stable) or 'none'}; diverged at "
        f"{', '.join(f'{a:g}' for a in tdo_diverged) or 'none'} (table below) | {_verdict(noise_claim)} |",
        f"| alpha = 0.8 tracks well, 0.9 converges with a larger error, 0.95 and 1 diverge (ERRATA.md) "
        f"| max \\|y - y_m\\| {a08.tracking_max:.4f} (0.8), {a09.tracking_max:.4f} (0.9); "
        f"0.95: {'diverged at t = ' + format(a095.t[-1], '.3g') + ' s' if a095.diverged else 'converged'}; "
        f"1: {'diverged at t = ' + format(a1.t[-1], '.3g') + ' s' if a1.diverged else 'converged'} "
        f"| {_verdict(alpha_claim)} |",
        f"| The parameters satisfy the stability condition (Sec. 4, Theorem 1) | the exact discrete loop on "
        f"y^({r}) = b u is stable only for b/b_hat in {_ratio_text(intervals)}; at the y = {command:g} steady state "
        f"b/b_hat = {s.steady_ratio:.4f} ({'inside' if inside else 'outside'}): spectral radius "
        f"{s.nominal_mode.spectral_radius:.6f} on the nominal model, {s.linearized_mode.spectral_radius:.6f} for the "
        f"whole sampled loop linearized there | {_verdict(inside and s.linearized_mode.spectral_radius < 1)} |",
        f"| The TDO costs (3r+2) = {3 * r + 2} additions and (2r+3) = {2 * r + 3} multiplications per sample "
        f"(Sec. 3.1) | the generated observer: {counts['tdo_additions']} additions, "
        f"{counts['tdo_multiplications']} multiplications (the whole step: {counts['additions']} and "
        f"{counts['multiplications']}) | {_verdict(counts['tdo_additions'] <= 3 * r + 2 and counts['tdo_multiplications'] <= 2 * r + 3)} |",
        "",
        "## Figures",
        "",
        f"- `fig1_no_noise.png`: the analog of Fig. 1: y of both loops against y_m, x2, x3, u, and the "
        "estimated y' and y'' (the TDO's zhat_2 and w; the filtered differences).",
        f"- `fig2_noise.png`: the analog of Fig. 2, {kind} measurement noise with sigma = {sigma:g} (the caption's "
        "value; the text's \"magnitude 0.1\" is the last row of the sweep). y hardly shows it, but the noise "
        "excites the mode that is unstable at the steady state (last section): over the last 2 s, x2 swings by "
        f"+-{_swing(tdo2, 1, 2.0, design.sample_time):.3f} (TDO) and +-{_swing(num2, 1, 2.0, design.sample_time):.3f} "
        f"(numerical differentiation), against +-{_swing(tdo0, 1, 2.0, design.sample_time):.2g} and "
        f"+-{_swing(num0, 1, 2.0, design.sample_time):.3f} without noise.",
        f"- `fig3_stability_{LONG_RUN:g}s.png`: the {LONG_RUN:g} s runs: y - y_m, the TDO error's amplitude per "
        "second on a log scale against the growth predicted by the linearized loop, and u.",
        "",
        "## Tracking error against uniform measurement noise",
        "",
        f"Uniform noise in [-A, A] added to the measured y (seed {s.plant.simulation.noise_seed}), "
        f"{s.plant.simulation.duration:g} s. A loop that blows up stops where a value exceeds 1e6.",
        "",
        "| A | controller | rms \\|y - y_m\\| | max \\|y - y_m\\| | max \\|u\\| | rise [s] |",
        "|---:|---|---:|---:|---:|---:|",
    ]
    for amplitude, (tdo, numdiff) in s.sweep.items():
        lines.append(f"| {amplitude:g} | TDO | {_run_cells(tdo)}")
        lines.append(f"| {amplitude:g} | numerical differentiation | {_run_cells(numdiff)}")
    lines += [
        "",
        "## The observer's leak alpha (no noise)",
        "",
        "| alpha | rms \\|y - y_m\\| | max \\|y - y_m\\| | max \\|u\\| | rise [s] |",
        "|---:|---:|---:|---:|---:|",
    ]
    lines += [f"| {alpha:g} | {_run_cells(run)}" for alpha, run in s.alphas.items()]
    x_star = ", ".join(f"{name} = {value:.4f}" for name, value in zip(tdo0.state_names, s.steady_x))
    lines += [
        "",
        f"## Stability at the y = {command:g} steady state, and a {LONG_RUN:g} s run",
        "",
        f"The design check (`iol-gen generate plants/third_order.yaml --force`) finds the exact discrete loop of "
        f"TDC + TDO on y^({r}) = b u stable only for b/b_hat in {_ratio_text(intervals)}, not the textbook (0, 2). "
        f"The plant's b = {s.b_text} changes along the step:",
        "",
        f"- the steady state for y = {command:g} (Newton on f(x) + g(x) u = 0, h(x) = {command:g}): {x_star}, "
        f"u = {s.steady_u:.4f}; b/b_hat = {s.steady_ratio:.4f}, "
        f"{'inside' if inside else 'outside'} the stable interval;",
        f"- the check's nominal loop at that b: spectral radius {s.nominal_mode.spectral_radius:.6f} per sample, "
        f"a mode growing at {s.nominal_mode.growth_rate:.3f} 1/s and oscillating at {s.nominal_mode.frequency:.1f} rad/s;",
        f"- the whole sampled loop (the plant integrated over one sample and its Jacobian, the reference law) "
        f"linearized at the steady state: spectral radius {s.linearized_mode.spectral_radius:.6f}, growth "
        f"{s.linearized_mode.growth_rate:.3f} 1/s at {s.linearized_mode.frequency:.1f} rad/s (the nominal model "
        "leaves out how a(x) varies);",
        f"- the {LONG_RUN:g} s simulation: between t = {growth.window[0]:g} s and {growth.window[1]:g} s the error's "
        f"amplitude grows at {growth.growth_rate:.3f} 1/s (least squares on its logarithm), at "
        f"{growth.frequency:.1f} rad/s, from {growth.amplitude[int(growth.window[0])]:.2g} to "
        f"{growth.amplitude[int(growth.window[1]) - 1]:.2g}; then it saturates into a limit cycle of amplitude "
        f"{growth.final_amplitude:.4f} in y (max \\|y - y_m\\| over the last 10 s) with u swinging over "
        f"[{np.min(s.long_tdo.u[-10 * per_second:]):.2f}, {np.max(s.long_tdo.u[-10 * per_second:]):.2f}].",
        f"- numerical differentiation over the same {LONG_RUN:g} s: "
        + (f"diverged at t = {s.long_numdiff.t[-1]:.3g} s." if s.long_numdiff.diverged else
           f"max \\|y - y_m\\| over the last 10 s "
           f"{float(np.max(np.abs((s.long_numdiff.y - s.long_numdiff.y_m)[-10 * per_second:]))):.4f}."),
        f"- at t = {s.plant.simulation.duration:g} s, the end of the paper's runs, the TDO loop's oscillation has "
        f"an amplitude of {growth.amplitude[int(s.plant.simulation.duration) - 1]:.2g} in y (it needs "
        f"{math.log(10) / growth.growth_rate:.1f} s to grow tenfold): invisible in a 10 s plot. Measurement noise "
        "excites it from the start (Fig. 2 above)." if growth.growth_rate > 0 else "- no growth was measured.",
        "",
        f"The check's remedy: with b_hat = {REMEDY_B_HAT:g} (inside the range the check suggests) the check "
        f"{'passes' if s.remedy.checks.passed else 'still fails'} and the {LONG_RUN:g} s run "
        + ("diverges." if s.remedy_long.diverged else
           f"converges: max \\|y - y_m\\| over its last 10 s is {remedy_tail:.2g}, at the price of a larger "
           f"transient error (max over the first 10 s {_max_error(s.remedy_long, 0, 10 * per_second):.4f} "
           f"against {_max_error(s.long_tdo, 0, 10 * per_second):.4f} with b_hat = {design.b_hat:g})."),
        "",
    ]
    return "\n".join(lines)


def stability_figure(study: Study, path: Path) -> None:
    """The long runs: y - y_m, the per-second amplitude against the predicted growth, u."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(8, 8))
    FigureCanvasAgg(figure)
    error_axis, growth_axis, input_axis = figure.subplots(3, 1)
    for run, label, color in ((study.long_numdiff, "numerical differentiation", "tab:orange"),
                              (study.long_tdo, "TDO", "tab:blue")):
        error_axis.plot(run.t, run.y - run.y_m, label=label, linewidth=0.6, color=color)
        input_axis.plot(run.t, run.u, label=label, linewidth=0.6, color=color)
    growth = study.growth
    growth_axis.semilogy(growth.seconds + 0.5, growth.amplitude, "o", markersize=3, color="tab:blue",
                         label="TDO: amplitude per second")
    start, end = growth.window
    line = np.linspace(start, end, 20)
    anchor = growth.amplitude[int(start)]
    growth_axis.semilogy(line + 0.5, anchor * np.exp(study.linearized_mode.growth_rate * (line - start)), "k--",
                         label=f"linearized loop: {study.linearized_mode.growth_rate:.3f} 1/s")
    error_axis.set_ylabel("y - y_m")
    growth_axis.set_ylabel("amplitude of y - y_m")
    input_axis.set_ylabel("u")
    input_axis.set_xlabel("t [s]")
    for axis in (error_axis, growth_axis, input_axis):
        axis.grid(True, alpha=0.3)
        axis.legend(loc="best", fontsize="small")
    figure.suptitle(f"{LONG_RUN:g} s at b_hat = {study.design.b_hat:g}: b/b_hat = {study.steady_ratio:.3f} "
                    "at the steady state")
    figure.tight_layout()
    figure.savefig(path, format="png", dpi=100)


# ---------------------------------------------------------------- writing results/

def write_results(study: Study, target: Path,
                  more: Callable[[Path], list[str]] = lambda folder: []) -> None:
    """Build the folder beside `target`, then swap it in by renames (whole or not at all).

    `more(folder)` writes further figures into the folder and returns README lines to append
    (the pneumatic experiment of Sec. 5)."""
    target = Path(target).resolve()
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.new-", dir=target.parent))
    try:
        plot_result(list(study.figure_1), staging / "fig1_no_noise.png")
        plot_result(list(study.figure_2), staging / "fig2_noise.png")
        stability_figure(study, staging / f"fig3_stability_{LONG_RUN:g}s.png")
        extra = more(staging)
        (staging / "README.md").write_text(readme(study) + ("\n" + "\n".join(extra) + "\n" if extra else ""),
                                           encoding="utf-8")
        os.chmod(staging, 0o755)
        old = target.parent / f".{target.name}.old-{os.getpid()}"
        if target.exists():
            os.rename(target, old)
        try:
            os.rename(staging, target)
        except BaseException:
            if old.exists():
                os.rename(old, target)
            raise
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m toolchain.paper", description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=Path("results"), help="default %(default)s")
    args = parser.parse_args(argv)
    start = time.monotonic()
    plant, analysis = load_and_analyze(PLANT)
    log = lambda text: print(f"paper: {text}", file=sys.stderr, flush=True)  # noqa: E731
    study = run_study(plant, analysis, log=log)
    write_results(study, args.output, more=lambda folder: write_experiment(folder, log=log))
    print(f"wrote {args.output}/ in {time.monotonic() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
