"""Closed-loop simulation of a square MIMO plant: the plant integrated by CasADi, the controller sampled every Ts.

The conventions of toolchain.simulation, output by output: samples k = 0 .. N-1 at t_k = k Ts; y_i(t_k) measured
(plus noise, then quantized), the input vector u_k computed and held over [t_k, t_k+1). The start is bumpless:
every controller starts at rest at y0 = h(x(0)) with the steady-state input vector u0 of the initial state
(f(x0) + sum_j g_j(x0) u0_j = 0 on the design model, least squares; u0 = 0, and the result says why, where no
constant input holds x0). Output i's command is simulation.reference seen as a single-output one
(spec.channel_simulation) starting from y0_i, and its reference model y_m,i starts at y0_i too.

Controllers: 'tdo' (the CasADi reference of the MIMO law, toolchain.mimo.reference), 'numdiff' (the same TDC
fed with filtered backward differences of each output), 'pid' (output i's PID drives input i, design.pid), or
any `step(y, r) -> list` (the generated C or Python). With the RK4 integrator the three run in the compiled loop
of toolchain.fastloop (the whole run in one call); CVODES and the generated code run the per-sample loop.
"""
from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import casadi as ca
import numpy as np

from ..closed_loop import (CONTROLLERS, DIVERGENCE_FACTOR, MAX_STEPS, Controller, FilteredDerivatives, Pid, at_limit,
                           clip, closed_loop_run, measurement_noise, quantizer, sample_count, sampler, settle_tolerance,
                           tail_swing, write_columns)
from ..commands import command, initial_state
from ..design import json_number
from ..fastloop import fits
from ..output import write_file
from ..plant_model import output_function, plant_function
from ..reference import reference_model_response
from ..spec import PlantSpec, channel_simulation
from .design import MimoDesign
from .loop import equilibrium_inputs
from .reference import law_estimates, mimo_law_initial_state, mimo_law_layout, mimo_reference_law


@dataclass(frozen=True, eq=False)
class MimoSimulationResult:
    """One closed-loop run of a MIMO plant; arrays have one row per sample run, a column per output or input."""
    controller: str
    diverged: bool
    tracking_rms: float                       # the largest of tracking_rms_per_output
    tracking_max: float                       # the largest of tracking_max_per_output
    tracking_rms_per_output: tuple[float, ...]    # rms of y_i(t_k) - y_m,i(t_k)
    tracking_max_per_output: tuple[float, ...]
    final_output: tuple[float, ...]           # y at the last sample run, per output
    max_abs_input: tuple[float, ...]          # per input
    samples: int
    settled: bool                             # not diverged, and every output's swing within its tolerance
    settle_swing: tuple[float, ...]           # max - min of y_i - y_m,i over the last tenth of the run
    settle_tolerance: tuple[float, ...]       # 1 % of output i's command range (of |y0_i| if it does not move)
    saturated_fraction: float                 # share of the samples with some input at one of its limits
    start_output: tuple[float, ...]           # y0: every controller started at rest there ...
    start_input: tuple[float, ...]            # ... with u0 held (0 where x(0) has no steady-state input)
    start_note: str
    t: np.ndarray                             # (N,)
    r: np.ndarray                             # (N, m) commands
    y: np.ndarray                             # (N, m) true outputs h(x)
    y_measured: np.ndarray                    # (N, m) what the controller saw
    y_m: np.ndarray                           # (N, m) reference-model outputs
    u: np.ndarray                             # (N, m) applied inputs
    x: np.ndarray                             # (N, n)
    derivative_estimates: np.ndarray          # (N, E): per output its estimates (estimate_names)
    estimate_names: tuple[str, ...]
    state_names: tuple[str, ...]
    output_names: tuple[str, ...]
    input_names: tuple[str, ...]


# ---------------------------------------------------------------- the controllers (vectors of m)

class _MimoReferenceTdo(Controller):
    """The CasADi reference of the MIMO law; estimates per output: zhat_i,1 .. zhat_i,r_i at k, w_i,k."""

    def __init__(self, design: MimoDesign):
        self.design = design
        self.law = mimo_reference_law(design)
        self.layout = mimo_law_layout(design)
        self.state = np.zeros(self.layout.size)

    def start(self, y0, u0) -> None:
        self.state = mimo_law_initial_state(self.design, y0, u0)

    def step(self, y, r) -> np.ndarray:
        u, next_state = self.law(self.state, y, r)
        next_state = next_state.full().ravel()
        self.estimates = law_estimates(self.layout, self.state, next_state)
        self.state = next_state
        return u.full().ravel()


class _MimoNumericalDifferentiation(Controller):
    """The MIMO TDC, u_k = u_{k-d} + B_hat^-1 (-v_top,k-d + v_k), fed with FilteredDerivatives of each output
    (order r_i): v_i,r_i plays the role of w_i. Estimates per output: v_i,0 .. v_i,r_i."""

    def __init__(self, design: MimoDesign, cutoff: float):
        self.design = design
        self.derivatives = [FilteredDerivatives(channel.relative_degree, cutoff, design.sample_time)
                            for channel in design.channels]
        m, d = design.num_outputs, design.tdc_delay_samples
        self.b_hat_inverse = np.array(design.b_hat_inverse)
        self.u_past = [np.zeros(m)] * d                          # u_past[j] = u_{k-1-j}
        self.top_past = [np.zeros(m)] * d                        # v_top at k-1-j

    def start(self, y0, u0) -> None:
        self.u_past = [_clip_inputs(np.asarray(u0, dtype=float), self.design.input_limits)] * len(self.u_past)

    def step(self, y, r) -> np.ndarray:
        design, d = self.design, self.design.tdc_delay_samples
        signals = [derivatives.step(float(y_i)) for derivatives, y_i in zip(self.derivatives, y)]
        model = np.array([sum(a * s for a, s in zip(channel.reference_coefficients, signal))
                          + channel.reference_gain * float(r_i)
                          for channel, signal, r_i in zip(design.channels, signals, r)])
        top = np.array([signal[-1] for signal in signals])
        u = _clip_inputs(self.u_past[d - 1] + self.b_hat_inverse @ (-self.top_past[d - 1] + model), design.input_limits)
        self.u_past = [u] + self.u_past[:-1]
        self.top_past = [top] + self.top_past[:-1]
        self.estimates = tuple(value for signal in signals for value in signal)
        return u


class _MimoPid(Controller):
    """One PID per output: output i's PID (design.pid[i]) drives input i, clipped to input i's limits."""

    def __init__(self, pids, design: MimoDesign):
        limits = design.input_limits or (None,) * design.num_outputs
        self.loops = [Pid(pid, design.sample_time, limit) for pid, limit in zip(pids, limits)]

    def start(self, y0, u0) -> None:
        for loop, y_i, u_i in zip(self.loops, y0, u0):
            loop.start(y_i, u_i)

    def step(self, y, r) -> np.ndarray:
        return np.array([loop.step(float(y_i), float(r_i)) for loop, y_i, r_i in zip(self.loops, y, r)])


class _MimoExternal(Controller):
    def __init__(self, step: Callable[[list, list], Sequence[float]], start: Callable[[list, list], None] | None):
        self._step = step
        self._start = start

    def start(self, y0, u0) -> None:
        if self._start is not None:
            self._start(list(map(float, y0)), list(map(float, u0)))

    def step(self, y, r) -> np.ndarray:
        return np.array(self._step([float(v) for v in y], [float(v) for v in r]), dtype=float)


def _clip_inputs(u: np.ndarray, limits: Sequence[tuple[float, float]] | None) -> np.ndarray:
    return u if limits is None else np.array([clip(float(u_j), pair) for u_j, pair in zip(u, limits)])


def _mimo_controller(plant: PlantSpec, design: MimoDesign, controller: str) -> Controller:
    if controller == "tdo":
        return _MimoReferenceTdo(design)
    if plant.design is None:
        raise plant.error("design", f"the {controller} controller needs the design block")
    if controller == "numdiff":
        return _MimoNumericalDifferentiation(design, plant.design.numdiff_cutoff)
    if plant.design.pid is None:
        raise plant.error("design.pid", "the pid controller needs design.pid (one block for every output or a list "
                                        "with one per output; output i's PID drives input i)")
    return _MimoPid(plant.design.pid, design)


# ---------------------------------------------------------------- the start and the verdicts

def steady_inputs(plant: PlantSpec, x: np.ndarray) -> np.ndarray | None:
    """The input vector u with f(x) + G(x) u = 0 on the design model (G: one column g_j per input), least squares
    (mimo.loop.equilibrium_inputs); None where no constant input holds x at rest."""
    xs, us = ca.SX.sym("x", len(plant.states)), ca.SX.sym("u", len(plant.inputs))
    xdot = plant_function(plant)(xs, us)
    f, g = (np.array(v, dtype=float) for v in
            ca.Function("affine", [xs], [ca.substitute(xdot, us, ca.DM.zeros(len(plant.inputs))),
                                         ca.jacobian(xdot, us)])(x))
    return equilibrium_inputs(f.ravel(), g)


def input_limits_per_input(design: MimoDesign, plant: PlantSpec) -> list[list[tuple[float, float]]]:
    """Per input j, the limits its applied value meets: the controller's clipping and the simulated actuator's."""
    true_plant = plant.simulation.plant
    sources = [design.input_limits, true_plant.input_limits if true_plant is not None else None]
    return [[pairs[j] for pairs in sources if pairs is not None] for j in range(design.num_outputs)]


def estimate_names(plant: PlantSpec, design: MimoDesign, controller: str) -> tuple[str, ...]:
    """Per output: NAME_est, d1NAME_est, ... up to d{r_i}NAME_est (tdo: zhat and w; numdiff: v_0 .. v_r); pid: none."""
    if controller == "pid":
        return ()
    return tuple(f"{out}_est" if k == 0 else f"d{k}{out}_est"
                 for out, channel in zip(plant.outputs, design.channels) for k in range(channel.relative_degree + 1))


# ---------------------------------------------------------------- the run

def simulate_mimo(plant: PlantSpec, design: MimoDesign, controller: str = "tdo", noise_amplitude: float | None = None,
                  parameter_overrides: Mapping[str, float] | None = None,
                  step: Callable[[list, list], Sequence[float]] | None = None,
                  progress: Callable[[float], None] | None = None, max_steps: int = MAX_STEPS,
                  start: Callable[[list, list], None] | None = None) -> MimoSimulationResult:
    """Run the closed loop of a MIMO plant over simulation.duration (the arguments of toolchain.simulation.simulate;
    `step(y, r) -> u` and `start(y0, u0)` take and give lists of m numbers).

    Measurement noise: simulation.noise on every output, output i's drawn with the seed noise.seed + i (output 0's
    is the single-output run's). Quantization: the same step on every output.
    """
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}, got {controller!r}")
    simulation = plant.simulation
    samples = sample_count(plant, design.sample_time, max_steps)
    m = design.num_outputs
    law = _MimoExternal(step, start) if step is not None else _mimo_controller(plant, design, controller)
    compiled = step is None and fits(plant, controller, simulation.integrator)    # the run in one compiled call
    sample = None if compiled else sampler(plant, design.sample_time, simulation.integrator, simulation.substeps,
                                           parameter_overrides)

    amplitude = simulation.noise_amplitude if noise_amplitude is None else noise_amplitude
    noise = np.column_stack([measurement_noise(simulation.noise_kind, amplitude, simulation.noise_seed + i, samples)
                             for i in range(m)])
    x = initial_state(plant)
    y = output_function(plant, parameter_overrides, simulated=True)(x).full().ravel()
    u0 = steady_inputs(plant, x)
    start_note = "" if u0 is not None else ("the initial state is not an equilibrium of the design model (no "
                                            "constant input holds it): the controller starts with u0 = 0")
    start_input = np.zeros(m) if u0 is None else u0
    law.start(y, start_input)
    channels = [channel_simulation(simulation, i) for i in range(m)]
    r = np.column_stack([command(channels[i], design.sample_time, samples, float(y[i])) for i in range(m)])
    with np.errstate(invalid="ignore"):
        bound = DIVERGENCE_FACTOR * (1.0 + float(np.max(np.abs(r))))
    quantize = quantizer(simulation.plant.quantization if simulation.plant is not None else None)
    xs, ys, measured, us, estimates, run, diverged = closed_loop_run(
        plant, design, controller, parameter_overrides, law, sample, x, y, start_input, r, noise, quantize, bound,
        progress)

    r, y, u = r[:run], ys[:run], us[:run]
    with np.errstate(over="ignore", invalid="ignore"):           # a diverged run's numbers may overflow
        y_m = np.column_stack([reference_model_response(channel, r[:, i], y[0, i], design.sample_time)
                               for i, channel in enumerate(design.channels)])
        error = y - y_m
        rms = tuple(float(np.sqrt(np.mean(error[:, i] ** 2))) for i in range(m))
        largest = tuple(float(np.max(np.abs(error[:, i]))) for i in range(m))
        swing = tuple(tail_swing(error[:, i]) for i in range(m))
    tolerance = tuple(settle_tolerance(channels[i], float(y[0, i])) for i in range(m))
    limited = np.zeros(run, dtype=bool)
    for j, limits in enumerate(input_limits_per_input(design, plant)):
        limited |= at_limit(u[:, j], limits)
    return MimoSimulationResult(
        controller=controller, diverged=diverged, tracking_rms=_largest(rms), tracking_max=_largest(largest),
        tracking_rms_per_output=rms, tracking_max_per_output=largest,
        final_output=tuple(map(float, y[-1])), max_abs_input=tuple(float(np.max(np.abs(u[:, j]))) for j in range(m)),
        samples=run, settled=not diverged and all(s <= tol for s, tol in zip(swing, tolerance)),
        settle_swing=swing, settle_tolerance=tolerance,
        saturated_fraction=float(np.mean(limited)) if run else 0.0,
        start_output=tuple(map(float, y[0])), start_input=tuple(map(float, start_input)), start_note=start_note,
        t=np.arange(run) * design.sample_time, r=r, y=y, y_measured=measured[:run], y_m=y_m, u=u, x=xs[:run],
        derivative_estimates=estimates[:run], estimate_names=estimate_names(plant, design, controller)
        if step is None else (), state_names=tuple(s.name for s in plant.states), output_names=tuple(plant.outputs),
        input_names=tuple(s.name for s in plant.inputs))


def _largest(values: Sequence[float]) -> float:
    """The largest of values; not finite (nan) when one of them is not."""
    return max(values) if all(math.isfinite(v) for v in values) else math.nan


# ---------------------------------------------------------------- outputs

def mimo_result_json(result: MimoSimulationResult) -> dict:
    """The contract's keys (toolchain.simulation.CONTRACT_KEYS: tracking_rms and tracking_max the largest over the
    outputs, final_output a list per output, max_abs_input a list per input) and tracking_rms_per_output,
    tracking_max_per_output; non-finite numbers as None."""
    numbers = lambda values: [json_number(v) for v in values]
    return {
        "controller": result.controller,
        "diverged": bool(result.diverged),
        "tracking_rms": json_number(result.tracking_rms),
        "tracking_max": json_number(result.tracking_max),
        "final_output": numbers(result.final_output),
        "max_abs_input": numbers(result.max_abs_input),
        "samples": int(result.samples),
        "settled": bool(result.settled),
        "saturated_fraction": float(result.saturated_fraction),
        "tracking_rms_per_output": numbers(result.tracking_rms_per_output),
        "tracking_max_per_output": numbers(result.tracking_max_per_output),
    }


def write_mimo_csv(result: MimoSimulationResult, path: str | Path) -> None:
    """One row per sample: t; per output r_NAME, NAME, NAME_measured, NAME_m; per input its u; the states; the
    estimates. Written atomically."""
    header, columns = ["t"], [result.t]
    for i, out in enumerate(result.output_names):
        header += [f"r_{out}", out, f"{out}_measured", f"{out}_m"]
        columns += [result.r[:, i], result.y[:, i], result.y_measured[:, i], result.y_m[:, i]]
    header += [*result.input_names, *result.state_names, *result.estimate_names]
    columns += [*result.u.T, *result.x.T, *result.derivative_estimates.T]
    write_columns(header, columns, path)


PLOT_LIMIT = 1e300    # matplotlib's autoscale (5 % margins, tick steps) overflows for data near the double range


def plottable(values) -> np.ndarray:
    """values for a figure: those beyond +-PLOT_LIMIT (a diverged run's) as NaN, a gap in the line."""
    values = np.asarray(values, dtype=float)
    with np.errstate(invalid="ignore"):
        return np.where(np.abs(values) <= PLOT_LIMIT, values, np.nan)


def plot_mimo_result(results: MimoSimulationResult | Sequence[MimoSimulationResult], path: str | Path) -> None:
    """PNG with one row per output (y_i against y_m,i and r_i) and one per input (u_j). Written atomically."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg     # matplotlib is slow to import: only to plot
    from matplotlib.figure import Figure

    runs = [results] if isinstance(results, MimoSimulationResult) else list(results)
    first = runs[0]
    outputs, inputs = len(first.output_names), len(first.input_names)
    figure = Figure(figsize=(8, 1.9 * (outputs + inputs)))
    FigureCanvasAgg(figure)
    axes = figure.subplots(outputs + inputs, 1, sharex=True, squeeze=False)[:, 0]
    for i, out in enumerate(first.output_names):
        axes[i].plot(first.t, plottable(first.r[:, i]), color="0.6", linewidth=0.8, label=f"r_{out} (command)")
        axes[i].plot(first.t, plottable(first.y_m[:, i]), "k--", label=f"{out}_m (reference model)")
        for run in runs:
            axes[i].plot(run.t, plottable(run.y[:, i]), label=f"{out} ({run.controller})")
        axes[i].set_ylabel(out)
    for j, name in enumerate(first.input_names):
        for run in runs:
            axes[outputs + j].plot(run.t, plottable(run.u[:, j]), label=run.controller)
        axes[outputs + j].set_ylabel(name)
    for axis in axes:
        axis.grid(True, alpha=0.3)
        axis.legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("t [s]")
    figure.suptitle(", ".join(f"{run.controller}{' (diverged)' if run.diverged else ''}" for run in runs))
    figure.tight_layout()
    image = io.BytesIO()
    figure.savefig(image, format="png", dpi=100)
    write_file(image.getvalue(), path)


def mimo_simulation_lines(result: MimoSimulationResult) -> list[str]:
    """The per-output and per-input lines of `iol-gen simulate`'s text for a MIMO run."""
    lines = []
    for i, out in enumerate(result.output_names):
        verdict = "settled" if result.settle_swing[i] <= result.settle_tolerance[i] else "NOT SETTLED"
        lines.append(f"  {out}: tracking {out} - {out}_m rms {result.tracking_rms_per_output[i]:.4g}, max "
                     f"{result.tracking_max_per_output[i]:.4g}; final {result.final_output[i]:.6g}; {verdict} (swing "
                     f"{result.settle_swing[i]:.3g}, at most {result.settle_tolerance[i]:.3g} over the last tenth)")
    lines.append("  largest |u|: " + ", ".join(f"{name} {value:.4g}"
                                               for name, value in zip(result.input_names, result.max_abs_input)))
    lines.append(f"  some input at a limit in {result.saturated_fraction:.1%} of the samples")
    lines.append("  started at rest at y0 = (" + ", ".join(f"{v:.6g}" for v in result.start_output) + ") with u0 = ("
                 + ", ".join(f"{v:.6g}" for v in result.start_input) + ")"
                 + (f" ({result.start_note})" if result.start_note else ""))
    return lines
