"""The compiled closed loop: the simulated plant's RK4 and the controller in one C function over a run.

`simulate` used to integrate the plant one sample at a time from Python; here the whole run is one
call. The loop of one sample, as CasADi SX functions built from the same pieces as the reference
(toolchain.reference: the plant with its parameters as an input, `rk4_step`, `end_stops`,
`reference_law`; simulate's numdiff and pid controllers written out the same way), is emitted as C
and compiled once per content:

    for each sample k:   y_k = h(x_k, p); measured = quantize(y_k + noise_k); u_k, law state = law(...)
                         reference model y_m one ZOH step on; x_k+1 = end_stops(RK4^substeps(x_k, u_k, p))

The C runs LANES loops side by side (struct of arrays: every quantity is a row of LANES numbers,
one per run), so that the compiler vectorizes across the runs, math functions included (glibc's
libmvec, through `#pragma omp declare simd`). A batch is padded to whole groups of LANES runs;
a run's numbers do not depend on its lane or on the other runs of its batch, so a run gives the
same numbers alone (simulate) as in any batch of a sweep, on any worker of this machine.

The C is keyed by the SHA-256 of its text and of the compile command, and kept in a per-user cache
(`$XDG_CACHE_HOME/iol-gen/loops`, else `~/.cache/iol-gen/loops`), written atomically: every
process, and every run of iol-gen, compiles a loop once. Plant parameters, initial states, commands
and noise are inputs, so one compilation serves a whole sweep. A library is loaded through the
descriptor it was checked on (its folders, its owner, its bytes against its name), and the cache is
pruned to CACHE_BYTES; docs/guarantees.md ("The compiled-loop cache") says what is promised.

Accuracy: the arithmetic is that of the interpreted RK4 (`make_integrator(..., 'rk4')`), except that
the vectorized math functions (exp, tanh, ...) may round differently in the last bits (libmvec:
within 4 ulp), and that in the RK4 substeps a power x ** a of a positive finite base is computed
as exp(a log x) (relative error a few ulp times 1 + |a log x|; pow itself elsewhere). docs/sweep.md
gives the convergence study against CVODES.
"""
from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import errno
import hashlib
import multiprocessing
import os
import platform
import shlex
import shutil
import stat
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable, Sequence

import casadi as ca
import numpy as np

from .compiler import COMPILER_SECONDS, check_compiler, compiler_words
from .design import Design
from .errors import CompilerError, OutputError
from .mimo.reference import law_estimates, mimo_law_initial_state, mimo_law_layout, mimo_reference_law
from .plant_model import discretize_zoh, end_stops, output_function, parameter_values, plant_function, rk4_step
from .reference import law_initial_state, law_state_layout, reference_law, reference_model_matrices
from .spec import PlantSpec

LANES = 8                                # runs side by side in the C (a multiple of every vector width)
BASE_FLAGS = ("-std=c99", "-O2", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math", "-fPIC", "-shared")
VECTOR_FLAGS = ("-fopenmp-simd",)        # with the libmvec declarations; x86-64: also X86_LEVELS
X86_LEVELS = (                           # x86-64 with these CPU flags: these compiler flags
    ({"avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"}, ("-march=x86-64-v4", "-mprefer-vector-width=512")),
    ({"avx2", "fma", "bmi2"}, ("-march=x86-64-v3",)),   # (-ffp-contract=off: no fused operations in the loop)
)
LIBRARIES = ("-lm",)
CHUNKS = 10                              # a run reports progress after each tenth of its samples
STRETCH = 4096                           # samples per call at most (bounds the padded lanes' memory)
# math functions glibc's libmvec has in vector form (2.35 and later): declared `omp declare simd`
VECTOR_MATH = ("exp", "log", "pow", "sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh",
               "tanh", "asinh", "acosh", "atanh", "erf", "hypot", "log1p", "expm1")
_loaded: dict[str, "CompiledLoop"] = {}  # key -> the loop loaded in this process
_loading = threading.Lock()


# ---------------------------------------------------------------- what a loop computes

@dataclasses.dataclass(frozen=True)
class LoopProgram:
    """The C of one closed loop and what its arrays hold."""
    source: str
    parameter_names: tuple[str, ...]     # the order of the parameters input
    states: int                          # n
    law_size: int                        # the controller's state
    model_size: int                      # the reference model's state (r)
    estimates: int                       # the controller's estimates recorded per sample
    substeps: int
    outputs: int = 1                     # m: the entries of y, r, the noise and u per sample (as many inputs)
    model_starts: tuple[int, ...] = (0,) # where each output's reference model starts in the model's state

    @property
    def carry(self) -> int:
        """Numbers carried from sample to sample: x, the law's state, the reference model's state."""
        return self.states + self.law_size + self.model_size

    @property
    def record(self) -> int:
        """Numbers recorded per sample: x_k (n), its size, y, measured y, y_m, u (m each), the estimates."""
        return self.states + 1 + 4 * self.outputs + self.estimates


def fits(plant: PlantSpec, controller: str, integrator: str) -> bool:
    """Whether the compiled loop runs this simulation: the RK4 integrator and a built-in controller
    (tdo, numdiff, pid; for a MIMO plant their MIMO forms). The generated code in the loop, and CVODES,
    run sample by sample."""
    return (controller in (MIMO_LAWS if plant.is_mimo else LAWS) and integrator == "rk4"
            and (controller == "tdo" or plant.design is not None)
            and (controller != "pid" or plant.design.pid is not None))


# ---------------------------------------------------------------- the controllers, as CasADi

@dataclasses.dataclass(frozen=True, eq=False)
class _Law:
    """One sample of a controller: step(state, y, r) -> (u, next state, estimates recorded)."""
    step: ca.Function
    size: int
    estimates: int


def _tdo(plant: PlantSpec, design: Design) -> _Law:
    """The reference law of toolchain.reference; estimates zhat_1 .. zhat_r at k and w_k."""
    law, layout = reference_law(design), law_state_layout(design)
    state, y, r = ca.SX.sym("s", layout.size), ca.SX.sym("y"), ca.SX.sym("r")
    u, next_state = law(state, y, r)
    estimates = ca.vertcat(state[layout.zhat], next_state[layout.w_history][0])
    return _Law(ca.Function("tdo", [state, y, r], [u, next_state, estimates]), layout.size, estimates.numel())


def _python_clip(u: ca.SX, limits: tuple[float, float] | None) -> ca.SX:
    """closed_loop.clip, min(max(u, low), high), as Python computes it (a NaN stays NaN)."""
    if limits is None:
        return u
    low, high = limits
    above_low = ca.if_else(low > u, low, u)
    return ca.if_else(high < above_low, high, above_low)


def _low_pass(cutoff: float, sample_time: float, last_input: ca.SX, last_output: ca.SX, value: ca.SX) -> ca.SX:
    """closed_loop's _LowPass.step: the new output (the new last input is `value`)."""
    c = cutoff * sample_time / 2.0
    gain, pole = c / (1.0 + c), (1.0 - c) / (1.0 + c)
    return pole * last_output + gain * (value + last_input)


def _numdiff(plant: PlantSpec, design: Design) -> _Law:
    """simulate's _NumericalDifferentiation: [started, filter inputs (r+1), filter outputs (r+1),
    previous v_0 .. v_r-1, u_k-1 .. u_k-d, v_r,k-1 .. v_r,k-d]; estimates v_0 .. v_r."""
    r_deg, d = design.relative_degree, design.tdc_delay_samples
    filters = _filters_size(r_deg)
    size = filters + 2 * d
    state, y, r = ca.SX.sym("s", size), ca.SX.sym("y"), ca.SX.sym("r")
    signals, filtered = _filtered_derivatives(state, y, r_deg, plant.design.numdiff_cutoff, design.sample_time)
    u_past, top_past = [state[filters + j] for j in range(d)], [state[filters + d + j] for j in range(d)]
    model = sum(a * v for a, v in zip(design.reference_coefficients, signals)) + design.reference_gain * r
    u = _python_clip(u_past[d - 1] + (-top_past[d - 1] + model) / design.b_hat, design.input_limits)
    next_state = ca.vertcat(*filtered, u, *u_past[:-1], signals[-1], *top_past[:-1])
    return _Law(ca.Function("numdiff", [state, y, r], [u, next_state, ca.vertcat(*signals)]), size, r_deg + 1)


def _filters_size(order: int) -> int:
    """The numbers of _filtered_derivatives' state: started, filter inputs and outputs (order + 1 each),
    the previous v_0 .. v_order-1."""
    return 1 + 2 * (order + 1) + order


def _filtered_derivatives(state: ca.SX, y: ca.SX, order: int, cutoff: float, ts: float) -> tuple[list, list]:
    """simulate's FilteredDerivatives, one sample, its state at state[0 : _filters_size(order)]:
    (v_0 .. v_order, the next state)."""
    started = state[0]
    # before the first sample the filters start at rest at the first measurement
    inputs = [ca.if_else(started, state[1 + i], y if i == 0 else 0.0) for i in range(order + 1)]
    outputs = [ca.if_else(started, state[2 + order + i], y if i == 0 else 0.0) for i in range(order + 1)]
    first = 3 + 2 * order
    previous = [ca.if_else(started, state[first + i], y if i == 0 else 0.0) for i in range(order)]
    fed = [y]
    signals = [_low_pass(cutoff, ts, inputs[0], outputs[0], y)]
    for i in range(1, order + 1):
        fed.append((signals[i - 1] - previous[i - 1]) / ts)
        signals.append(_low_pass(cutoff, ts, inputs[i], outputs[i], fed[i]))
    return signals, [1.0, *fed, *signals, *signals[:-1]]


def _pid(plant: PlantSpec, design: Design) -> _Law:
    """closed_loop.Pid: [integral, last error, started, filter input, filter output]; no estimates."""
    return _pid_law(plant.design.pid, design.sample_time, design.input_limits)


def _pid_law(pid, ts: float, input_limits: tuple[float, float] | None) -> _Law:
    """One PID (a PidSpec) at the sample time ts, clipped to input_limits: _pid's law."""
    state, y, r = ca.SX.sym("s", 5), ca.SX.sym("y"), ca.SX.sym("r")
    integral, last_error, started, filter_input, filter_output = (state[i] for i in range(5))
    error = r - y
    previous = ca.if_else(started, last_error, error)
    integral = integral + ts * error
    fed = (error - previous) / ts
    derivative = _low_pass(pid.cutoff, ts, filter_input, filter_output, fed)
    u = _python_clip(pid.kp * error + pid.ki * integral + pid.kd * derivative, input_limits)
    next_state = ca.vertcat(integral, error, 1.0, fed, derivative)
    return _Law(ca.Function("pid", [state, y, r], [u, next_state, ca.DM(0, 1)]), 5, 0)


LAWS = {"tdo": _tdo, "numdiff": _numdiff, "pid": _pid}


def _mimo_tdo(plant: PlantSpec, design) -> _Law:
    """The MIMO reference law of toolchain.mimo.reference (a MimoDesign); estimates as mimo.simulation
    records them: per output zhat_i,1 .. zhat_i,r_i at k, then w_i,k."""
    law, layout = mimo_reference_law(design), mimo_law_layout(design)
    m = layout.inputs
    state, y, r = ca.SX.sym("s", layout.size), ca.SX.sym("y", m), ca.SX.sym("r", m)
    u, next_state = law(state, y, r)
    estimates = ca.vertcat(*law_estimates(layout, state, next_state))
    return _Law(ca.Function("mimo_tdo", [state, y, r], [u, next_state, estimates]), layout.size, estimates.numel())


def _mimo_numdiff(plant: PlantSpec, design) -> _Law:
    """mimo.simulation's _MimoNumericalDifferentiation: per output i the filters of _numdiff (order r_i), then
    u_k-1 .. u_k-d and v_top,k-1 .. v_top,k-d (m numbers each); estimates per output v_i,0 .. v_i,r_i."""
    m, d, ts = design.num_outputs, design.tdc_delay_samples, design.sample_time
    starts = np.cumsum([0, *(_filters_size(channel.relative_degree) for channel in design.channels)])
    history = int(starts[-1])
    state, y, r = ca.SX.sym("s", history + 2 * d * m), ca.SX.sym("y", m), ca.SX.sym("r", m)
    filtered = [_filtered_derivatives(state[int(starts[i]):int(starts[i + 1])], y[i], channel.relative_degree,
                                      plant.design.numdiff_cutoff, ts) for i, channel in enumerate(design.channels)]
    u_past = [[state[history + j * m + l] for l in range(m)] for j in range(d)]          # u_past[j] = u_k-1-j
    top_past = [[state[history + (d + j) * m + l] for l in range(m)] for j in range(d)]
    model = [sum(a * v for a, v in zip(channel.reference_coefficients, signals)) + channel.reference_gain * r[i]
             for i, (channel, (signals, _)) in enumerate(zip(design.channels, filtered))]
    change = [-top_past[d - 1][l] + model[l] for l in range(m)]
    limits = design.input_limits or (None,) * m
    u = [_python_clip(u_past[d - 1][j] + sum(design.b_hat_inverse[j][l] * change[l] for l in range(m)), limits[j])
         for j in range(m)]
    top = [signals[-1] for signals, _ in filtered]
    next_state = ca.vertcat(*(value for _, rest in filtered for value in rest), *u,
                            *(value for past in u_past[:-1] for value in past), *top,
                            *(value for past in top_past[:-1] for value in past))
    estimates = ca.vertcat(*(value for signals, _ in filtered for value in signals))
    return _Law(ca.Function("mimo_numdiff", [state, y, r], [ca.vertcat(*u), next_state, estimates]),
                history + 2 * d * m, estimates.numel())


def _mimo_pid(plant: PlantSpec, design) -> _Law:
    """mimo.simulation's _MimoPid: output i's PID (design.pid[i]) drives input i, clipped to input i's
    limits; the state is _pid's five numbers per output; no estimates."""
    limits = design.input_limits or (None,) * design.num_outputs
    loops = [_pid_law(pid, design.sample_time, pair) for pid, pair in zip(plant.design.pid, limits)]
    m = len(loops)
    state, y, r = ca.SX.sym("s", 5 * m), ca.SX.sym("y", m), ca.SX.sym("r", m)
    steps = [loop.step(state[5 * i:5 * i + 5], y[i], r[i]) for i, loop in enumerate(loops)]
    return _Law(ca.Function("mimo_pid", [state, y, r], [ca.vertcat(*(u for u, _, _ in steps)),
                                                        ca.vertcat(*(s for _, s, _ in steps)), ca.DM(0, 1)]), 5 * m, 0)


MIMO_LAWS = {"tdo": _mimo_tdo, "numdiff": _mimo_numdiff, "pid": _mimo_pid}


def start_state(plant: PlantSpec, design: Design, controller: str, y0: float, u0: float) -> np.ndarray:
    """The controller's state before the first sample, at rest at y0 with u0 held (simulate's start;
    for a MIMO plant y0 and u0 are vectors of m)."""
    if plant.is_mimo:
        if controller == "tdo":
            return mimo_law_initial_state(design, y0, u0)
        if controller == "pid":
            return np.concatenate([_pid_start(pid, u_i) for pid, u_i in zip(plant.design.pid, u0)])
        u_past = list(u0) if design.input_limits is None else [min(max(u_i, low), high) for u_i, (low, high)
                                                                in zip(u0, design.input_limits)]
        filters = sum(_filters_size(channel.relative_degree) for channel in design.channels)
        return np.concatenate([np.zeros(filters), np.tile(u_past, design.tdc_delay_samples),
                               np.zeros(design.tdc_delay_samples * design.num_outputs)])
    if controller == "tdo":
        return law_initial_state(design, y0, u0)
    if controller == "pid":
        return _pid_start(plant.design.pid, u0)
    r_deg, d = design.relative_degree, design.tdc_delay_samples
    u_past = u0 if design.input_limits is None else min(max(u0, design.input_limits[0]), design.input_limits[1])
    return np.concatenate([np.zeros(_filters_size(r_deg)), np.full(d, u_past), np.zeros(d)])


def _pid_start(pid, u0: float) -> np.ndarray:
    """_pid_law's state at rest with u0 held: the integral holds u0 / ki (closed_loop.Pid.start)."""
    return np.array([u0 / pid.ki if pid.ki else 0.0, 0.0, 0.0, 0.0, 0.0])


def loop_program(plant: PlantSpec, design: Design, substeps: int, controller: str = "tdo") -> LoopProgram:
    """The C of the loop of the simulated plant (simulation.plant where given) around a controller
    (a MimoDesign for a MIMO plant: y, r, the noise and u are vectors of m, one reference model per output)."""
    n, m = len(plant.states), len(plant.inputs)
    parameters = parameter_values(plant, simulated=True)
    xdot = plant_function(plant, simulated=True, parametric=True)
    output = output_function(plant, simulated=True, parametric=True)
    law = (MIMO_LAWS if plant.is_mimo else LAWS)[controller](plant, design)
    channels = design.channels if plant.is_mimo else (design,)     # each output's reference model
    models = [discretize_zoh(*reference_model_matrices(channel), design.sample_time) for channel in channels]
    starts = tuple(int(start) for start in np.cumsum([0, *(c.relative_degree for c in channels)])[:-1])
    quantization = plant.simulation.plant.quantization if plant.simulation.plant is not None else None

    x, p = ca.SX.sym("x", n), ca.SX.sym("p", max(1, len(parameters)))
    p_used = p[:len(parameters)]
    state, model = ca.SX.sym("s", law.size), ca.SX.sym("m", sum(c.relative_degree for c in channels))
    r, noise, u = ca.SX.sym("r", m), ca.SX.sym("noise", m), ca.SX.sym("u", m)

    y = output(x, p_used)
    measured = y + noise if quantization is None else _quantized(y + noise, quantization)
    u_k, next_state, estimates = law.step(state, measured, r)
    next_model = ca.vertcat(*(ca.mtimes(ca.DM(phi), model[start:start + len(gamma)]) + ca.DM(gamma) * r[i]
                              for i, ((phi, gamma), start) in enumerate(zip(models, starts))))
    size = ca.fabs(x[0])                 # max |x_i|, NaN where one is NaN (for the divergence test)
    for i in range(1, n):
        size = ca.if_else(ca.logic_or(size > ca.fabs(x[i]), size != size), size, ca.fabs(x[i]))
    merged = {"cse": True}               # repeated subexpressions computed once: the same numbers, less work
    sample = ca.Function("sample", [x, state, model, p, r, noise],
                         [u_k, next_state, next_model, ca.vertcat(x, size, y, measured,
                                                                  *(model[start] for start in starts), u_k, estimates)],
                         merged)
    h = design.sample_time / substeps
    substep = ca.Function("substep", [x, u, p], [rk4_step(xdot, x, (u, p_used), h)], merged)
    stops = ca.Function("stops", [x], [end_stops(plant, x)], merged)
    program = LoopProgram(source="", parameter_names=tuple(s.name for s in parameters), states=n,
                          law_size=law.size, model_size=model.numel(), estimates=estimates.numel(),
                          substeps=substeps, outputs=m, model_starts=starts)
    return dataclasses.replace(program, source=_c_source(program, sample, substep, stops))


def _quantized(value: ca.SX, step: float) -> ca.SX:
    """value rounded to a multiple of `step`, ties to even (as Python's round); a value too large to
    count in steps, or not finite, as it is (simulate's quantizer)."""
    level = value / step
    below = ca.floor(level)
    fraction = level - below                            # exact for |level| < 2**52
    odd = below - 2 * ca.floor(below / 2)
    up = ca.logic_or(fraction > 0.5, ca.logic_and(fraction == 0.5, odd != 0))
    return ca.if_else(ca.fabs(level) < ca.inf, step * (below + up), value)


# ---------------------------------------------------------------- C

_BINARY = {ca.OP_ADD: "{0} + {1}", ca.OP_SUB: "{0} - {1}", ca.OP_MUL: "{0} * {1}", ca.OP_DIV: "{0} / {1}",
           ca.OP_POW: "pow({0}, {1})", ca.OP_CONSTPOW: "pow({0}, {1})", ca.OP_ATAN2: "atan2({0}, {1})",
           ca.OP_HYPOT: "hypot({0}, {1})", ca.OP_FMOD: "fmod({0}, {1})", ca.OP_COPYSIGN: "copysign({0}, {1})",
           ca.OP_LT: "({0} < {1} ? 1.0 : 0.0)", ca.OP_LE: "({0} <= {1} ? 1.0 : 0.0)",
           ca.OP_EQ: "({0} == {1} ? 1.0 : 0.0)", ca.OP_NE: "({0} != {1} ? 1.0 : 0.0)",
           ca.OP_AND: "(({0} != 0) & ({1} != 0) ? 1.0 : 0.0)", ca.OP_OR: "(({0} != 0) | ({1} != 0) ? 1.0 : 0.0)",
           ca.OP_IF_ELSE_ZERO: "({0} != 0 ? {1} : 0.0)",
           # C99 fmin/fmax (a NaN operand gives the other), written so that the compiler vectorizes them
           ca.OP_FMIN: "(({1} != {1}) | ({0} < {1}) ? {0} : {1})", ca.OP_FMAX: "(({1} != {1}) | ({0} > {1}) ? {0} : {1})"}
_UNARY = {ca.OP_ASSIGN: "{0}", ca.OP_NEG: "-{0}", ca.OP_SQ: "{0} * {0}", ca.OP_TWICE: "2.0 * {0}",
          ca.OP_INV: "1.0 / {0}", ca.OP_NOT: "({0} == 0 ? 1.0 : 0.0)", ca.OP_FABS: "fabs({0})",
          ca.OP_SQRT: "sqrt({0})", ca.OP_FLOOR: "floor({0})", ca.OP_CEIL: "ceil({0})",
          ca.OP_SIGN: "({0} < 0 ? -1.0 : ({0} > 0 ? 1.0 : {0}))",
          **{getattr(ca, f"OP_{name.upper()}"): f"{name}({{0}})"
             for name in ("exp", "log", "sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh", "tanh",
                          "asinh", "acosh", "atanh", "erf", "log1p", "expm1")}}
_SCALAR_MATH = ("sqrt", "fabs", "floor", "ceil", "fmod", "copysign")
_POWERS = (ca.OP_POW, ca.OP_CONSTPOW)   # pow(x, a); CasADi writes whole-number constant exponents as products


def _literal(value: float) -> str:
    if np.isnan(value):
        return "__builtin_nan(\"\")"
    if np.isinf(value):
        return "__builtin_inf()" if value > 0 else "(-__builtin_inf())"
    return float(value).hex()


def _has_powers(function: ca.Function) -> bool:
    return any(function.instruction_id(k) in _POWERS for k in range(function.n_instructions()))


def _body(function: ca.Function, inputs: Sequence[Sequence[str]], outputs: Sequence[Sequence[str]],
          indent: str, unsafe: str | None = None) -> list[str]:
    """C statements of one lane of an SX function: every input used is read first (an output may
    overwrite an input), then the instructions in CasADi's order, on work variables w0, w1, ...
    With `unsafe` (a double lvalue), x ** a is exp(a * log(x)), and `unsafe` is set to 1 where a base is
    not positive and finite or an exponent not finite (pow's own cases: the caller runs pow there)."""
    lines = [f"double {', '.join(f'w{i}' for i in range(function.sz_w()))};"] if function.sz_w() else []
    reads, body = {}, ([f"{unsafe} = 0.0;"] if unsafe else [])
    for k in range(function.n_instructions()):
        op, args, result = function.instruction_id(k), function.instruction_input(k), function.instruction_output(k)
        if unsafe and op in _POWERS:
            base, exponent = f"w{args[0]}", f"w{args[1]}"
            body.append(f"{unsafe} = ({base} > 0) & ({base} < __builtin_inf()) & (fabs({exponent}) < __builtin_inf()) "
                        f"? {unsafe} : 1.0;")
            body.append(f"w{result[0]} = exp({exponent} * log({base}));")
        elif op == ca.OP_INPUT:
            name = reads.setdefault((args[0], args[1]), f"in{args[0]}_{args[1]}")
            body.append(f"w{result[0]} = {name};")
        elif op == ca.OP_OUTPUT:
            body.append(f"{outputs[result[0]][result[1]]} = w{args[0]};")
        elif op == ca.OP_CONST:
            body.append(f"w{result[0]} = {_literal(function.instruction_constant(k))};")
        elif op in _BINARY:
            body.append(f"w{result[0]} = {_BINARY[op].format(f'w{args[0]}', f'w{args[1]}')};")
        elif op in _UNARY:
            body.append(f"w{result[0]} = {_UNARY[op].format(f'w{args[0]}')};")
        else:
            raise ValueError(f"the compiled loop has no C for the CasADi operation {op} in {function.name()}")
    lines += [f"const double in{i}_{nz} = {inputs[i][nz]};" for (i, nz) in sorted(reads)]
    return [indent + line for line in lines + body]


def _lanes(name: str, count: int) -> list[str]:
    return [f"{name}[{i}][j]" for i in range(count)]


def _input_lanes(program: LoopProgram) -> list[str]:
    """The C of u in one lane: u[j] for one input, u[i][j] for m."""
    return ["u[j]"] if program.outputs == 1 else _lanes("u", program.outputs)


def _sequence_lanes(program: LoopProgram) -> list[str]:
    """The C of a sample's commands and noise in one lane: r_1 .. r_m, then noise_1 .. noise_m."""
    if program.outputs == 1:
        return ["seq[j]", "seq[LANES + j]"]
    return [f"seq[{i} * LANES + j]" for i in range(2 * program.outputs)]


def _substeps(program: LoopProgram, substep: ca.Function, parameters: int) -> list[str]:
    """The RK4 substeps of one sample. Where the plant has powers, every lane runs x ** a as
    exp(a log x) (powers of one base share its log: on the pneumatic servo 0.7 of pow's time); where
    that is not pow (a base not positive and finite, an exponent not finite) the substep runs again
    with pow itself, and the lanes that needed it keep that: a run's numbers depend on its own lane only."""
    n = program.states
    inputs = [_lanes("x", n), _input_lanes(program), _lanes("p", parameters)]
    lanes = ["#pragma omp simd", "for (int j = 0; j < LANES; j++) {"]
    if not _has_powers(substep):
        return [f"            for (int step = 0; step < {program.substeps}; step++) {{",
                *(" " * 16 + line for line in lanes), *_body(substep, inputs, [_lanes("x", n)], " " * 20),
                "                }", "            }"]
    return [
        f"            for (int step = 0; step < {program.substeps}; step++) {{",
        f"                double next[{n}][LANES];",
        "                double unsafe[LANES];         /* double, as all else: the lanes stay one vector wide */",
        "                int any = 0;",
        *(" " * 16 + line for line in lanes),
        *_body(substep, inputs, [_lanes("next", n)], " " * 20, unsafe="unsafe[j]"),
        "                }",
        "                for (int j = 0; j < LANES; j++) any |= unsafe[j] != 0;",
        "                if (any) {                    /* pow itself, kept where exp-log is not pow */",
        *(" " * 20 + line for line in lanes),
        *_body(substep, inputs, [_lanes("x", n)], " " * 24),
        "                    }",
        "                }",
        f"                for (int i = 0; i < {n}; i++) for (int j = 0; j < LANES; j++) "
        "x[i][j] = unsafe[j] != 0 ? x[i][j] : next[i][j];",
        "            }",
    ]


def _c_source(program: LoopProgram, sample: ca.Function, substep: ca.Function, stops: ca.Function) -> str:
    """The C of the loop: `iolgen_loop(samples, groups, carry, parameters, inputs, records)`."""
    n, law, model = program.states, program.law_size, program.model_size
    parameters = max(1, len(program.parameter_names))
    record = [f"rec[{i} * LANES + j]" for i in range(program.record)]
    sequence, inputs = _sequence_lanes(program), program.outputs
    step_body = _body(sample, [_lanes("x", n), _lanes("s", law), _lanes("m", model), _lanes("p", parameters),
                               sequence[:inputs], sequence[inputs:]],
                      [_input_lanes(program), _lanes("s", law), _lanes("m", model), record], " " * 16)
    stops_body = _body(stops, [_lanes("x", n)], [_lanes("x", n)], " " * 16)
    declarations = [f"#pragma omp declare simd notinbranch\ndouble {name}(double);" for name in VECTOR_MATH
                    if name not in ("pow", "atan2", "hypot")]
    declarations += [f"#pragma omp declare simd notinbranch\ndouble {name}(double, double);"
                     for name in ("pow", "atan2", "hypot")]
    declarations += [f"double {name}(double{', double' if name in ('fmod', 'copysign') else ''});"
                     for name in _SCALAR_MATH]
    groups = [("x", n, 0), ("s", law, n), ("m", model, n + law)]
    load = [f"            for (int i = 0; i < {size}; i++) for (int j = 0; j < LANES; j++) "
            f"{name}[i][j] = c[({offset} + i) * LANES + j];" for name, size, offset in groups]
    store = [f"            for (int i = 0; i < {size}; i++) for (int j = 0; j < LANES; j++) "
             f"c[({offset} + i) * LANES + j] = {name}[i][j];" for name, size, offset in groups]
    return "\n".join([
        "/* iol-gen: the compiled closed loop (toolchain/fastloop.py); written for one plant and design. */",
        "#include <stddef.h>",
        f"#define LANES {LANES}",
        *declarations,
        "",
        "void iolgen_loop(int samples, int groups, double *restrict carry, const double *restrict parameters,",
        "                 const double *restrict inputs, double *restrict records);",
        "void iolgen_loop(int samples, int groups, double *restrict carry, const double *restrict parameters,",
        "                 const double *restrict inputs, double *restrict records)",
        "{",
        "    for (int g = 0; g < groups; g++) {",
        f"        double x[{n}][LANES], s[{law}][LANES], m[{model}][LANES], p[{parameters}][LANES], "
        f"u{'' if inputs == 1 else f'[{inputs}]'}[LANES];",
        f"        double *c = carry + (size_t)g * {program.carry} * LANES;",
        *load,
        f"        for (int i = 0; i < {parameters}; i++) for (int j = 0; j < LANES; j++) "
        f"p[i][j] = parameters[((size_t)g * {parameters} + i) * LANES + j];",
        "        for (int k = 0; k < samples; k++) {",
        f"            const double *seq = inputs + ((size_t)g * samples + k) * {2 * inputs} * LANES;",
        f"            double *rec = records + ((size_t)g * samples + k) * {program.record} * LANES;",
        "            #pragma omp simd",
        "            for (int j = 0; j < LANES; j++) {",
        *step_body,
        "            }",
        *_substeps(program, substep, parameters),
        "            #pragma omp simd",
        "            for (int j = 0; j < LANES; j++) {",
        *stops_body,
        "            }",
        "        }",
        *store,
        "    }",
        "}",
        "",
    ])


# ---------------------------------------------------------------- compiling and loading

CACHE_BYTES = 64 * 2 ** 20               # the cache keeps its most recently used libraries up to this size in all
STALE_SECONDS = 3600                     # a staging file this old was left by a killed run: pruned
_FOLDER = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC
_LIBRARY = os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC


class _Unusable(Exception):
    """A folder or library that may not be used; the message says why."""


class _BuildFailed(Exception):
    """A compile command that cannot build a library that loads; the message says why."""


class _LoadFailed(_BuildFailed):
    """A library built that does not load (from a folder of the run's own); the message says why."""


@dataclasses.dataclass(frozen=True)
class _Folder:
    """A folder libraries are kept in, open by descriptor (what is written and loaded goes through it)."""
    path: Path
    descriptor: int


def cache_folder() -> Path:
    """Where compiled loops are kept: $XDG_CACHE_HOME/iol-gen/loops, else ~/.cache/iol-gen/loops; a relative
    XDG_CACHE_HOME is ignored, as the XDG rule says."""
    base = os.environ.get("XDG_CACHE_HOME", "")
    if not os.path.isabs(base):
        base = os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "iol-gen" / "loops"


def _build_options() -> list[tuple[str, ...]]:
    """Compile commands to try, fastest first: vectorized across the runs (on x86-64 for the widest
    vectors the CPU has), then plain C."""
    return [BASE_FLAGS + VECTOR_FLAGS + _x86_flags(), BASE_FLAGS]


def _x86_flags() -> tuple[str, ...]:
    if platform.machine() not in ("x86_64", "AMD64"):
        return ()
    try:
        cpu = next((line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags")), "")
    except OSError:
        return ()
    return next((flags for needed, flags in X86_LEVELS if needed <= set(cpu.split())), ())


@dataclasses.dataclass(frozen=True)
class CompiledLoop:
    """A loaded loop library; `compile_seconds` is 0 where it came from the cache."""
    program: LoopProgram
    library: Path
    command: tuple[str, ...]
    compile_seconds: float
    function: object                     # the ctypes function iolgen_loop

    def run(self, carry: np.ndarray, parameters: np.ndarray, inputs: np.ndarray, records: np.ndarray) -> None:
        """One stretch of samples for groups of LANES runs: carry (groups, carry, LANES) is updated in
        place; parameters (groups, P, LANES); inputs (groups, samples, 2 m, LANES) hold r and the noise;
        the C writes records (groups, samples, record, LANES). Every array C-contiguous doubles."""
        groups, samples = records.shape[:2]
        arrays = (carry, parameters, inputs, records)
        if not all(a.flags.c_contiguous and a.dtype == np.float64 for a in arrays):
            raise ValueError("the loop's arrays must be C-contiguous float64")
        pointer = ctypes.POINTER(ctypes.c_double)
        self.function(int(samples), int(groups), *(a.ctypes.data_as(pointer) for a in arrays))


def compile_loop(program: LoopProgram, compiler: str | Sequence[str] | None = None) -> CompiledLoop:
    """The loop compiled (or found in the cache) and loaded; once per content and process.
    CompilerError when the C compiler cannot build even the probe of toolchain.compiler, or
    builds no loop; OutputError when the library can be kept in no folder, or loads from none."""
    words = compiler_words(compiler)
    failure: _BuildFailed = _BuildFailed("")
    with _loading:
        for flags in _build_options():
            command = (*words, *flags)
            key = hashlib.sha256("\0".join([program.source, *command, *LIBRARIES]).encode()).hexdigest()
            if key not in _loaded:
                try:
                    _loaded[key] = _load(program, words, command, key)
                except _BuildFailed as exc:
                    failure = exc
                    continue
            return _loaded[key]
    if isinstance(failure, _LoadFailed):             # built, so not the compiler's fault: the loader's message
        raise OutputError(f"the compiled closed loop cannot be loaded (simulation.integrator: cvodes runs "
                          f"without it): {failure}", str(cache_folder()))
    raise CompilerError(f"{shlex.join(words)} cannot compile the closed loop that simulates rk4 runs "
                        f"(simulation.integrator: cvodes runs without it): {failure}", key="CC")


def _load(program: LoopProgram, compiler: list[str], command: tuple[str, ...], key: str) -> CompiledLoop:
    """The library of `key` from the cache, else compiled and kept there; where the cache cannot be used
    or written (a note on stderr says why), kept apart for this process alone (_kept_apart). _BuildFailed
    where this command builds no library that loads (the caller tries a plainer one)."""
    folder = cache_folder()
    try:
        cache = _Folder(folder, _open_cache(folder))
    except _Unusable as exc:
        _note_unused(str(exc))
        cache = None
    try:
        found = _cached(cache, key) if cache is not None else None
        if found is not None:
            return CompiledLoop(program, folder / found[0], command, 0.0, found[1])
        start = time.perf_counter()
        data = _build(program, compiler, command)
        seconds = time.perf_counter() - start
        if cache is not None:
            try:
                descriptor, name = _keep(cache, key, data)
                function = _loaded_library(descriptor, name, key)
            except _Unusable as exc:
                _note_unused(str(exc))
            else:
                _prune(cache, name)
                return CompiledLoop(program, folder / name, command, seconds, function)
    finally:
        if cache is not None:
            os.close(cache.descriptor)
    try:
        descriptor, library = _kept_apart(key, data)
    except _Unusable as exc:
        raise OutputError(f"the compiled loop can be kept nowhere: {exc} (free some space, or set "
                          "XDG_CACHE_HOME and TMPDIR to writable folders)", str(folder)) from None
    try:
        function = _loaded_library(descriptor, library.name, key)
    except _Unusable as exc:                     # in a temporary folder, where the probe loaded: a plainer build may
        raise _LoadFailed(str(exc)) from None
    return CompiledLoop(program, library, command, seconds, function)


def _open_cache(folder: Path) -> int:
    """A descriptor of the cache folder, reached from / one folder at a time: the symbolic links of its
    base ($XDG_CACHE_HOME or ~/.cache) resolved first, then each folder opened by descriptor without
    following a link (one put in its place since is refused), made 0700 where missing, and checked
    (_refusal) as opened. _Unusable says why it cannot be used."""
    if not folder.is_absolute():
        raise _Unusable(f"{folder} is not an absolute path")
    real = Path(os.path.realpath(folder.parent.parent), folder.parent.name, folder.name)
    descriptor = os.open("/", _FOLDER)
    try:
        for depth in range(1, len(real.parts) + 1):
            shown = str(Path(*real.parts[:depth]))
            if depth > 1:
                parent, descriptor = descriptor, -1
                try:
                    descriptor = _subfolder(parent, real.parts[depth - 1], shown)
                finally:
                    os.close(parent)
            refusal = _refusal(shown, os.fstat(descriptor), cache=depth == len(real.parts))
            if refusal:
                raise _Unusable(refusal)
        return descriptor
    except BaseException:
        if descriptor >= 0:
            os.close(descriptor)
        raise


def _subfolder(parent: int, name: str, shown: str) -> int:
    """The folder `name` in the folder open at `parent`, opened without following a link (made 0700 first
    where missing); _Unusable naming `shown` where it cannot be."""
    try:
        try:
            return os.open(name, _FOLDER, dir_fd=parent)
        except FileNotFoundError:
            with contextlib.suppress(FileExistsError):          # another process made it meanwhile
                os.mkdir(name, 0o700, dir_fd=parent)
            return os.open(name, _FOLDER, dir_fd=parent)
    except OSError as exc:
        raise _Unusable(f"{shown} is a symbolic link" if _is_link(parent, name, exc) else _reason(shown, exc)) from None


def _is_link(parent: int, name: str, exc: OSError) -> bool:
    """Whether `exc`, from opening `name` as a folder without following links, says it is a symbolic link:
    ELOOP, or ENOTDIR for a link to a folder (as Linux says for O_DIRECTORY|O_NOFOLLOW)."""
    if exc.errno == errno.ELOOP:
        return True
    try:
        return exc.errno == errno.ENOTDIR and stat.S_ISLNK(os.stat(name, dir_fd=parent, follow_symlinks=False).st_mode)
    except OSError:
        return False


def _refusal(path: str, info: os.stat_result, cache: bool) -> str:
    """Why a folder may not be the cache (`cache`) or a folder above it; '' where it may. The cache must be
    this user's and writable by nobody else; a folder above, root's or this user's, and writable by nobody
    else or sticky (as /tmp: nobody may rename or remove there what is not theirs)."""
    if info.st_uid not in ((os.geteuid(),) if cache else (0, os.geteuid())):
        return f"{path} belongs to another user (uid {info.st_uid})"
    if info.st_mode & 0o022 and (cache or not info.st_mode & stat.S_ISVTX):
        return f"{path} may be written by others (mode {stat.S_IMODE(info.st_mode):o})"
    return ""


def _reason(path: object, exc: OSError) -> str:
    return f"{path}: {exc.strerror or exc}"


_noted: set[str] = set()


def _note_unused(reason: str) -> None:
    """Say once on stderr why the cache is not used (each run then compiles its loops again); a sweep's
    worker processes say nothing (their parent has)."""
    if reason not in _noted and multiprocessing.parent_process() is None:
        _noted.add(reason)
        print(f"iol-gen: note: the compiled-loop cache is not used ({reason}): each loop is compiled for this "
              "run alone", file=sys.stderr)


def _kept_apart(key: str, data: bytes) -> tuple[int, Path]:
    """The library written into a temporary folder of its own (0700), which is removed once the library is
    open: (a descriptor open on it, where it was). The cache of a process whose user's cannot be used;
    _Unusable where it cannot be written."""
    try:
        with tempfile.TemporaryDirectory(prefix="iol-gen-loop-", ignore_cleanup_errors=True) as path:
            descriptor = os.open(path, _FOLDER)
            try:
                refusal = _refusal(path, os.fstat(descriptor), cache=True)     # what is open is what was made
                if refusal:
                    raise _Unusable(refusal)
                reader, name = _keep(_Folder(Path(path), descriptor), key, data)
            finally:
                os.close(descriptor)
    except OSError as exc:
        raise _Unusable(_reason(exc.filename or tempfile.gettempdir(), exc)) from None
    return reader, Path(path) / name


def _library_name(key: str, data: bytes) -> str:
    """loop-KEY-CHECK.so: CHECK, of the key and the library's bytes, ties the file to its key and shows one
    cut short (a power cut) or changed."""
    check = hashlib.sha256(key.encode() + b"\0" + data).hexdigest()
    return f"loop-{key[:32]}-{check[:32]}.so"


def _cached(folder: _Folder, key: str) -> tuple[str, object] | None:
    """(name, iolgen_loop) of the library of `key` in `folder`, checked and loaded; None where none passes.
    One that fails its check or its load is removed (and built again), and one used is touched: the
    least recently used are pruned first."""
    prefix = f"loop-{key[:32]}-"
    try:
        names = sorted(os.listdir(folder.descriptor))
    except OSError:                              # a folder this user may not list: nothing found
        return None
    for name in names:
        if not (name.startswith(prefix) and name.endswith(".so")):
            continue
        try:
            descriptor = os.open(name, _LIBRARY, dir_fd=folder.descriptor)
        except OSError:
            continue
        try:
            function = _loaded_library(descriptor, name, key)
        except _Unusable:
            with contextlib.suppress(OSError):
                os.unlink(name, dir_fd=folder.descriptor)
            continue
        with contextlib.suppress(OSError):      # a read-only cache is still read
            os.utime(descriptor)
        return name, function
    return None


_held: list[int] = []                    # descriptors of the libraries loaded, open for the process's life


def _loaded_library(descriptor: int, name: str, key: str) -> object:
    """iolgen_loop of the library open at `descriptor`, checked, then loaded (_opened: the file checked is
    the file loaded, whatever its folder holds by then). Checked:
    a regular file of this user's that nobody else may write, whose bytes match `name` for `key`
    (_library_name; before dlopen, which a truncated file kills with SIGBUS). On success the descriptor
    stays open (dlopen knows a library by its path: a number used again would give the first library);
    otherwise it is closed and _Unusable says why."""
    try:
        info = os.fstat(descriptor)
        if not stat.S_ISREG(info.st_mode) or not _ours(info):
            raise _Unusable(f"{name} is not a file of this user's alone")
        chunks, offset = [], 0
        while chunk := os.pread(descriptor, 1 << 20, offset):
            chunks.append(chunk)
            offset += len(chunk)
        data = b"".join(chunks)
        if _library_name(key, data) != name:
            raise _Unusable(f"{name} does not match its check (cut short or changed)")
        function = _opened(descriptor, key, data).iolgen_loop
    except (OSError, AttributeError) as exc:
        os.close(descriptor)
        raise _Unusable(f"{name} cannot be loaded: {exc}") from None
    except BaseException:
        os.close(descriptor)
        raise
    _held.append(descriptor)
    function.restype = None
    return function


def _opened(descriptor: int, key: str, data: bytes) -> ctypes.CDLL:
    """The library open at `descriptor`, whose bytes `data` were checked, loaded: through the descriptor
    (/proc/self/fd/N), else (no /proc) from a copy of `data` written into a fresh private folder, its
    folders from / checked as the cache's are (nobody else can swap what the path names), removed as
    soon as it is loaded. _Unusable where that folder cannot be made or used."""
    path = _descriptor_path(descriptor)
    if path is not None:
        return ctypes.CDLL(path)
    try:
        private = Path(os.path.realpath(tempfile.mkdtemp(prefix="iol-gen-load-")))
    except OSError as exc:
        raise _Unusable(_reason(exc.filename or tempfile.gettempdir(), exc)) from None
    try:
        folder = _Folder(private, _open_cache(private))
        try:
            reader, name = _keep(folder, key, data)
            os.close(reader)
        finally:
            os.close(folder.descriptor)
        return ctypes.CDLL(str(private / name))
    finally:
        shutil.rmtree(private, ignore_errors=True)


def _descriptor_path(descriptor: int) -> str | None:
    """/proc/self/fd/N, where it reaches the file open at `descriptor`; None where it does not (no /proc)."""
    path = f"/proc/self/fd/{descriptor}"
    try:
        return path if os.path.samestat(os.stat(path), os.fstat(descriptor)) else None
    except OSError:
        return None


def _ours(info: os.stat_result) -> bool:
    """Whether a file is this user's and nobody else may write it."""
    return info.st_uid == os.geteuid() and not info.st_mode & 0o022


def _build(program: LoopProgram, compiler: list[str], command: tuple[str, ...]) -> bytes:
    """The library's bytes, compiled in a temporary folder after the compiler's probe; _BuildFailed with
    the compiler's first lines where it fails."""
    with tempfile.TemporaryDirectory(prefix="iol-gen-loop-") as scratch:
        check_compiler(compiler, Path(scratch) / "probe")
        source, library = Path(scratch) / "loop.c", Path(scratch) / "loop.so"
        source.write_text(program.source, encoding="utf-8")
        try:
            result = subprocess.run([*command, "-o", str(library), "-x", "c", str(source), *LIBRARIES],
                                    capture_output=True, encoding="utf-8", errors="replace", timeout=COMPILER_SECONDS)
        except subprocess.TimeoutExpired:
            raise _BuildFailed(f"it did not finish within {COMPILER_SECONDS} s") from None
        except OSError as exc:
            raise _BuildFailed(exc.strerror or str(exc)) from None
        if result.returncode != 0:
            raise _BuildFailed("\n    ".join((result.stderr + result.stdout).strip().splitlines()[:6]))
        try:
            return library.read_bytes()
        except OSError:
            raise _BuildFailed("it exited 0 but wrote no library") from None


def _keep(folder: _Folder, key: str, data: bytes) -> tuple[int, str]:
    """`data` written into `folder` as the library of `key`: (a descriptor open on it, its name). Written
    through a staging file, fsynced before its rename (a power cut leaves all of the library or none),
    the folder fsynced after; _Unusable where it cannot be written (a full or read-only folder)."""
    name = _library_name(key, data)
    staged = f".{name}.{os.getpid()}.{threading.get_ident()}.tmp"
    reader = -1
    try:
        writer = os.open(staged, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o700,
                         dir_fd=folder.descriptor)
        try:
            os.fchmod(writer, 0o755)                 # writable by its owner only, whatever the umask
            view = memoryview(data)
            while view:
                view = view[os.write(writer, view):]
            os.fsync(writer)
        finally:
            os.close(writer)
        reader = os.open(staged, _LIBRARY, dir_fd=folder.descriptor)   # this file, renamed or pruned since
        os.replace(staged, name, src_dir_fd=folder.descriptor, dst_dir_fd=folder.descriptor)
        os.fsync(folder.descriptor)
    except OSError as exc:
        if reader >= 0:
            os.close(reader)
        with contextlib.suppress(OSError):
            os.unlink(staged, dir_fd=folder.descriptor)
        raise _Unusable(_reason(folder.path, exc)) from None
    return reader, name


def _prune(folder: _Folder, kept: str) -> None:
    """The cache cut to CACHE_BYTES of libraries, the least recently used (the oldest modification time: a
    load touches its library) removed first, never `kept`; staging files older than STALE_SECONDS removed."""
    now, libraries, total = time.time(), [], 0
    for name in os.listdir(folder.descriptor):
        try:
            info = os.stat(name, dir_fd=folder.descriptor, follow_symlinks=False)
        except OSError:
            continue
        if name.startswith(".loop-") and name.endswith(".tmp") and now - info.st_mtime > STALE_SECONDS:
            with contextlib.suppress(OSError):
                os.unlink(name, dir_fd=folder.descriptor)
        elif name.startswith("loop-") and name.endswith(".so"):
            total += info.st_size
            if name != kept:
                libraries.append((info.st_mtime, name, info.st_size))
    for _, name, size in sorted(libraries):
        if total <= CACHE_BYTES:
            break
        with contextlib.suppress(OSError):
            os.unlink(name, dir_fd=folder.descriptor)
        total -= size


# ---------------------------------------------------------------- runs

@dataclasses.dataclass(frozen=True, eq=False)
class LoopRuns:
    """The recorded samples of a batch of runs, one row per run: `records` (B, N, record); the fields
    x (B, N, n) at t_k, y, measured y, y_m, u (B, N; a MIMO loop: (B, N, m)), estimates (B, N, E);
    x_final (B, n) after the last sample."""
    program: LoopProgram
    records: np.ndarray
    x_final: np.ndarray

    def _field(self, index: int) -> np.ndarray:
        """The record's field `index` after x: 0 its size, 1 .. 4 y, measured y, y_m, u (m entries each)."""
        n, m = self.program.states, self.program.outputs
        if index == 0 or m == 1:
            return self.records[:, :, n + index]
        start = n + 1 + (index - 1) * m
        return self.records[:, :, start:start + m]

    @property
    def x(self) -> np.ndarray:
        return self.records[:, :, :self.program.states]

    @property
    def state_size(self) -> np.ndarray:
        """max |x_i| at t_k (NaN where one is NaN)."""
        return self._field(0)

    @property
    def y(self) -> np.ndarray:
        return self._field(1)

    @property
    def y_measured(self) -> np.ndarray:
        return self._field(2)

    @property
    def y_m(self) -> np.ndarray:
        return self._field(3)

    @property
    def u(self) -> np.ndarray:
        return self._field(4)

    @property
    def estimates(self) -> np.ndarray:
        return self.records[:, :, self.program.states + 1 + 4 * self.program.outputs:]

    def divergence(self, bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(samples run, diverged) per run, as simulate counts them: a run stops at the first sample
        whose u (some entry of it), or the state after it, is not finite or exceeds its bound (that
        sample is kept)."""
        bound = np.asarray(bounds, dtype=float)[:, None]
        u = self.u.reshape(*self.u.shape[:2], -1)            # (B, N, m)
        with np.errstate(invalid="ignore"):
            final = np.where(np.all(np.isfinite(self.x_final), axis=1), np.max(np.abs(self.x_final), axis=1), np.nan)
            size_next = np.concatenate([self.state_size[:, 1:], final[:, None]], axis=1)
            bad = ~np.all(np.isfinite(u) & (np.abs(u) <= bound[:, :, None]), axis=2) | ~(size_next <= bound)
        diverged = bad.any(axis=1)
        samples = np.where(diverged, np.argmax(bad, axis=1) + 1, self.u.shape[1])
        return samples, diverged


def run_loops(loop: CompiledLoop, x0: np.ndarray, law_states: np.ndarray, start_outputs: np.ndarray,
              parameters: np.ndarray, commands: np.ndarray, noise: np.ndarray,
              progress: Callable[[float], None] | None = None) -> LoopRuns:
    """B closed-loop runs: initial states x0 (B, n), controller states (B, law), initial outputs (B,)
    or (B, m) (the reference models start there at rest), parameters (B, P) in program.parameter_names
    order, commands and noise (B, N) or (B, N, m). The samples go in stretches of at most STRETCH
    (CHUNKS with `progress`, reported after each); the padding lanes are dropped after each."""
    program = loop.program
    runs, samples = commands.shape[:2]
    groups = -(-runs // LANES)
    padded = groups * LANES

    def lanes(values: np.ndarray) -> np.ndarray:
        """(B, ...) -> (groups, ..., LANES), padded with copies of the last run."""
        values = np.asarray(values, dtype=float)
        values = np.concatenate([values, np.repeat(values[-1:], padded - runs, axis=0)])
        return np.ascontiguousarray(np.moveaxis(values.reshape(groups, LANES, *values.shape[1:]), 1, -1))

    model = np.zeros((runs, program.model_size))
    model[:, list(program.model_starts)] = np.reshape(start_outputs, (runs, -1))
    carry = lanes(np.concatenate([x0, law_states, model], axis=1))
    p = lanes(parameters if parameters.shape[1] else np.zeros((runs, 1)))
    inputs = lanes(np.concatenate([np.reshape(commands, (runs, samples, -1)), np.reshape(noise, (runs, samples, -1))],
                                  axis=2))
    stretches = max(CHUNKS if progress is not None else 1, -(-samples // STRETCH))
    edges = np.linspace(0, samples, min(samples, stretches) + 1).astype(int)
    records = np.empty((runs, samples, program.record))
    for first, last in zip(edges[:-1], edges[1:]):
        stretch = np.empty((groups, last - first, program.record, LANES))
        loop.run(carry, p, np.ascontiguousarray(inputs[:, first:last]), stretch)
        records[:, first:last] = np.moveaxis(stretch, -1, 1).reshape(padded, last - first, program.record)[:runs]
        if progress is not None:
            progress(last / samples)
    final = np.moveaxis(carry, -1, 1).reshape(padded, program.carry)[:runs]
    return LoopRuns(program=program, records=records, x_final=final[:, :program.states])


# ---------------------------------------------------------------- one simulation

def closed_loop(plant: PlantSpec, design: Design, compiler: str | Sequence[str] | None = None,
                controller: str = "tdo") -> CompiledLoop:
    """The compiled loop of simulate's run of `plant` under `design` (simulation.substeps RK4 steps)."""
    return compile_loop(loop_program(plant, design, plant.simulation.substeps, controller), compiler)


def simulate_run(plant: PlantSpec, design: Design, controller: str, parameter_overrides: dict | None,
                 x0: np.ndarray, y0: float, u0: float, commands: np.ndarray, noise: np.ndarray, bound: float,
                 progress: Callable[[float], None] | None = None):
    """simulate's run through the compiled loop, the controller started at rest at y0 with u0 (vectors of
    m for a MIMO plant, as commands and noise (N, m)): (x, y, measured y, u, estimates, samples run,
    diverged), cut where the run diverged, as simulate's (and simulate_mimo's) loop."""
    loop = closed_loop(plant, design, controller=controller)
    law_state = start_state(plant, design, controller, y0, u0)
    values = list(parameter_values(plant, parameter_overrides, simulated=True).values())
    runs = run_loops(loop, x0[None], law_state[None], np.asarray(y0, dtype=float)[None],
                     np.array([values]).reshape(1, len(values)),
                     commands[None], noise[None], progress)
    samples, diverged = runs.divergence(np.array([bound]))
    k = int(samples[0])
    return (runs.x[0, :k], runs.y[0, :k], runs.y_measured[0, :k], runs.u[0, :k], runs.estimates[0, :k], k,
            bool(diverged[0]))
