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

import ctypes
import importlib.util
import math
import shlex
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .analysis import Analysis
from .closed_loop import MAX_STEPS, sample_count
from .compiler import C_FLAGS, check_compiler, compile_library, compiler_words, numbered
from .design import Design, json_number
from .errors import CompilerError, PlantError
from .pipeline import design_for, generate
from .reference import law_linearization, law_state_layout
from .simulation import SimulationResult, simulate
from .spec import PlantSpec

DOUBLE_RELATIVE_TOLERANCE = 1e-9        # of the largest |u_ref|: double arithmetic
FLOAT_NOISE_WARNING = 0.10              # float rounding noise at u (the tolerance) over this share of the
FLOAT_NOISE_REFUSED = 0.50              # input range: a warning; over this, float is refused
FLOAT_UNIT_ROUNDOFF = 2.0 ** -24        # IEEE single, round to nearest
CONFIDENCE = 6.0                        # standard deviations of the rounding-noise model
REAL_BYTES = {"double": 8, "float": 4}


class GeneratedCodeError(Exception):
    """The generated code could not be compiled, loaded or run (a failed verification, exit 1)."""


# ---------------------------------------------------------------- loading the generated code

class CompiledController:
    """The generated C in a shared library, loaded with ctypes: `step(y, r) -> u`, and `reset(y0, u0)`
    (NAME_init_at); it starts as NAME_init leaves it.

    The state is a byte buffer of sizeof(NAME_state_t), which a two-line helper compiled beside the
    generated file reports (the generated files are not touched).
    """

    def __init__(self, library: Path, name: str, precision: str):
        try:
            lib = ctypes.CDLL(str(library))
            state_size, real_size = lib.iolgen_verify_state_size, lib.iolgen_verify_real_size
            self._init = getattr(lib, f"{name}_init")
            self._init_at = getattr(lib, f"{name}_init_at")
            self._step = getattr(lib, f"{name}_step")
        except (OSError, AttributeError) as exc:    # the probe's library loaded from here: the code's fault
            raise GeneratedCodeError(f"the compiled C cannot be loaded: {exc}") from None
        real = ctypes.c_double if precision == "double" else ctypes.c_float
        state_size.restype = real_size.restype = ctypes.c_size_t
        real_bytes = real_size()
        if real_bytes != REAL_BYTES[precision]:
            raise GeneratedCodeError(f"{name}_real_t has {real_bytes} bytes, but the design says "
                                     f"precision: {precision} ({REAL_BYTES[precision]} bytes)")
        self._init.argtypes, self._init.restype = [ctypes.c_void_p], None
        self._init_at.argtypes, self._init_at.restype = [ctypes.c_void_p, real, real], None
        self._step.argtypes, self._step.restype = [ctypes.c_void_p, real, real], real
        self._state = ctypes.create_string_buffer(state_size())
        self._init(self._state)

    def reset(self, y0: float = 0.0, u0: float = 0.0) -> None:
        self._init_at(self._state, y0, u0)

    def step(self, y: float, r: float) -> float:
        return float(self._step(self._state, y, r))


def compile_controller(source_dir: Path, name: str, precision: str, build_dir: Path,
                       compiler: str | Sequence[str] | None = None, outputs: int = 1) -> CompiledController:
    """Compile source_dir/NAME.c with `$CC -std=c99 -O2 -ffp-contract=off -fPIC -shared` and load it
    (`outputs` > 1: the MIMO API, toolchain.mimo.verification.CompiledMimoController).

    The compiler is probed first (check_compiler): a broken toolchain is a CompilerError, code that
    does not compile or load a GeneratedCodeError."""
    build_dir = Path(build_dir)
    words = compiler_words(compiler)
    check_compiler(words, build_dir)
    sizes = build_dir / "iolgen_verify_sizes.c"
    sizes.write_text(f'#include <stddef.h>\n#include "{name}.h"\n'
                     "size_t iolgen_verify_state_size(void);\n"
                     "size_t iolgen_verify_real_size(void);\n"
                     f"size_t iolgen_verify_state_size(void) {{ return sizeof({name}_state_t); }}\n"
                     f"size_t iolgen_verify_real_size(void) {{ return sizeof({name}_real_t); }}\n", encoding="utf-8")
    library = build_dir / f"lib{numbered(name)}.so"
    built = compile_library(words, [Path(source_dir) / f"{name}.c", sizes], library, include=Path(source_dir))
    if built.returncode != 0:
        raise GeneratedCodeError(f"the C does not compile ({' '.join([shlex.join(words), *C_FLAGS])}):\n"
                                 + "\n".join(built.stderr.strip().splitlines()[:10]))
    if outputs > 1:
        from .mimo.verification import CompiledMimoController
        return CompiledMimoController(library, name, precision, outputs)
    return CompiledController(library, name, precision)


def load_python_controller(path: Path):
    """A `Controller()` of the generated Python module at `path`."""
    try:
        spec = importlib.util.spec_from_file_location(numbered(f"iolgen_verify_{Path(path).stem}"), path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module.Controller()
    except Exception as exc:        # whatever the file does wrong is a verification failure
        raise GeneratedCodeError(f"the generated Python fails to load: {type(exc).__name__}: {exc}") from None


def write_fresh(plant: PlantSpec, analysis: Analysis, folder: Path) -> Design:
    """Generate the code of `plant` into `folder` (also when the design checks fail); its design."""
    generation = generate(plant, analysis, force=True)
    folder.mkdir(parents=True, exist_ok=True)
    for file_name, text in generation.files.items():
        (folder / file_name).write_text(text, encoding="utf-8")
    return generation.design


def generated_controller(plant: PlantSpec, analysis: Analysis, language: str, build_dir: Path,
                         compiler: str | Sequence[str] | None = None):
    """Freshly generated code as a controller with `step(y, r) -> u` and `reset(y0, u0)` (MIMO: lists of m):
    'c' (compiled, loaded with ctypes) or 'python'."""
    source_dir = Path(build_dir) / "generated"
    design = write_fresh(plant, analysis, source_dir)
    if language == "c":
        try:
            return compile_controller(source_dir, plant.name, design.precision, Path(build_dir) / "build", compiler,
                                      outputs=len(plant.outputs))
        except CompilerError as exc:
            raise exc.located(plant.file) from None
    if language == "python":
        return load_python_controller(source_dir / f"{plant.name}.py")
    raise ValueError(f"language must be 'c' or 'python', got {language!r}")


def run_controller(controller, ys: Sequence[float], rs: Sequence[float],
                   start: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """`controller.reset(*start)`, then u_k = controller.step(y_k, r_k) for the whole sequence."""
    try:
        controller.reset(*start)
        return np.array([controller.step(float(y), float(r)) for y, r in zip(ys, rs)], dtype=float)
    except Exception as exc:
        raise GeneratedCodeError(f"the code fails: {type(exc).__name__}: {exc}") from None


# ---------------------------------------------------------------- the float tolerance

@dataclass(frozen=True)
class FloatBound:
    """The rounding-noise model of a float step (see float_tolerance)."""
    tolerance: float             # CONFIDENCE * sigma
    sigma: float                 # standard deviation of u_C - u_ref at the last sample
    roundings: int               # n: roundings counted per computed value
    magnitudes: dict[str, float] # M of each computed value, and of y and r
    noise_gains: dict[str, float]   # sqrt(sum_m g_m^2) from each source to u


def noise_gains(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray, samples: int) -> np.ndarray:
    """sqrt(d_j^2 + sum_{m=0}^{samples-2} (c A^m b_j)^2) for every column j of b: the l2 norm of the
    response of u to a unit error entering at column j, over `samples` samples."""
    row = np.atleast_2d(c)
    total = np.asarray(d, dtype=float).ravel() ** 2
    for _ in range(samples - 1):
        total = total + (row @ b).ravel() ** 2
        row = row @ a
    return np.sqrt(total)


def delayed(values: np.ndarray, delay: int, before: np.ndarray | float) -> np.ndarray:
    """values[k - delay] (rows), `before` before the start (the delay lines start holding it: u0 for u, 0 for w)."""
    head = np.broadcast_to(before, (min(delay, len(values)),) + values.shape[1:])
    return np.concatenate((head, values[:len(values) - delay])) if delay < len(values) else np.array(head)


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
        from .mimo.verification import verify_mimo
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


def check_verifiable(plant: PlantSpec, sample_time: float, generated: Path | None, max_steps: int) -> None:
    """What verify needs before anything runs: the simulation block, a run within `max_steps`, and in the folder
    `generated` (when given) NAME.h, NAME.c and NAME.py; a PlantError otherwise."""
    if plant.simulation is None:
        raise plant.error("simulation", "verify runs the closed loop of the simulation block; the file has none")
    sample_count(plant, sample_time, max_steps)
    if generated is not None:
        for suffix in (".h", ".c", ".py"):
            if not (Path(generated) / f"{plant.name}{suffix}").is_file():
                raise PlantError(f"{Path(generated) / (plant.name + suffix)} does not exist (the folder should hold "
                                 f"what `iol-gen generate {plant.file} -o DIR` writes)", plant.file, "--generated")


def probed_compiler(plant: PlantSpec, compiler: str | Sequence[str] | None, build_dir: Path) -> list[str]:
    """The compiler's words, probed in `build_dir` (check_compiler): a broken toolchain stops here, before the
    run, as a CompilerError located at the plant file."""
    words = compiler_words(compiler)
    try:
        check_compiler(words, build_dir)
    except CompilerError as exc:
        raise exc.located(plant.file) from None
    return words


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


def head_json(v) -> dict:
    """The keys a verification's JSON (one input or MIMO: the largest over the inputs) opens with."""
    return {"passed": v.passed, "max_abs_u_error_c": json_number(v.max_abs_u_error_c),
            "max_abs_u_error_python": json_number(v.max_abs_u_error_python), "samples": v.samples, "name": v.name,
            "generated": v.generated, "precision": v.precision, "max_abs_u": json_number(v.max_abs_u)}


def float_model_json(bound: FloatBound, share: float | None) -> dict:
    """The float rounding model behind a float C's tolerance."""
    return {"sigma": bound.sigma, "confidence": CONFIDENCE, "share_of_input_range": share,
            "roundings_per_value": bound.roundings, "magnitudes": bound.magnitudes, "noise_gains": bound.noise_gains}


def verification_text(verification: Verification) -> str:
    """A few lines for people (a MIMO plant's: toolchain.mimo.verification.mimo_verification_text)."""
    if not isinstance(verification, Verification):
        from .mimo.verification import mimo_verification_text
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


def comparison_line(label: str, error: float, tolerance: float, rule: str, indent: str = "  ") -> str:
    """One implementation's largest error against its tolerance, and the verdict."""
    verdict = "ok" if error <= tolerance else "FAILED"
    shown = f"{error:.3g}" if math.isfinite(error) else "not run"
    return f"{indent}{label:<7} max |u - u_ref| = {shown:<9}  tolerance {tolerance:.3g} ({rule})  {verdict}"


def closing_lines(v) -> list[str]:
    """The end of a verification's text (one input or MIMO): warnings, errors, failed checks, PASSED or FAILED."""
    lines = [f"  warning: {warning}" for warning in v.warnings]
    lines += [f"  error: {error}" for error in v.errors]
    if not v.checks_passed:
        lines.append("  note: the design fails its checks (verified anyway):")
        lines += [f"    - {failure}" for failure in v.check_failures]
    if not v.passed and v.generated != "fresh":
        lines.append(f"  (if {v.plant_file} changed since {v.generated}/ was generated, regenerate it: "
                     f"iol-gen generate {v.plant_file} -o {v.generated} --force)")
    lines.append("PASSED" if v.passed else "FAILED")
    return lines
