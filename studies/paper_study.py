"""`make paper`: the simulation study of Lee and Chang (Sec. 4) rerun, written to results/ from scratch
with the pneumatic experiment of Sec. 5 (studies/pneumatic_experiment.py).

Figures 1 and 2 of the paper (TDO against numerical differentiation, without and with measurement
noise), a sweep of the noise amplitude, the alpha sweep of docs/algorithm.md, and the stability finding of the
design check carried into a 60 s run: the steady state, the linearized loop there, and what the
simulation measures. Every number in results/README.md is computed by this run from iol-gen's own
functions (simulate, the design checks, the reference, toolchain.metrics); templates/paper.md.jinja
only lays them out. The folder is written whole or not at all (toolchain.output.write_folder).

Run from the repository: python -m studies.paper_study [--output results]
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from toolchain.analysis import Analysis, analysis_json
from toolchain.closed_loop import DIVERGENCE_FACTOR
from toolchain.design import Design, closed_loop_matrix
from toolchain.loop import Mode, dominant_mode, loop_linearization, steady_state
from toolchain.metrics import Growth, measured_growth, rise_time
from toolchain.pipeline import design_for, generate, load_and_analyze
from toolchain.plant_model import CVODES_OPTIONS
from toolchain.simulation import SimulationResult, simulate
from toolchain.spec import PlantSpec

from . import pneumatic_experiment
from .report import PLANTS, REPOSITORY, figure_axes, png, relative, render, result_png, write_results

PLANT = PLANTS / "third_order.yaml"
NOISE_AMPLITUDES = (0.0, 0.001, 0.003, 0.01, 0.03, 0.1)       # uniform, +-A
FIGURE_2_NOISE = ("gaussian", 0.001)                          # the caption of Fig. 2: sigma = 0.001
ALPHAS = (0.8, 0.9, 0.95, 1.0)         # docs/algorithm.md: 0.8 tracks, 0.9 converges with a larger error, 0.95 and 1 diverge
ERRATA_NOISE = (0.03, 0.1)             # docs/algorithm.md: TDO stable for uniform noise up to about 0.03, diverged at 0.1
LONG_RUN = 60.0                                               # [s]
REMEDY_B_HAT = 8.0                                            # inside the range the design check suggests
FOLLOWS = 0.05         # "follows y_d": max |y - y_m| below 5 % of the unit step
SLUGGISH = 1.05        # "sluggish": the 90 % rise time longer by more than 5 %
RISE = 0.9             # rise time: first sample where y has covered 90 % of the step
TAIL = 10.0            # [s] "the last 10 s" of the long runs
FIGURES = ("fig1_no_noise.png", "fig2_noise.png", f"fig3_stability_{LONG_RUN:g}s.png")


def with_simulation(plant: PlantSpec, **changes) -> PlantSpec:
    """The plant with simulation keys changed (duration, noise_kind, noise_amplitude, ...)."""
    return dataclasses.replace(plant, simulation=dataclasses.replace(plant.simulation, **changes))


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
    pair = lambda p: (simulate(p, design, "tdo"), simulate(p, design, "numdiff"))  # noqa: E731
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
    b_star = float(analysis.b_function()(steady_x[np.newaxis, :])[0])

    log("the remedy the design check suggests")
    tdc = dataclasses.replace(plant.design.tdc, b_hat=REMEDY_B_HAT)
    remedy_plant = dataclasses.replace(long_plant, design=dataclasses.replace(plant.design, tdc=tdc))
    remedy = design_for(remedy_plant, analysis, force=True)
    return Study(
        plant=plant, design=design, b_text=analysis_json(analysis)["b"], operation_counts=counts,
        figure_1=sweep[0.0], figure_2=figure_2, sweep=sweep, alphas=alphas, long_tdo=long_tdo,
        long_numdiff=long_numdiff, steady_x=steady_x, steady_u=steady_u, steady_ratio=b_star / design.b_hat,
        nominal_mode=dominant_mode(closed_loop_matrix(design, b_star), design.sample_time),
        linearized_mode=dominant_mode(loop_linearization(plant, design, steady_x, steady_u), design.sample_time),
        growth=measured_growth(long_tdo.y - long_tdo.y_m, design.sample_time),
        remedy=remedy, remedy_long=simulate(remedy_plant, remedy, "tdo"))


# ---------------------------------------------------------------- the numbers of the report

def run_numbers(result: SimulationResult) -> dict:
    """One run's row: diverged (and where), rms and max |y - y_m|, max |u|, the time to RISE of the step."""
    return {"diverged": result.diverged, "end": float(result.t[-1]), "rms": result.tracking_rms,
            "max": result.tracking_max, "max_u": result.max_abs_input,
            "rise": rise_time(result.t, result.y, float(result.r[0]), high=RISE)}


def _samples(seconds: float, sample_time: float) -> int:
    return int(seconds * round(1.0 / sample_time))


def _max_error(result: SimulationResult, samples: slice) -> float:
    return float(np.max(np.abs((result.y - result.y_m)[samples])))


def _swing(result: SimulationResult, seconds: float, sample_time: float, before: float = 0.0) -> float:
    """Half the range of x2 over `seconds`, ending `before` seconds ahead of the run's end."""
    stop = len(result.t) - _samples(before, sample_time)
    return float(np.ptp(result.x[stop - _samples(seconds, sample_time):stop, 1])) / 2


def setup_numbers(s: Study) -> dict:
    """The plant, the design and the run conditions."""
    design, simulation = s.design, s.plant.simulation
    command = float(s.figure_1[0].r[0])
    return {"plant_file": relative(PLANT), "sample_time": design.sample_time,
            "a_m": list(design.reference_coefficients), "b_m": design.reference_gain, "b_hat": design.b_hat,
            "tdc_delay": design.tdc_delay_samples, "tdo_gains": list(design.tdo_gains), "alpha": design.alpha,
            "tdo_delay": design.tdo_delay_samples, "duration": simulation.duration,
            "abstol": CVODES_OPTIONS["abstol"], "reltol": CVODES_OPTIONS["reltol"], "rise_level": RISE,
            "model_rise": rise_time(s.figure_1[0].t, s.figure_1[0].y_m, command, high=RISE),
            "numdiff_cutoff": s.plant.design.numdiff_cutoff, "command": command,
            "relative_degree": design.relative_degree, "intervals": list(design.checks.stable_ratio_intervals),
            "noise_seed": simulation.noise_seed, "divergence_factor": DIVERGENCE_FACTOR,
            "noise_kind": FIGURE_2_NOISE[0], "sigma": FIGURE_2_NOISE[1], "largest_noise": max(NOISE_AMPLITUDES),
            "long_run": LONG_RUN, "figures": FIGURES}


def claim_numbers(s: Study) -> dict:
    """What the table of the paper's claims measures, and each claim's verdict."""
    (tdo0, num0), (tdo2, num2), ts = s.figure_1, s.figure_2, s.design.sample_time
    runs = {"tdo0": run_numbers(tdo0), "num0": run_numbers(num0), "tdo2": run_numbers(tdo2),
            "num2": run_numbers(num2)}
    step = abs(float(tdo0.r[0]) - tdo0.y[0])
    tracks = lambda run: not run.diverged and run.tracking_max < FOLLOWS * step  # noqa: E731
    # Fig. 1: both loops follow y_m, x2 and x3 stay bounded
    bounded = max(float(np.max(np.abs(run.x[:, 1:]))) for run in (tdo0, num0))
    fig1 = {"follows": FOLLOWS, "follows_holds": tracks(tdo0) and tracks(num0), "bounded": bounded,
            "bounded_holds": math.isfinite(bounded) and not (tdo0.diverged or num0.diverged),
            "swing_num_last": _swing(num0, 1.0, ts), "swing_num_before": _swing(num0, 1.0, ts, before=1.0),
            "swing_tdo_last": _swing(tdo0, 1.0, ts)}
    # Fig. 2: numerical differentiation sluggish with noise, TDO less affected
    rises = (runs["num0"]["rise"], runs["num2"]["rise"])
    fig2 = {"sluggish_factor": SLUGGISH, "sluggish_holds": None not in rises and rises[1] > SLUGGISH * rises[0],
            "tdo_increase": tdo2.tracking_rms - tdo0.tracking_rms,
            "num_increase": num2.tracking_rms - num0.tracking_rms}
    # docs/algorithm.md: the noise amplitude and alpha where the TDO loop diverges
    stable = [a for a, (run, _) in s.sweep.items() if not run.diverged]
    diverged = [a for a, (run, _) in s.sweep.items() if run.diverged]
    a08, a09, a095, a1 = (s.alphas[a] for a in ALPHAS)
    errata = {"stable": stable, "diverged": diverged, "errata_noise": ERRATA_NOISE,
              "noise_holds": (all(a in stable for a in NOISE_AMPLITUDES if a <= ERRATA_NOISE[0])
                              and ERRATA_NOISE[1] in diverged),
              "alphas": [{"alpha": alpha, **run_numbers(s.alphas[alpha])} for alpha in ALPHAS],
              "alpha_holds": (tracks(a08) and not a09.diverged and a09.tracking_max > a08.tracking_max
                              and a095.diverged and a1.diverged)}
    # Sec. 3.1: the observer's operations per sample
    r, counts = s.design.relative_degree, s.operation_counts
    budget = (3 * r + 2, 2 * r + 3)
    cost = {"budget": budget, "counts": counts,
            "counts_hold": counts["tdo_additions"] <= budget[0] and counts["tdo_multiplications"] <= budget[1]}
    return {**runs, **fig1, **fig2, **errata, **cost}


def stability_numbers(s: Study) -> dict:
    """The steady state, its modes, the long runs and the remedy."""
    ts, growth = s.design.sample_time, s.growth
    last, first = slice(-_samples(TAIL, ts), None), slice(0, _samples(TAIL, ts))
    return {
        "ratio": s.steady_ratio,
        "inside": any(lo < s.steady_ratio < hi for lo, hi in s.design.checks.stable_ratio_intervals),
        "nominal": s.nominal_mode, "linearized": s.linearized_mode, "b_text": s.b_text,
        "x_star": list(zip(s.figure_1[0].state_names, s.steady_x.tolist())), "u_star": s.steady_u,
        "growth": growth, "tail": TAIL, "growth_from": growth.amplitude[int(growth.window[0])],
        "growth_to": growth.amplitude[int(growth.window[1]) - 1],
        "u_range": (float(np.min(s.long_tdo.u[last])), float(np.max(s.long_tdo.u[last]))),
        "numdiff_long": run_numbers(s.long_numdiff), "numdiff_long_tail": _max_error(s.long_numdiff, last),
        "at_duration": growth.amplitude[int(s.plant.simulation.duration) - 1],
        "tenfold": math.log(10) / growth.growth_rate if growth.growth_rate > 0 else None,
        "remedy_b_hat": REMEDY_B_HAT, "remedy_passed": s.remedy.checks.passed,
        "remedy_diverged": s.remedy_long.diverged, "remedy_tail": _max_error(s.remedy_long, last),
        "remedy_transient": _max_error(s.remedy_long, first), "file_transient": _max_error(s.long_tdo, first),
        "noise_swing": {"tdo2": _swing(s.figure_2[0], 2.0, ts), "num2": _swing(s.figure_2[1], 2.0, ts),
                        "tdo0": _swing(s.figure_1[0], 2.0, ts), "num0": _swing(s.figure_1[1], 2.0, ts)}}


def report_numbers(s: Study) -> dict:
    """Everything templates/paper.md.jinja prints."""
    return {**setup_numbers(s), "claims": claim_numbers(s), "stability": stability_numbers(s),
            "sweep": [{"amplitude": a, "tdo": run_numbers(tdo), "numdiff": run_numbers(numdiff)}
                      for a, (tdo, numdiff) in s.sweep.items()]}


# ---------------------------------------------------------------- figure 3 and results/

def stability_figure(study: Study) -> bytes:
    """The long runs: y - y_m, the per-second amplitude against the predicted growth, u."""
    figure, axes = figure_axes(3, height=8 / 3, sharex=False)
    error_axis, growth_axis, input_axis = axes[:, 0]
    for run, label, color in ((study.long_numdiff, "numerical differentiation", "tab:orange"),
                              (study.long_tdo, "TDO", "tab:blue")):
        error_axis.plot(run.t, run.y - run.y_m, label=label, linewidth=0.6, color=color)
        input_axis.plot(run.t, run.u, label=label, linewidth=0.6, color=color)
    growth, rate = study.growth, study.linearized_mode.growth_rate
    growth_axis.semilogy(growth.seconds + 0.5, growth.amplitude, "o", markersize=3, color="tab:blue",
                         label="TDO: amplitude per second")
    start, end = growth.window
    line = np.linspace(start, end, 20)
    anchor = growth.amplitude[int(start)]
    growth_axis.semilogy(line + 0.5, anchor * np.exp(rate * (line - start)), "k--",
                         label=f"linearized loop: {rate:.3f} 1/s")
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
    return png(figure)


def study_files(study: Study) -> dict[str, str | bytes]:
    """The paper study's part of results/: its three figures and its section of README.md."""
    return {FIGURES[0]: result_png(study.figure_1), FIGURES[1]: result_png(study.figure_2),
            FIGURES[2]: stability_figure(study), "README.md": render("paper.md.jinja", report_numbers(study))}


def results_files(log: Callable[[str], None]) -> dict[str, str | bytes]:
    """All of results/: the study, then the pneumatic experiment, README.md holding both sections."""
    files = study_files(run_study(*load_and_analyze(PLANT), log=log))
    pneumatic = pneumatic_experiment.experiment_files(log=log)
    files["README.md"] += "\n" + pneumatic.pop("README.md")
    return {**files, **pneumatic}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m studies.paper_study", description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=REPOSITORY / "results", help="default results/")
    return write_results("paper", results_files, parser.parse_args(argv).output)


if __name__ == "__main__":
    sys.exit(main())
