"""Verification (stage 6): the generated C and Python against the CasADi reference law, sample by sample.

The loop is closed through the reference law (`simulate` with the 'tdo' controller: the plant
integrated by CasADi with the reference's u). At every sample the same measured y_k and command
r_k then go to the compiled C step and to the generated Python step, and their u_k are compared
with the reference's. One shared y sequence, not three loops: separately closed loops drift apart
through the plant (the paper's design has a slowly unstable mode), which says nothing about the code.

Tolerances (max over the run of |u - u_ref|):
- double arithmetic (the C of a double design, and the Python, which always computes in double):
  1e-9 times the largest |u_ref| of the run;
- the C of a float design: `float_tolerance`, a rounding-noise model of the float step carried
  through the law's own dynamics.
"""
from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .analysis import Analysis
from .closed_loop import MAX_STEPS
from .controllers import (GeneratedCodeError, check_verifiable, compile_controller, load_python_controller,
                          probed_compiler, write_fresh)
from .design import Design, json_number
from .mimo.verification import MimoVerification, mimo_verification_text, verify_mimo
from .pipeline import design_for
from .reference import law_linearization, law_state_layout
from .simulation import SimulationResult, simulate
from .spec import PlantSpec
from .tolerances import (CONFIDENCE, DOUBLE_RELATIVE_TOLERANCE, FLOAT_NOISE_REFUSED, FLOAT_NOISE_WARNING,
                         FLOAT_UNIT_ROUNDOFF, FloatBound, closing_lines, comparison_line, delayed, float_model_json,
                         head_json, noise_gains)


def run_controller(controller, ys: Sequence[float], rs: Sequence[float],
                   start: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """`controller.reset(*start)`, then u_k = controller.step(y_k, r_k) for the whole sequence."""
    try:
        controller.reset(*start)
        return np.array([controller.step(float(y), float(r)) for y, r in zip(ys, rs)], dtype=float)
    except Exception as exc:
        raise GeneratedCodeError(f"the code fails: {type(exc).__name__}: {exc}") from None


# ---------------------------------------------------------------- the float tolerance







def float_tolerance(design: Design, result: SimulationResult) -> FloatBound:
    """How far the float C may stray from the double reference law over the run `result`.

    Model (the statistical rounding model of floating-point error analysis): every rounding to
    float is an independent error, uniform within +-u |x| (u = 2^-24), variance u^2 |x|^2 / 3.
    - Each value the step computes (u_k, w_k, zhat_i,k+1) goes through n = r + 7 roundings at
      most (its operations and its constants rounded to float; the longest chain, u_k's, has
      r + 6), each bounded by M, the sum of the magnitudes of the terms of its equation
      (ERRATA.md), taken at its largest over the reference run; an error of u_k reaches w_k
      (alpha b_hat u_k) and an error of w_k reaches zhat_r,k+1 (Ts w_k) in the same step, so
      those M include the other's M. Before the start the delay lines hold u0 (w at 0), as the run does.
    - y_k and r_k are rounded once each, entering the law as its inputs.
    - The errors travel through the law's own linear dynamics (A, B, C, D of law_linearization:
      the observer, both delay lines; y is shared, so the plant is not in this loop). The TDC law
      has a pole at 1 (its integral action), so errors do not die out: sigma grows with the run.
    The tolerance is CONFIDENCE (6) standard deviations at the last sample. It is a model, not a
    worst case: the worst case (every rounding the same sign, forever) grows linearly with the run
    and is far too large to detect anything. Input limits are left out of the dynamics (clipping
    only shrinks an error where it acts).
    """
    r_deg, d, ds = design.relative_degree, design.tdc_delay_samples, design.tdo_delay_samples
    estimates = result.derivative_estimates
    e = np.abs(estimates[:, 0] - result.y_measured)        # e_k = zhat_1 - y: one subtraction of the two
    zhat, w = np.abs(estimates[:, :r_deg]), np.abs(estimates[:, r_deg])
    u, r, u0 = np.abs(result.u), np.abs(result.r), abs(result.start_input)
    ts, b_hat, alpha, k = design.sample_time, abs(design.b_hat), abs(design.alpha), np.abs(design.tdo_gains)
    m_u = float(np.max(delayed(u, d, u0) + (delayed(w, d, 0.0) + zhat @ np.abs(design.reference_coefficients)
                                            + abs(design.reference_gain) * r) / b_hat))
    m_w = (float(np.max(alpha * (delayed(w, ds, 0.0) + b_hat * (u + delayed(u, ds, u0))) + k[-1] * e))
           + alpha * b_hat * m_u)
    m_zhat = [float(np.max(zhat[:, i] + ts * (zhat[:, i + 1] + k[i] * e))) for i in range(r_deg - 1)]
    m_zhat.append(float(np.max(zhat[:, -1])) + ts * m_w)

    a, b, c, d_matrix = law_linearization(design)
    layout = law_state_layout(design)
    computed = np.zeros((layout.size, 2 + r_deg))       # where each computed value enters the state
    computed[layout.u_history.start, 0] = computed[layout.last_input, 0] = 1.0
    computed[layout.w_history.start, 1] = 1.0
    for i in range(r_deg):
        computed[layout.zhat.start + i, 2 + i] = 1.0
    direct = np.concatenate(([1.0], np.zeros(1 + r_deg), d_matrix.ravel()))   # u_k's own rounding is in u_k
    to_u = noise_gains(a, np.hstack((computed, b)), c, direct, result.samples)

    roundings = r_deg + 7
    names = ["u", "w", *(f"zhat_{i + 1}" for i in range(r_deg)), "y", "r"]
    magnitudes = np.array([m_u, m_w, *m_zhat, float(np.max(np.abs(result.y_measured))), float(np.max(r))])
    weights = np.concatenate((np.full(2 + r_deg, float(roundings)), [1.0, 1.0]))
    sigma = FLOAT_UNIT_ROUNDOFF / math.sqrt(3.0) * math.sqrt(float(np.sum(weights * (to_u * magnitudes) ** 2)))
    return FloatBound(tolerance=CONFIDENCE * sigma, sigma=sigma, roundings=roundings,
                      magnitudes=dict(zip(names, map(float, magnitudes))),
                      noise_gains=dict(zip(names, map(float, to_u))))


# ---------------------------------------------------------------- verification

@dataclass(frozen=True)
class Verification:
    """The generated C and Python against the reference law over one closed-loop run."""
    name: str
    plant_file: str
    generated: str                  # "fresh" or the folder that was verified
    precision: str
    samples: int
    diverged: bool                  # the reference loop itself blew up (compared up to there)
    max_abs_u: float                # largest |u_ref|
    max_abs_u_error_c: float        # inf where the C could not be run
    max_abs_u_error_python: float
    tolerance_c: float
    tolerance_python: float
    float_bound: FloatBound | None  # the model behind tolerance_c for a float design
    float_noise_share: float | None # float: tolerance_c over the input range (float_noise_share)
    start_output: float             # every implementation started at rest at y0 ...
    start_input: float              # ... with u0 held (NAME_init_at, reset)
    start_note: str                 # why u0 is 0, or ""
    warnings: tuple[str, ...]
    checks_passed: bool
    check_failures: tuple[str, ...]
    errors: tuple[str, ...]         # what could not be compiled, loaded or run

    @property
    def passed(self) -> bool:
        return (not self.errors and self.max_abs_u_error_c <= self.tolerance_c
                and self.max_abs_u_error_python <= self.tolerance_python)

    def to_json(self) -> dict:
        """What `iol-gen verify --json` prints (verification_json)."""
        return verification_json(self)


def _max_error(u: np.ndarray | None, reference: np.ndarray) -> float:
    if u is None:
        return math.inf
    error = np.abs(u - reference)
    return float(np.max(error)) if np.all(np.isfinite(error)) else math.inf


def verify(plant: PlantSpec, analysis: Analysis, generated: Path | None = None,
           compiler: str | Sequence[str] | None = None, max_steps: int = MAX_STEPS) -> Verification:
    """Run the generated code of `plant` (fresh, or the files in `generated`) against the reference.

    The design comes from the plant file, also when its checks fail (they are reported). Raises
    PlantError for what the user must fix (no simulation block, a missing file) and CompilerError
    when the C compiler ($CC, or `compiler`) fails the probe (check_compiler); code that does not
    compile, load or run is a failed verification, not an exception. `max_steps` bounds the closed-loop
    run as in `simulate` (checked before anything is compiled). A MIMO plant: toolchain.mimo.verification
    (every input compared; a MimoVerification).
    """
    if plant.is_mimo:
        return verify_mimo(plant, analysis, generated, compiler, max_steps)
    design = design_for(plant, analysis, force=True)
    check_verifiable(plant, design.sample_time, generated, max_steps)
    name = plant.name
    errors: list[str] = []
    u_c = u_python = None
    with tempfile.TemporaryDirectory(prefix="iol-gen-verify-") as scratch:
        compiler = probed_compiler(plant, compiler, Path(scratch) / "build")
        result = simulate(plant, design, "tdo", max_steps=max_steps)
        reference = result.u
        bound = float_tolerance(design, result) if design.precision == "float" else None
        share, warnings = _float_noise(plant, design, result, bound)      # refused here, before compiling
        start = (result.start_output, result.start_input)
        source_dir = Path(generated) if generated is not None else Path(scratch) / "generated"
        if generated is None:
            write_fresh(plant, analysis, source_dir)
        try:
            c_controller = compile_controller(source_dir, name, design.precision, Path(scratch) / "build", compiler)
            u_c = run_controller(c_controller, result.y_measured, result.r, start)
        except GeneratedCodeError as exc:
            errors.append(f"C: {exc}")
        try:
            python_controller = load_python_controller(source_dir / f"{name}.py")
            u_python = run_controller(python_controller, result.y_measured, result.r, start)
        except GeneratedCodeError as exc:
            errors.append(f"Python: {exc}")

    scale = float(np.max(np.abs(reference)))
    tolerance_double = DOUBLE_RELATIVE_TOLERANCE * scale
    return Verification(
        name=name, plant_file=plant.file, generated="fresh" if generated is None else Path(generated).as_posix(),
        precision=design.precision, samples=result.samples, diverged=result.diverged, max_abs_u=scale,
        max_abs_u_error_c=_max_error(u_c, reference), max_abs_u_error_python=_max_error(u_python, reference),
        tolerance_c=bound.tolerance if bound else tolerance_double, tolerance_python=tolerance_double,
        float_bound=bound, float_noise_share=share, start_output=result.start_output,
        start_input=result.start_input, start_note=result.start_note, warnings=warnings,
        checks_passed=design.checks.passed, check_failures=design.checks.failures, errors=tuple(errors))






def input_range(design: Design, result: SimulationResult) -> float:
    """The span of the input: design.input_limits, or without them the span of u over the run."""
    if design.input_limits is not None:
        return design.input_limits[1] - design.input_limits[0]
    return float(np.ptp(result.u)) if len(result.u) else 0.0


def float_noise_share(design: Design, result: SimulationResult, bound: FloatBound) -> float | None:
    """The float rounding noise predicted at u (bound.tolerance, CONFIDENCE sigma of float_tolerance's
    model) as a share of the input range; None where the input has no range (a run with u constant)."""
    span = input_range(design, result)
    return bound.tolerance / span if span > 0 else None


def _float_noise(plant: PlantSpec, design: Design, result: SimulationResult,
                 bound: FloatBound | None) -> tuple[float | None, tuple[str, ...]]:
    """(float_noise_share, warnings); a PlantError at design.precision above FLOAT_NOISE_REFUSED."""
    share = None if bound is None else float_noise_share(design, result, bound)
    if share is None or share <= FLOAT_NOISE_WARNING:
        return share, ()
    said = (f"in float the rounding noise at u is predicted at up to {bound.tolerance:.3g} ({CONFIDENCE:g} sigma of "
            f"the float rounding model over this run), {share:.0%} of the input range {input_range(design, result):.4g}")
    if share > FLOAT_NOISE_REFUSED:
        raise plant.error("design.precision", f"{said}: a float build would not carry out this design (refused above "
                                              f"{FLOAT_NOISE_REFUSED:.0%}); use precision: double")
    return share, (f"{said} (warned above {FLOAT_NOISE_WARNING:.0%}, refused above {FLOAT_NOISE_REFUSED:.0%}): "
                   f"consider precision: double",)


def verification_json(verification: Verification) -> dict:
    """The contract's keys (passed, max_abs_u_error_c, max_abs_u_error_python, samples) and more;
    non-finite numbers (code that could not run) as null."""
    v = verification
    out = {
        **head_json(v),
        "tolerance_c": json_number(v.tolerance_c),
        "tolerance_python": json_number(v.tolerance_python),
        "diverged": v.diverged,
        "checks_passed": v.checks_passed,
        "errors": list(v.errors),
        "start_output": json_number(v.start_output),
        "start_input": json_number(v.start_input),
        "warnings": list(v.warnings),
    }
    if v.float_bound is not None:
        out["float_model"] = float_model_json(v.float_bound, v.float_noise_share)
    return out






def verification_text(verification: Verification) -> str:
    """A few lines for people (a MIMO plant's: toolchain.mimo.verification.mimo_verification_text)."""
    if isinstance(verification, MimoVerification):
        return mimo_verification_text(verification)
    v = verification
    source = "freshly generated code" if v.generated == "fresh" else f"the code in {v.generated}/"
    c_rule = (f"float rounding model, {CONFIDENCE:g} sigma" if v.float_bound is not None
              else f"{DOUBLE_RELATIVE_TOLERANCE:g} max|u|")
    line = comparison_line
    lines = [f"verify {v.name} ({v.plant_file}): {source}, C in {v.precision}, against the CasADi reference law",
             f"  closed loop through the reference law: {v.samples} samples"
             + (" (the loop diverged; compared up to there)" if v.diverged else "")
             + f", largest |u_ref| = {v.max_abs_u:.4g}",
             line("C:", v.max_abs_u_error_c, v.tolerance_c, c_rule),
             line("Python:", v.max_abs_u_error_python, v.tolerance_python, f"{DOUBLE_RELATIVE_TOLERANCE:g} max|u|")]
    lines.insert(2, f"  every implementation started at rest at y0 = {v.start_output:.6g} with u0 = {v.start_input:.6g}"
                    + (f" ({v.start_note})" if v.start_note else ""))
    return "\n".join(lines + closing_lines(v)) + "\n"




