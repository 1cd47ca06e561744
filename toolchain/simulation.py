"""Closed-loop simulation: the plant integrated by CasADi, a controller sampled every Ts.

Controllers: 'tdo' (the CasADi reference of the ERRATA.md law), 'numdiff' (the same TDC fed with
filtered backward differences, the paper's comparison) and 'pid'. Any other controller, such as
the generated C or Python, plugs in as `step(y, r) -> u`.

Conventions: samples k = 0 .. N-1 at t_k = k Ts, N = round(duration / Ts). At each sample the
output y(t_k) = h(x(t_k)) is measured (plus noise), u_k is computed and held over [t_k, t_k+1).
The loop has diverged when u or a state is non-finite or exceeds DIVERGENCE_FACTOR * (1 + max |r|),
or when the integrator fails; the run then stops and the result says so (it never raises).

The start is bumpless: every controller starts at rest at the initial output y0 = h(x(0)) with the
steady-state input u0 of the initial state (f(x0) + g(x0) u0 = 0 on the design model, least squares;
u0 = 0, and the result says why, where no constant input holds x0). The command r_k (`command`)
starts from y0 too, and the reference model y_m from y0 at rest follows the same r_k.
"""
from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import casadi as ca
import numpy as np

from .closed_loop import (CONTROLLERS, DIVERGENCE_FACTOR, MAX_STEPS, Controller, FilteredDerivatives, Pid, at_limit,
                          clip, closed_loop_run, measurement_noise, quantizer, sample_count, sampler, settle_tolerance,
                          tail_swing, write_columns)
from .commands import command, initial_state
from .design import Design, json_number
from .fastloop import fits
from .loop import equilibrium_input
from .mimo.simulation import simulate_mimo
from .output import write_file
from .plant_model import output_function, plant_function
from .reference import law_initial_state, law_state_layout, reference_law, reference_model_response
from .spec import PlantSpec, SimulationSpec

CONTRACT_KEYS = ("controller", "diverged", "tracking_rms", "tracking_max", "final_output",
                 "max_abs_input", "samples", "settled", "saturated_fraction")


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """One closed-loop run; arrays have one row per sample that was run."""
    controller: str
    diverged: bool
    tracking_rms: float          # rms of y(t_k) - y_m(t_k)
    tracking_max: float          # max |y(t_k) - y_m(t_k)|
    final_output: float          # y at the last sample run
    max_abs_input: float
    samples: int
    settled: bool                # not diverged, and settle_swing <= settle_tolerance
    settle_swing: float          # max - min of y - y_m over the last tenth of the run
    settle_tolerance: float      # 1 % of the command's range (of |y0| for a command that does not move)
    saturated_fraction: float    # share of the samples with u at an input limit (design or actuator)
    start_output: float          # y0: the controller started at rest there ...
    start_input: float           # ... with u0 held (0 where the initial state has no steady-state input)
    start_note: str              # why u0 is 0, or ""
    t: np.ndarray                # (N,) [s]
    r: np.ndarray                # (N,) command
    y: np.ndarray                # (N,) true output h(x)
    y_measured: np.ndarray       # (N,) output plus noise, what the controller saw
    y_m: np.ndarray              # (N,) reference-model output
    u: np.ndarray                # (N,) applied input
    x: np.ndarray                # (N, n) plant states
    derivative_estimates: np.ndarray   # (N, r+1): column i estimates y^(i) (empty for pid, step)
    state_names: tuple[str, ...]
    output_name: str
    output_state: int | None     # index of the state that h(x) is, when it is one (not replotted)


class _ReferenceTdo(Controller):
    """The CasADi reference law; estimates (zhat_1 .. zhat_r at k, w_k)."""

    def __init__(self, design: Design):
        self.design = design
        self.law = reference_law(design)
        self.layout = law_state_layout(design)
        self.state = np.zeros(self.layout.size)

    def start(self, y0: float, u0: float) -> None:
        self.state = law_initial_state(self.design, y0, u0)

    def step(self, y: float, r: float) -> float:
        u, next_state = self.law(self.state, y, r)
        zhat = self.state[self.layout.zhat]
        self.state = next_state.full().ravel()
        self.estimates = (*zhat, self.state[self.layout.w_history][0])
        return float(u)


class _NumericalDifferentiation(Controller):
    """TDC (the u formula of ERRATA.md) fed with FilteredDerivatives of y (order r): v_r,k-d plays the
    role of w_{k-d}. The delay line of u starts holding u0.
    """

    def __init__(self, design: Design, cutoff: float):
        self.design = design
        self.derivatives = FilteredDerivatives(design.relative_degree, cutoff, design.sample_time)
        self.u_past = [0.0] * design.tdc_delay_samples           # u_past[j] = u_{k-1-j}
        self.top_past = [0.0] * design.tdc_delay_samples         # v_r at k-1-j

    def start(self, y0: float, u0: float) -> None:
        self.u_past = [clip(u0, self.design.input_limits)] * self.design.tdc_delay_samples

    def step(self, y: float, r: float) -> float:
        design = self.design
        signals = self.derivatives.step(y)
        d = design.tdc_delay_samples
        model = sum(a * v for a, v in zip(design.reference_coefficients, signals)) + design.reference_gain * r
        u = clip(self.u_past[d - 1] + (-self.top_past[d - 1] + model) / design.b_hat, design.input_limits)
        self.u_past = [u] + self.u_past[:-1]
        self.top_past = [signals[-1]] + self.top_past[:-1]
        self.estimates = tuple(signals)
        return u


class _External(Controller):
    def __init__(self, step: Callable[[float, float], float], start: Callable[[float, float], None] | None):
        self._step = step
        self._start = start

    def start(self, y0: float, u0: float) -> None:
        if self._start is not None:
            self._start(y0, u0)

    def step(self, y: float, r: float) -> float:
        return float(self._step(y, r))


def _controller(plant: PlantSpec, design: Design, controller: str) -> Controller:
    if controller == "tdo":
        return _ReferenceTdo(design)
    if plant.design is None:
        raise plant.error("design", f"the {controller} controller needs the design block")
    if controller == "numdiff":
        return _NumericalDifferentiation(design, plant.design.numdiff_cutoff)
    if plant.design.pid is None:
        raise plant.error("design.pid", "the pid controller needs design.pid (kp, and optionally ki, kd, cutoff)")
    return Pid(plant.design.pid, design.sample_time, design.input_limits)


def steady_input(plant: PlantSpec, x: np.ndarray) -> float | None:
    """The u with f(x) + g(x) u = 0 on the design model (loop.equilibrium_input); None where no constant
    input holds x at rest."""
    xs, us = ca.SX.sym("x", len(plant.states)), ca.SX.sym("u")
    xdot = plant_function(plant)(xs, us)
    f, g = (np.array(m, dtype=float).ravel()
            for m in ca.Function("affine", [xs], [ca.substitute(xdot, us, 0), ca.jacobian(xdot, us)])(x))
    return equilibrium_input(f, g)


def input_limits(design: Design, simulation: SimulationSpec) -> list[tuple[float, float]]:
    """The limits the applied input meets: the controller's clipping and the simulated actuator's."""
    return [pair for pair in (design.input_limits, simulation.plant.input_limits if simulation.plant else None)
            if pair is not None]


def saturated_fraction(u: np.ndarray, limits: Sequence[tuple[float, float]]) -> float:
    """The share of the samples where u is at (or beyond) one of the `limits`, within AT_LIMIT (a float
    build's rounded limit counts; beyond an actuator's limit the applied input is at it)."""
    return float(np.mean(at_limit(u, limits))) if len(u) else 0.0


def simulate(plant: PlantSpec, design: Design, controller: str = "tdo", noise_amplitude: float | None = None,
             parameter_overrides: Mapping[str, float] | None = None,
             step: Callable[[float, float], float] | None = None,
             progress: Callable[[float], None] | None = None, max_steps: int = MAX_STEPS,
             start: Callable[[float, float], None] | None = None) -> SimulationResult:
    """Run the closed loop over simulation.duration.

    `controller` names the run and picks the built-in law; `step(y, r) -> u`, when given, is used
    instead (the generated C or Python), and `start(y0, u0)`, when given, is called before its first
    sample (the generated NAME_init_at, Controller.reset). `noise_amplitude` overrides simulation.noise.amplitude;
    `parameter_overrides` (name -> value) change the simulated plant only: model mismatch.
    `max_steps` bounds the work (`sample_count`); a longer run is a PlantError before it starts.
    """
    if plant.is_mimo:                    # vectors of m: toolchain.mimo.simulation (its result has lists per output)
        return simulate_mimo(plant, design, controller, noise_amplitude, parameter_overrides, step, progress,
                             max_steps, start)
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}, got {controller!r}")
    simulation = plant.simulation
    samples = sample_count(plant, design.sample_time, max_steps)
    law = _External(step, start) if step is not None else _controller(plant, design, controller)
    compiled = step is None and fits(plant, controller, simulation.integrator)    # the run in one compiled call
    sample = None if compiled else sampler(plant, design.sample_time, simulation.integrator, simulation.substeps,
                                           parameter_overrides)

    amplitude = simulation.noise_amplitude if noise_amplitude is None else noise_amplitude
    noise = measurement_noise(simulation.noise_kind, amplitude, simulation.noise_seed, samples)

    x = initial_state(plant)
    y = float(output_function(plant, parameter_overrides, simulated=True)(x))
    u0 = steady_input(plant, x)
    start_note = "" if u0 is not None else ("the initial state is not an equilibrium of the design model (no "
                                            "constant input holds it): the controller starts with u0 = 0")
    start_input = 0.0 if u0 is None else u0
    law.start(y, start_input)
    r = command(simulation, design.sample_time, samples, y)
    with np.errstate(invalid="ignore"):
        bound = DIVERGENCE_FACTOR * (1.0 + float(np.max(np.abs(r))))
    quantize = quantizer(simulation.plant.quantization if simulation.plant is not None else None)
    xs, ys, measured, us, estimates, run, diverged = closed_loop_run(
        plant, design, controller, parameter_overrides, law, sample, x, y, start_input, r, noise, quantize, bound,
        progress)

    t = np.arange(run) * design.sample_time
    r = r[:run]
    y = ys[:run]
    u = us[:run]
    with np.errstate(over="ignore", invalid="ignore"):          # a diverged run's numbers may overflow
        y_m = reference_model_response(design, r, y[0])
        error = y - y_m
        tracking_rms, tracking_max = float(np.sqrt(np.mean(error ** 2))), float(np.max(np.abs(error)))
        swing = tail_swing(error)
    tolerance = settle_tolerance(simulation, float(y[0]))
    limits = input_limits(design, simulation)
    return SimulationResult(
        controller=controller, diverged=diverged,
        tracking_rms=tracking_rms, tracking_max=tracking_max,
        final_output=float(y[-1]), max_abs_input=float(np.max(np.abs(u))), samples=run,
        settled=not diverged and swing <= tolerance, settle_swing=swing, settle_tolerance=tolerance,
        saturated_fraction=saturated_fraction(u, limits),
        start_output=float(y[0]), start_input=start_input, start_note=start_note,
        t=t, r=r, y=y, y_measured=measured[:run], y_m=y_m, u=u,
        x=xs[:run], derivative_estimates=estimates[:run],
        state_names=tuple(s.name for s in plant.states), output_name=plant.outputs[0],
        output_state=plant.states.index(plant.h[0]) if plant.h[0] in plant.states else None,
    )


# ---------------------------------------------------------------- outputs

def result_json(result: SimulationResult) -> dict:
    """The contract's summary: exactly CONTRACT_KEYS, non-finite numbers as None."""
    return {
        "controller": result.controller,
        "diverged": bool(result.diverged),
        "tracking_rms": json_number(result.tracking_rms),
        "tracking_max": json_number(result.tracking_max),
        "final_output": json_number(result.final_output),
        "max_abs_input": json_number(result.max_abs_input),
        "samples": int(result.samples),
        "settled": bool(result.settled),
        "saturated_fraction": float(result.saturated_fraction),
    }


def _estimate_names(result: SimulationResult) -> list[str]:
    out = result.output_name
    return [f"{out}_est" if i == 0 else f"d{i}{out}_est" for i in range(result.derivative_estimates.shape[1])]


def write_csv(result: SimulationResult, path: str | Path) -> None:
    """One row per sample: t, r, y, y_measured, y_m, u, the states, the derivative estimates.
    Written atomically (a temporary sibling, then renamed)."""
    out = result.output_name
    header = ["t", "r", out, f"{out}_measured", f"{out}_m", "u", *result.state_names, *_estimate_names(result)]
    columns = [result.t, result.r, result.y, result.y_measured, result.y_m, result.u,
               *result.x.T, *result.derivative_estimates.T]
    write_columns(header, columns, path)


def plot_result(results: SimulationResult | Sequence[SimulationResult], path: str | Path) -> None:
    """PNG in the layout of the paper's Figs. 1-2: y against y_m, the other states, u, the estimates.
    Written atomically (a temporary sibling, then renamed)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    runs = [results] if isinstance(results, SimulationResult) else list(results)
    first = runs[0]
    out = first.output_name
    other_states = [i for i in range(len(first.state_names)) if i != first.output_state]
    orders = max(run.derivative_estimates.shape[1] for run in runs)
    panels = 1 + len(other_states) + 1 + max(0, orders - 1)
    figure = Figure(figsize=(8, 2.2 * panels))
    FigureCanvasAgg(figure)
    axes = figure.subplots(panels, 1, sharex=True, squeeze=False)[:, 0]

    axes[0].plot(first.t, first.r, color="0.6", linewidth=0.8, label="r (command)")
    axes[0].plot(first.t, first.y_m, "k--", label=f"{out}_m (reference model)")
    for run in runs:
        axes[0].plot(run.t, run.y, label=f"{out} ({run.controller})")
    axes[0].set_ylabel(out)
    for panel, i in enumerate(other_states, start=1):
        for run in runs:
            axes[panel].plot(run.t, run.x[:, i], label=run.controller)
        axes[panel].set_ylabel(first.state_names[i])
    axes[1 + len(other_states)].set_ylabel("u")
    for run in runs:
        axes[1 + len(other_states)].plot(run.t, run.u, label=run.controller)
    for order in range(1, orders):
        axis = axes[1 + len(other_states) + order]
        for run in runs:
            if run.derivative_estimates.shape[1] > order:
                axis.plot(run.t, run.derivative_estimates[:, order], label=run.controller)
        axis.set_ylabel(f"{out}^({order}) estimate")
    for axis in axes:
        axis.grid(True, alpha=0.3)
        axis.legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("t [s]")
    title = ", ".join(f"{run.controller}{' (diverged)' if run.diverged else ''}" for run in runs)
    figure.suptitle(title)
    figure.tight_layout()
    image = io.BytesIO()
    figure.savefig(image, format="png", dpi=100)
    write_file(image.getvalue(), path)
