"""How `verify` compares the generated code with the reference law: the tolerances, the float rounding-noise model's
parts, and the lines and JSON a verification is reported in (one input and MIMO alike)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .design import json_number

DOUBLE_RELATIVE_TOLERANCE = 1e-9        # of the largest |u_ref|: double arithmetic
FLOAT_NOISE_WARNING = 0.10              # float rounding noise at u (the tolerance) over this share of the
FLOAT_NOISE_REFUSED = 0.50              # input range: a warning; over this, float is refused
FLOAT_UNIT_ROUNDOFF = 2.0 ** -24        # IEEE single, round to nearest
CONFIDENCE = 6.0                        # standard deviations of the rounding-noise model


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


def head_json(v) -> dict:
    """The keys a verification's JSON (one input or MIMO: the largest over the inputs) opens with."""
    return {"passed": v.passed, "max_abs_u_error_c": json_number(v.max_abs_u_error_c),
            "max_abs_u_error_python": json_number(v.max_abs_u_error_python), "samples": v.samples, "name": v.name,
            "generated": v.generated, "precision": v.precision, "max_abs_u": json_number(v.max_abs_u)}


def float_model_json(bound: FloatBound, share: float | None) -> dict:
    """The float rounding model behind a float C's tolerance."""
    return {"sigma": bound.sigma, "confidence": CONFIDENCE, "share_of_input_range": share,
            "roundings_per_value": bound.roundings, "magnitudes": bound.magnitudes, "noise_gains": bound.noise_gains}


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
