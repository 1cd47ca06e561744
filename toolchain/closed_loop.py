"""The closed loop's parts that simulate (one input) and simulate_mimo share: the controller interface and the
built-in filters and PID, the sampled plant and its measurement (noise, quantization), the loop itself
(compiled, or one sample at a time), the bound on its work, and the measures of a run (settling, limits).

Conventions (toolchain.simulation): samples k = 0 .. N-1 at t_k = k Ts; at each sample y(t_k) is measured,
u_k computed and held over [t_k, t_k+1); a run has diverged when u or a state is not finite or exceeds
DIVERGENCE_FACTOR * (1 + max |r|), or the integrator fails.
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Callable, Mapping, Sequence

import casadi as ca
import numpy as np

from .commands import command_range
from .fastloop import simulate_run
from .output import write_file
from .plant_model import make_integrator, output_function
from .spec import PidSpec, PlantSpec, SimulationSpec

DIVERGENCE_FACTOR = 1e6
SETTLE_WINDOW = 0.1        # settled: y - y_m over the last tenth of the run ...
SETTLE_SWING = 0.01        # ... swings (max - min) by at most 1 % of the command's range
AT_LIMIT = 1e-6            # u within this share of max(high - low, |limit|) of a limit is at it
MAX_STEPS = 1_000_000      # integration steps of one run: samples x substeps (rk4), samples (cvodes)
CONTROLLERS = ("tdo", "numdiff", "pid")


class Controller:
    """One sample of a discrete controller; `estimates` holds its last y, y', ..., y^(r) estimates.
    `start(y0, u0)`, before the first sample, puts it at rest at the output y0 with the input u0."""
    estimates: tuple[float, ...] = ()

    def start(self, y0: float, u0: float) -> None:
        raise NotImplementedError

    def step(self, y: float, r: float) -> float:
        raise NotImplementedError


class _LowPass:
    """First-order low-pass wc / (s + wc), discretised by Tustin, starting at rest at `initial`."""

    def __init__(self, cutoff: float, sample_time: float, initial: float = 0.0):
        c = cutoff * sample_time / 2.0
        self.gain = c / (1.0 + c)
        self.pole = (1.0 - c) / (1.0 + c)
        self.last_input = initial
        self.last_output = initial

    def step(self, value: float) -> float:
        self.last_output = self.pole * self.last_output + self.gain * (value + self.last_input)
        self.last_input = value
        return self.last_output


class FilteredDerivatives:
    """y and its first `order` derivatives from low-passed y and filtered backward differences:
    v_0 = LowPass(y); v_i = LowPass((v_{i-1,k} - v_{i-1,k-1}) / Ts) for i = 1 .. order: each order
    differentiates the filtered signal of the previous one. The filters start at rest at the first
    measurement (the plant is taken as at rest there)."""

    def __init__(self, order: int, cutoff: float, sample_time: float):
        self.order = order
        self.cutoff = cutoff
        self.sample_time = sample_time
        self.filters: list[_LowPass] = []
        self.previous: list[float] = []                          # v_{i,k-1}, i = 0 .. order-1

    def step(self, y: float) -> list[float]:
        """(v_0, ..., v_order) at this sample."""
        if not self.filters:
            self.filters = [_LowPass(self.cutoff, self.sample_time, initial=y)]
            self.filters += [_LowPass(self.cutoff, self.sample_time) for _ in range(self.order)]
            self.previous = [y] + [0.0] * (self.order - 1)
        signals = [self.filters[0].step(y)]
        for i, lowpass in enumerate(self.filters[1:]):
            signals.append(lowpass.step((signals[i] - self.previous[i]) / self.sample_time))
        self.previous = signals[:-1]
        return signals


class Pid(Controller):
    """u = kp e + ki sum(e) Ts + kd LowPass(backward difference of e), e = r - y; clipped, no anti-windup.
    Started at u0: the integral holds u0 / ki (a PID without integral action cannot hold u0 at e = 0)."""

    def __init__(self, pid: PidSpec, sample_time: float, input_limits: tuple[float, float] | None):
        self.pid = pid
        self.sample_time = sample_time
        self.input_limits = input_limits
        self.filter = _LowPass(pid.cutoff, sample_time)
        self.integral = 0.0
        self.last_error: float | None = None

    def start(self, y0: float, u0: float) -> None:
        self.integral = u0 / self.pid.ki if self.pid.ki else 0.0

    def step(self, y: float, r: float) -> float:
        error = r - y
        previous = error if self.last_error is None else self.last_error
        self.last_error = error
        self.integral += self.sample_time * error
        derivative = self.filter.step((error - previous) / self.sample_time)
        return clip(self.pid.kp * error + self.pid.ki * self.integral + self.pid.kd * derivative,
                    self.input_limits)


def clip(u: float, limits: tuple[float, float] | None) -> float:
    """u clipped to the pair (low, high) of `limits`; u itself without them."""
    return u if limits is None else min(max(u, limits[0]), limits[1])


def sampler(plant: PlantSpec, sample_time: float, method: str, substeps: int,
            parameter_overrides: Mapping[str, float] | None) -> ca.Function:
    """(x_k, u_k) -> (x_{k+1}, y_{k+1}): one sample of the plant and its output, in one call."""
    plant_step = make_integrator(plant, sample_time, method, substeps, parameter_overrides, simulated=True)
    output = output_function(plant, parameter_overrides, simulated=True)
    x, u = ca.MX.sym("x", len(plant.states)), ca.MX.sym("u", len(plant.inputs))
    x_next = plant_step(x, u)
    return ca.Function("sample", [x, u], [x_next, output(x_next)])


def quantizer(step: float | None) -> Callable[[float], float]:
    """Rounding of the measured output to a multiple of `step` (none without one); a value too large
    to count in steps, or not finite, is left as it is."""
    def quantize(value: float) -> float:
        level = float(value) / step              # a Python float: inf, not a warning, on overflow
        return step * round(level) if math.isfinite(level) else value
    return quantize if step else (lambda value: value)


def measurement_noise(kind: str, amplitude: float, seed: int, samples: int) -> np.ndarray:
    if amplitude == 0:                   # -0.0 too, which numpy's uniform(0.0, -0.0) refuses
        return np.zeros(samples)
    rng = np.random.default_rng(seed)
    if kind == "uniform":
        return rng.uniform(-amplitude, amplitude, samples)
    return rng.normal(0.0, amplitude, samples)


def settle_tolerance(simulation: SimulationSpec, y0: float) -> float:
    """How far y - y_m may still swing over the last tenth of a settled run: SETTLE_SWING of the command's
    range (of |y0| for a command that does not move, a step to y0)."""
    return SETTLE_SWING * (command_range(simulation, y0) or abs(y0))


def tail_swing(error: np.ndarray) -> float:
    """max - min of y - y_m over the last SETTLE_WINDOW of the run (at least two samples); inf where it
    is not finite there."""
    tail = error[-max(2, math.ceil(SETTLE_WINDOW * len(error))):]
    return float(np.ptp(tail)) if len(tail) and np.all(np.isfinite(tail)) else math.inf


def at_limit(u: np.ndarray, limits: Sequence[tuple[float, float]]) -> np.ndarray:
    """Per sample: u at (or beyond) one of the `limits`, within AT_LIMIT (see saturated_fraction)."""
    at = np.zeros(len(u), dtype=bool)
    for low, high in limits:
        slack = AT_LIMIT * max(high - low, abs(low), abs(high))
        at |= (u <= low + slack) | (u >= high - slack)
    return at


def sample_count(plant: PlantSpec, sample_time: float, max_steps: int = MAX_STEPS) -> int:
    """The samples of simulation.duration, N = round(duration / Ts), checked against the bound on the
    run's work: N x simulation.substeps RK4 steps (N CVODES calls) at most `max_steps`. The trajectory
    is kept, so the bound also bounds the memory (about N x (n + r + 7) numbers). A PlantError at
    `simulation` where the file has no simulation block."""
    simulation = plant.simulation
    if simulation is None:
        raise plant.error("simulation", "simulating needs the simulation block (duration, ...)")
    ratio = simulation.duration / sample_time                       # inf when Ts is tiny: int() only below the bound
    samples = int(round(ratio)) if ratio <= max_steps + 1 else None
    substeps = simulation.substeps if simulation.integrator == "rk4" else 1
    if samples is None or samples * substeps > max_steps:
        work = f" x {substeps} RK4 substeps" if substeps > 1 else ""
        raise plant.error("simulation.duration", f"{simulation.duration:g} s at the sample time {sample_time:g} s "
                                                 f"is about {ratio:.4g} samples{work}, more than the bound of "
                                                 f"{max_steps} integration steps (raise it with --max-steps)")
    if samples < 1:
        raise plant.error("simulation.duration", f"{simulation.duration:g} s is shorter than one sample "
                                                 f"({sample_time:g} s)")
    return samples


def closed_loop_run(plant: PlantSpec, design, controller: str, parameter_overrides, law: Controller,
                    sample: ca.Function | None, x: np.ndarray, y, u0, r: np.ndarray, noise: np.ndarray,
                    quantize: Callable[[float], float], bound: float, progress: Callable[[float], None] | None):
    """The run of simulate (and simulate_mimo) from x(0) = x, y(0) = y, the law started at u0: the compiled loop
    where `sample` is None (fastloop.fits), else sample_loop; progress reaches 1. Returns sample_loop's tuple."""
    if sample is None:
        run = simulate_run(plant, design, controller, parameter_overrides, x, y, u0, r, noise, bound, progress)
    else:
        run = sample_loop(law, sample, x, y, r, noise, quantize, bound, progress)
    if progress is not None:
        progress(1.0)
    return run


def sample_loop(law: Controller, sample: ca.Function, x: np.ndarray, y, r: np.ndarray, noise: np.ndarray,
                quantize: Callable[[float], float], bound: float, progress: Callable[[float], None] | None):
    """The closed loop one sample at a time from x(0) = x and y(0) = y (`sample`: sampler's function).
    One output: y a float, r and noise of shape (N,); m outputs (MIMO): y, the rows of r and of noise and
    the law's u vectors of m. Returns (xs, ys, measured, us, estimates, samples run, diverged)."""
    samples, vector = len(r), np.ndim(r) > 1
    xs = np.empty((samples, len(x)))                       # allocated once: the run's memory is known
    ys, measured, us = np.empty(r.shape), np.empty(r.shape), np.empty(r.shape)
    estimates = None                     # (samples, how many the law estimates), once its first step says
    diverged = False
    run = 0
    report_every = max(1, samples // 10)
    for k in range(samples):
        if progress is not None and k % report_every == 0:
            progress(k / samples)
        if vector:
            y_measured = np.array([quantize(value) for value in y + noise[k]])
            u = law.step(y_measured, r[k])
        else:
            y_measured = quantize(y + noise[k])
            u = law.step(y_measured, float(r[k]))
        if estimates is None:
            estimates = np.empty((samples, len(law.estimates)))
        xs[k], ys[k], measured[k], us[k], estimates[k] = x, y, y_measured, u, law.estimates
        run = k + 1
        if not (np.all(np.isfinite(u)) and np.max(np.abs(u)) <= bound):
            diverged = True
            break
        try:
            x_next, y_next = sample(x, u)
        except RuntimeError:             # CVODES gives up, e.g. at a finite escape time
            diverged = True
            break
        x, y = x_next.full().ravel(), (y_next.full().ravel() if vector else float(y_next))
        if not (np.all(np.isfinite(x)) and np.max(np.abs(x)) <= bound):
            diverged = True
            break
    return xs, ys, measured, us, estimates, run, diverged


def write_columns(header: Sequence[str], columns: Sequence[np.ndarray], path: str | Path) -> None:
    """A CSV of one row per sample (`columns`, each of one number per sample), written atomically."""
    text = io.StringIO(newline="")
    writer = csv.writer(text)
    writer.writerow(header)
    for row in zip(*columns):
        writer.writerow([repr(float(v)) for v in row])
    write_file(text.getvalue(), path)
