"""Verification of a MIMO plant's generated C and Python against the CasADi reference law, input by input.

As for one input (toolchain.verify): the loop is closed once through the reference law
(toolchain.mimo.reference, `simulate_mimo` with 'tdo'); at every sample the same measured y_k (m numbers) and
commands r_k go to the compiled C step and to the generated Python step, and every entry u_j,k of theirs is
compared with the reference's.

Tolerances, per input j (max over the run of |u_j - u_ref,j|):
- double arithmetic (the C of a double design, and the Python): 1e-9 times the largest |u_ref| of the run over
  every input (one scale: with a full B_hat^-1 every input's rounding follows every channel's magnitudes);
- the C of a float design: `mimo_float_tolerance`, the single-input rounding-noise model (verify.float_tolerance)
  with the MIMO law's values and its linearization, CONFIDENCE sigma of input j's noise.
"""
from __future__ import annotations

import dataclasses
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ..closed_loop import MAX_STEPS
from ..design import json_number
from ..reference import law_jacobians
from ..spec import PlantSpec
from ..controllers import (GeneratedCodeError, check_verifiable, compile_controller, load_python_controller,
                           probed_compiler, write_fresh)
from ..tolerances import (CONFIDENCE, DOUBLE_RELATIVE_TOLERANCE, FLOAT_NOISE_REFUSED, FLOAT_NOISE_WARNING,
                          FLOAT_UNIT_ROUNDOFF, FloatBound, closing_lines, comparison_line, delayed, float_model_json,
                          head_json, noise_gains)
from .design import MimoDesign, make_mimo_design
from .reference import mimo_law_layout, mimo_reference_law
from .simulation import MimoSimulationResult, simulate_mimo


def run_mimo_controller(controller, ys: np.ndarray, rs: np.ndarray, start: tuple[Sequence[float], Sequence[float]]
                        ) -> np.ndarray:
    """`controller.reset(*start)`, then u_k = controller.step(y_k, r_k) (rows of m) for the whole sequence."""
    try:
        controller.reset(*(list(map(float, v)) for v in start))
        return np.array([controller.step(list(map(float, y)), list(map(float, r))) for y, r in zip(ys, rs)],
                        dtype=float).reshape(len(ys), ys.shape[1])
    except Exception as exc:
        raise GeneratedCodeError(f"the code fails: {type(exc).__name__}: {exc}") from None


# ---------------------------------------------------------------- the float tolerance

def mimo_law_linearization(design: MimoDesign) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C, D) of the MIMO law without input limits: s+ = A s + B [y, r], u = C s + D [y, r]."""
    return law_jacobians(mimo_reference_law(dataclasses.replace(design, input_limits=None)),
                         mimo_law_layout(design).size, design.num_outputs)


def mimo_float_tolerance(design: MimoDesign, result: MimoSimulationResult) -> tuple[FloatBound, ...]:
    """How far each input of the float C may stray from the double reference law over the run `result`: one
    FloatBound per input.

    The model of toolchain.verification.float_tolerance, for the values the MIMO step computes (u_j, w_i, zhat_i,j):
    each rounding an independent error uniform within +-2^-24 |x|; every computed value through at most
    n = r_max + m + 6 roundings (the longest chain, u_j's, sums a row of B_hat^-1 over m channels: m - 1 more
    than one input's r + 7), each bounded by M, the sum of the magnitudes of the terms of its equation at its
    largest over the reference run (u_j's M enters w_i's through alpha_i |B_hat_ij|, w_i's zhat_i,r_i's through
    Ts); y_i and r_i rounded once each. The errors travel through the law's own linear dynamics
    (mimo_law_linearization) to each u_j; the tolerance is CONFIDENCE sigma at the last sample. The delay lines
    start holding u0 (w at 0), as the run does.
    """
    layout, m, d = mimo_law_layout(design), design.num_outputs, design.tdc_delay_samples
    channels, estimates = design.channels, result.derivative_estimates
    b_hat, b_inv = np.abs(np.array(design.b_hat)), np.abs(np.array(design.b_hat_inverse))
    columns = np.cumsum([0] + [c.relative_degree + 1 for c in channels])
    zhat = [np.abs(estimates[:, columns[i]:columns[i + 1] - 1]) for i in range(m)]
    w = np.abs(np.column_stack([estimates[:, columns[i + 1] - 1] for i in range(m)]))
    e = np.abs(np.column_stack([estimates[:, columns[i]] for i in range(m)]) - result.y_measured)
    u, r = np.abs(result.u), np.abs(result.r)
    u0 = np.abs(np.array(result.start_input))
    model = np.column_stack([zhat[i] @ np.abs(c.reference_coefficients) + abs(c.reference_gain) * r[:, i]
                             for i, c in enumerate(channels)])
    m_u = np.max(delayed(u, d, u0) + (delayed(w, d, 0.0) + model) @ b_inv.T, axis=0)
    m_w, m_zhat = [], []
    for i, c in enumerate(channels):
        ds, k = c.tdo_delay_samples, np.abs(c.tdo_gains)
        terms = abs(c.alpha) * (delayed(w, ds, 0.0)[:, i] + (u + delayed(u, ds, u0)) @ b_hat[i]) + k[-1] * e[:, i]
        m_w.append(float(np.max(terms)) + abs(c.alpha) * float(b_hat[i] @ m_u))
        z = zhat[i]
        m_zhat += [float(np.max(z[:, j] + design.sample_time * (z[:, j + 1] + k[j] * e[:, i])))
                   for j in range(c.relative_degree - 1)]
        m_zhat.append(float(np.max(z[:, -1])) + design.sample_time * m_w[-1])

    a, b, c_matrix, d_matrix = mimo_law_linearization(design)
    sources = 2 * m + layout.observer_size                   # u_j, w_i, zhat_i,j: where each enters the state
    computed = np.zeros((layout.size, sources))
    for j in range(m):
        computed[layout.u_past(1).start + j, j] = computed[layout.last_input.start + j, j] = 1.0
        computed[layout.w_past(1).start + j, m + j] = 1.0
    for k in range(layout.observer_size):
        computed[k, 2 * m + k] = 1.0
    roundings = max(c.relative_degree for c in channels) + m + 6
    names = [*(f"u_{name}" for name in design.inputs), *(f"w_{name}" for name in design.outputs),
             *(f"zhat_{out}_{j + 1}" for out, c in zip(design.outputs, channels) for j in range(c.relative_degree)),
             *(f"y_{out}" for out in design.outputs), *(f"r_{out}" for out in design.outputs)]
    magnitudes = np.array([*m_u, *m_w, *m_zhat, *np.max(np.abs(result.y_measured), axis=0), *np.max(r, axis=0)])
    weights = np.concatenate((np.full(sources, float(roundings)), np.ones(2 * m)))
    bounds = []
    for j in range(m):
        direct = np.concatenate((np.eye(sources)[j], d_matrix[j]))    # u_j's own rounding is in u_j
        to_u = noise_gains(a, np.hstack((computed, b)), c_matrix[j], direct, result.samples)
        sigma = FLOAT_UNIT_ROUNDOFF / math.sqrt(3.0) * math.sqrt(float(np.sum(weights * (to_u * magnitudes) ** 2)))
        bounds.append(FloatBound(tolerance=CONFIDENCE * sigma, sigma=sigma, roundings=roundings,
                                 magnitudes=dict(zip(names, map(float, magnitudes))),
                                 noise_gains=dict(zip(names, map(float, to_u)))))
    return tuple(bounds)


def float_noise_shares(design: MimoDesign, result: MimoSimulationResult, bounds: Sequence[FloatBound]
                       ) -> tuple[float | None, ...]:
    """Per input: the float noise predicted at u_j (its bound's tolerance) over u_j's range (design.input_limits[j],
    else the span of u_j over the run); None where the input has no range."""
    shares = []
    for j, bound in enumerate(bounds):
        limits = design.input_limits[j] if design.input_limits is not None else None
        span = limits[1] - limits[0] if limits is not None else (float(np.ptp(result.u[:, j])) if result.samples else 0.0)
        shares.append(bound.tolerance / span if span > 0 else None)
    return tuple(shares)


def _float_noise(plant: PlantSpec, design: MimoDesign, bounds: Sequence[FloatBound] | None,
                 shares: Sequence[float | None]) -> tuple[str, ...]:
    """Warnings for inputs whose float noise share is over FLOAT_NOISE_WARNING; a PlantError at design.precision
    over FLOAT_NOISE_REFUSED (as for one input)."""
    warnings = []
    for name, bound, share in zip(design.inputs, bounds or (), shares):
        if share is None or share <= FLOAT_NOISE_WARNING:
            continue
        said = (f"in float the rounding noise at {name} is predicted at up to {bound.tolerance:.3g} ({CONFIDENCE:g} "
                f"sigma of the float rounding model over this run), {share:.0%} of its range")
        if share > FLOAT_NOISE_REFUSED:
            raise plant.error("design.precision", f"{said}: a float build would not carry out this design (refused "
                                                  f"above {FLOAT_NOISE_REFUSED:.0%}); use precision: double")
        warnings.append(f"{said} (warned above {FLOAT_NOISE_WARNING:.0%}, refused above {FLOAT_NOISE_REFUSED:.0%}): "
                        f"consider precision: double")
    return tuple(warnings)


# ---------------------------------------------------------------- verification

@dataclass(frozen=True)
class ChannelVerification:
    """One input j of a MIMO verification."""
    input: str
    max_abs_u: float                  # largest |u_ref,j|
    max_abs_u_error_c: float          # inf where the C could not be run
    max_abs_u_error_python: float
    tolerance_c: float
    tolerance_python: float
    float_bound: FloatBound | None    # the model behind tolerance_c for a float design
    float_noise_share: float | None

    @property
    def passed(self) -> bool:
        return self.max_abs_u_error_c <= self.tolerance_c and self.max_abs_u_error_python <= self.tolerance_python


@dataclass(frozen=True)
class MimoVerification:
    """The generated C and Python of a MIMO plant against the reference law over one closed-loop run, input by
    input (`channels`); the single-input names (max_abs_u, max_abs_u_error_c, ...) are the largest over them."""
    name: str
    plant_file: str
    generated: str                          # "fresh" or the folder that was verified
    precision: str
    samples: int
    diverged: bool
    channels: tuple[ChannelVerification, ...]
    start_output: tuple[float, ...]
    start_input: tuple[float, ...]
    start_note: str
    warnings: tuple[str, ...]
    checks_passed: bool
    check_failures: tuple[str, ...]
    errors: tuple[str, ...]

    @property
    def passed(self) -> bool:
        return not self.errors and all(channel.passed for channel in self.channels)

    @property
    def max_abs_u(self) -> float:
        return max(channel.max_abs_u for channel in self.channels)

    @property
    def max_abs_u_error_c(self) -> float:
        return max(channel.max_abs_u_error_c for channel in self.channels)

    @property
    def max_abs_u_error_python(self) -> float:
        return max(channel.max_abs_u_error_python for channel in self.channels)

    @property
    def tolerance_c(self) -> float:
        """The smallest input's (double: every input has the same); `passed` compares each with its own."""
        return min(channel.tolerance_c for channel in self.channels)

    @property
    def tolerance_python(self) -> float:
        return min(channel.tolerance_python for channel in self.channels)

    def to_json(self) -> dict:
        """What `iol-gen verify --json` prints (mimo_verification_json)."""
        return mimo_verification_json(self)


def _max_errors(u: np.ndarray | None, reference: np.ndarray) -> tuple[float, ...]:
    if u is None:
        return (math.inf,) * reference.shape[1]
    error = np.abs(u - reference)
    return tuple(float(np.max(error[:, j])) if np.all(np.isfinite(error[:, j])) else math.inf
                 for j in range(reference.shape[1]))


def verify_mimo(plant: PlantSpec, analysis, generated: Path | None = None, compiler: str | Sequence[str] | None = None,
                max_steps: int = MAX_STEPS) -> MimoVerification:
    """toolchain.verification.verify for a MIMO plant (the same arguments, errors and order of checks)."""
    design = make_mimo_design(plant, analysis, force=True)
    check_verifiable(plant, design.sample_time, generated, max_steps)
    name, m = plant.name, design.num_outputs
    errors: list[str] = []
    u_c = u_python = None
    with tempfile.TemporaryDirectory(prefix="iol-gen-verify-") as scratch:
        compiler = probed_compiler(plant, compiler, Path(scratch) / "build")
        result = simulate_mimo(plant, design, "tdo", max_steps=max_steps)
        bounds = mimo_float_tolerance(design, result) if design.precision == "float" else None
        shares = float_noise_shares(design, result, bounds) if bounds else None
        warnings = _float_noise(plant, design, bounds, shares or ())
        start = (result.start_output, result.start_input)
        source_dir = Path(generated) if generated is not None else Path(scratch) / "generated"
        if generated is None:
            write_fresh(plant, analysis, source_dir)
        try:
            c_controller = compile_controller(source_dir, name, design.precision, Path(scratch) / "build", compiler,
                                              outputs=m)
            u_c = run_mimo_controller(c_controller, result.y_measured, result.r, start)
        except GeneratedCodeError as exc:
            errors.append(f"C: {exc}")
        try:
            u_python = run_mimo_controller(load_python_controller(source_dir / f"{name}.py"), result.y_measured,
                                           result.r, start)
        except GeneratedCodeError as exc:
            errors.append(f"Python: {exc}")

    tolerance_double = DOUBLE_RELATIVE_TOLERANCE * float(np.max(np.abs(result.u)))
    errors_c, errors_python = _max_errors(u_c, result.u), _max_errors(u_python, result.u)
    channels = tuple(ChannelVerification(
        input=design.inputs[j], max_abs_u=float(np.max(np.abs(result.u[:, j]))), max_abs_u_error_c=errors_c[j],
        max_abs_u_error_python=errors_python[j], tolerance_c=bounds[j].tolerance if bounds else tolerance_double,
        tolerance_python=tolerance_double, float_bound=bounds[j] if bounds else None,
        float_noise_share=shares[j] if bounds else None) for j in range(m))
    return MimoVerification(
        name=name, plant_file=plant.file, generated="fresh" if generated is None else Path(generated).as_posix(),
        precision=design.precision, samples=result.samples, diverged=result.diverged, channels=channels,
        start_output=result.start_output, start_input=result.start_input, start_note=result.start_note,
        warnings=warnings, checks_passed=design.checks.passed, check_failures=design.checks.failures,
        errors=tuple(errors))


def mimo_verification_json(verification: MimoVerification) -> dict:
    """The contract's keys (passed, max_abs_u_error_c and max_abs_u_error_python: the largest over the inputs,
    samples) and, under "channels", one entry per input; non-finite numbers (code that could not run) as null."""
    v = verification
    channels = []
    for channel in v.channels:
        entry = {"input": channel.input, "passed": channel.passed, "max_abs_u": json_number(channel.max_abs_u),
                 "max_abs_u_error_c": json_number(channel.max_abs_u_error_c),
                 "max_abs_u_error_python": json_number(channel.max_abs_u_error_python),
                 "tolerance_c": json_number(channel.tolerance_c),
                 "tolerance_python": json_number(channel.tolerance_python)}
        if channel.float_bound is not None:
            entry["float_model"] = float_model_json(channel.float_bound, channel.float_noise_share)
        channels.append(entry)
    return {
        **head_json(v),
        "diverged": v.diverged,
        "checks_passed": v.checks_passed,
        "errors": list(v.errors),
        "start_output": [json_number(x) for x in v.start_output],
        "start_input": [json_number(x) for x in v.start_input],
        "warnings": list(v.warnings),
        "channels": channels,
    }


def mimo_verification_text(verification: MimoVerification) -> str:
    """A few lines for people: one per input and implementation."""
    v = verification
    source = "freshly generated code" if v.generated == "fresh" else f"the code in {v.generated}/"
    double_rule = f"{DOUBLE_RELATIVE_TOLERANCE:g} max|u|"
    c_rule = f"float rounding model, {CONFIDENCE:g} sigma" if v.precision == "float" else double_rule
    lines = [f"verify {v.name} ({v.plant_file}): {source}, C in {v.precision}, against the CasADi reference law, "
             f"{len(v.channels)} inputs",
             f"  closed loop through the reference law: {v.samples} samples"
             + (" (the loop diverged; compared up to there)" if v.diverged else ""),
             "  every implementation started at rest at y0 = (" + ", ".join(f"{x:.6g}" for x in v.start_output)
             + ") with u0 = (" + ", ".join(f"{x:.6g}" for x in v.start_input) + ")"
             + (f" ({v.start_note})" if v.start_note else "")]
    for channel in v.channels:
        lines.append(f"  {channel.input}: largest |u_ref| = {channel.max_abs_u:.4g}")
        lines += [comparison_line("C:", channel.max_abs_u_error_c, channel.tolerance_c, c_rule, "    "),
                  comparison_line("Python:", channel.max_abs_u_error_python, channel.tolerance_python, double_rule,
                                  "    ")]
    return "\n".join(lines + closing_lines(v)) + "\n"
