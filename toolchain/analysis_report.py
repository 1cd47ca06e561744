"""The analysis as people read it: whiteboard equations (the contract's JSON is toolchain.analysis's
analysis_json)."""
from __future__ import annotations

import textwrap
from typing import Sequence

import sympy as sp

from .analysis import Analysis, print_expressions
from .normal_form import ZeroDynamics


PRINTED_VALUE_CHARS = 60       # a longer exact y(x0) (0.5**4096 has 1234 digits) is printed rounded


def analysis_text(analysis: Analysis) -> str:
    """The normal form as a control engineer writes it on a whiteboard."""
    plant = analysis.plant
    printed = print_expressions(analysis)
    n = len(plant.states)
    r = analysis.relative_degree
    u = plant.inputs[0]
    lines = [f"{plant.name}  ({plant.file})",
             f"  x = ({', '.join(map(str, plant.states))}),  input {u},  output {plant.outputs[0]} = {plant.h[0]}"]
    if plant.description:
        lines += textwrap.wrap(plant.description, 96, initial_indent="  ", subsequent_indent="  ")[:4]
    lines.append("")
    if r is None:
        lines.append(f"Relative degree: none. L_g L_f^k h = 0 for k = 0 ... {n - 1}: the input never reaches the output.")
        return "\n".join(lines + warning_lines(analysis.warnings)) + "\n"
    state = (f"well defined at the operating point, b(x0) = {analysis.b_at_operating_point:.6g}"
             if analysis.well_defined else "NOT well defined at the operating point: b(x0) = 0")
    lines += [f"Relative degree r = {r}  ({state})", ""]
    if printed.subexpressions:
        lines.append(f"Shared subexpressions ({len(printed.subexpressions)}; the expressions are too large to spell out):")
        lines += [f"  {name} = {text}" for name, text in printed.subexpressions]
        lines.append("")
    lines.append("Normal form (z = y, y', ..., y^(r-1)):")
    lines += [f"  z{k + 1} = {text}" for k, text in enumerate(printed.output_derivatives)]
    lines += [f"  z{k + 1}' = z{k + 2}" for k in range(r - 1)]
    lines += [f"  z{r}' = a(x) + b(x) {u}", f"    a(x) = {printed.a}", f"    b(x) = {printed.b}"]
    if analysis.internal_coordinates is not None:
        source = {"given": "given; checked", "found": "found"}[analysis.internal_coordinates_source]
        lines += [f"  eta{j + 1} = {e}" for j, e in enumerate(analysis.internal_coordinates)]
        lines.append(f"    ({source}: L_g eta = 0, {jacobian_det_text(analysis)})")
    elif r < n:
        lines.append("  eta: internal coordinates not known (give internal_coordinates to have them checked)")
    zd = analysis.zero_dynamics
    lines.append("")
    if r == n:
        lines.append("Zero dynamics: none (r = n, the system is fully linearizable).")
    else:
        lines.append(f"Zero dynamics ({_held_output(zd, r)}):")
        lines += zero_dynamics_lines(analysis)
    return "\n".join(lines + warning_lines(analysis.warnings)) + "\n"


def zero_dynamics_lines(analysis) -> list[str]:
    """The zero dynamics' equations, eigenvalues and classification as the whiteboard text shows them."""
    zd = analysis.zero_dynamics
    not_found = dict(analysis.not_found_within)
    if zd.equations is not None:
        lines = [f"  eta{j + 1}' = {e}" for j, e in enumerate(zd.equations)]
    elif "zero_dynamics.equations" in not_found:
        lines = [f"  equations not found within {not_found['zero_dynamics.equations']}"]
    else:
        lines = ["  equations not found in closed form"]
    if analysis.well_defined:
        values = ", ".join(complex_text(v) for v in zd.eigenvalues)
        lines.append(f"  linearized at the operating point: eigenvalues {values}")
    return [*lines, f"  => {zd.classification.replace('_', ' ')}"]


def jacobian_det_text(analysis: Analysis) -> str:
    if analysis.jacobian_det is not None:
        return f"det d(z, eta)/dx = {analysis.jacobian_det}"
    not_found = dict(analysis.not_found_within)
    if "jacobian_det" in not_found:
        return f"det d(z, eta)/dx not found within {not_found['jacobian_det']}"
    return "det d(z, eta)/dx not written out: z is too large to read"


def _held_output(zero_dynamics: ZeroDynamics, r: int) -> str:
    """Where the zero dynamics are taken: z = 0, or y held at y(x0) with its derivatives 0."""
    y0 = zero_dynamics.output_value
    if y0 == 0:
        return "z = 0"
    exact, value = held_value_texts(y0, zero_dynamics.output_value_nominal)
    z = exact if r == 1 else f"({', '.join([exact] + ['0'] * (r - 1))})"
    return f"z = {z}: y held at its operating-point value y(x0) = {value}"


def held_value_texts(y0: sp.Expr, nominal: float) -> tuple[str, str]:
    """(y0 as printed in z, y0 with its nominal value where it is not a rational number)."""
    exact = str(y0) if len(str(y0)) <= PRINTED_VALUE_CHARS else f"{nominal:.6g} (rounded)"
    value = exact
    if not y0.is_Rational:
        value += f" = {nominal:.6g}" + ("" if y0.is_number else " at the nominal parameters")
    return exact, value


def complex_text(v: complex) -> str:
    if abs(v.imag) <= 1e-12 * max(1.0, abs(v)):
        return f"{v.real:.6g}"
    return f"{v.real:.6g}{v.imag:+.6g}j"


def warning_lines(warnings: Sequence[str]) -> list[str]:
    return ["", *[f"warning: {w}" for w in warnings]] if warnings else []
