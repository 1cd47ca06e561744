"""The analysis as people read it (whiteboard equations) and as programs read it (the contract's JSON)."""
from __future__ import annotations

import textwrap
from dataclasses import dataclass
from typing import Sequence

import sympy as sp

from .analysis import READABLE_TREE_SIZE, Analysis, ZeroDynamics, expand_if_cheap
from .dag import Graph, shared_form


PRINTED_VALUE_CHARS = 60       # a longer exact y(x0) (0.5**4096 has 1234 digits) is printed rounded


@dataclass(frozen=True)
class PrintedExpressions:
    """Expression texts in SymPy syntax; `subexpressions` is non-empty when they were too large to spell out."""
    output_derivatives: tuple[str, ...]
    a: str | None
    b: str | None
    subexpressions: tuple[tuple[str, str], ...]


def readable(expr: sp.Expr) -> sp.Expr:
    """The expanded form when it is no longer than the given one (and cheap to find)."""
    expanded = expand_if_cheap(expr)
    return expanded if sp.count_ops(expanded) <= sp.count_ops(expr) else expr


def expression_texts(graph: Graph, roots: list[int]) -> tuple[list[tuple[str, str]], list[str]]:
    """(shared subexpressions, texts) of `roots`: each spelled out where all are small enough to read, else
    with the subexpressions used more than once named (dag.shared_form)."""
    if all(graph.tree_size(node) <= READABLE_TREE_SIZE for node in roots):
        return [], [str(readable(graph.to_sympy(node))) for node in roots]
    return shared_form(graph, roots)


def print_expressions(analysis: Analysis) -> PrintedExpressions:
    roots = list(analysis.output_derivatives)
    if analysis.a is not None:
        roots += [analysis.a, analysis.b]
    temporaries, texts = expression_texts(analysis.graph, roots)
    r = len(analysis.output_derivatives)
    has_ab = analysis.a is not None
    return PrintedExpressions(tuple(texts[:r]), texts[r] if has_ab else None, texts[r + 1] if has_ab else None,
                              tuple(temporaries))


def eigenvalue_pair(v: complex) -> list[float]:
    return [float(v.real), float(v.imag)]


def analysis_json(analysis: Analysis) -> dict:
    """The `analyze --json` object of plant-format.md (plus documented extra keys)."""
    printed = print_expressions(analysis)
    plant = analysis.plant
    out: dict = {
        "name": plant.name,
        "relative_degree": analysis.relative_degree,
        "well_defined": analysis.well_defined,
        "output_derivatives": list(printed.output_derivatives) if analysis.relative_degree else [],
        "a": printed.a,
        "b": printed.b,
    }
    if printed.subexpressions:
        out["subexpressions"] = [list(pair) for pair in printed.subexpressions]
    internal = analysis.relative_degree is not None and analysis.relative_degree < len(plant.states)
    zd = analysis.zero_dynamics
    out.update(normal_form_json(analysis, analysis.well_defined and internal,   # output_value absent: y held at 0
                                zd.output_value_nominal if internal and zd.output_value != 0 else None))
    out["b_at_operating_point"] = analysis.b_at_operating_point
    out["warnings"] = list(analysis.warnings)
    if analysis.not_found_within:                  # fields left out because a budget ran out
        out["not_found_within"] = dict(analysis.not_found_within)
    return out


def normal_form_json(analysis, eigenvalues: bool, output_value) -> dict:
    """The keys internal_coordinates, jacobian_det, zero_dynamics and internal_coordinates_source of the
    `analyze --json` object (SISO and MIMO); zero_dynamics has eigenvalues where `eigenvalues`, output_value
    where it is not None."""
    out: dict = {}
    if analysis.internal_coordinates is not None:
        out["internal_coordinates"] = [str(e) for e in analysis.internal_coordinates]
        if analysis.jacobian_det is not None:
            out["jacobian_det"] = str(analysis.jacobian_det)
    zd = analysis.zero_dynamics
    if zd is not None:
        block: dict = {}
        if zd.equations is not None:
            block["equations"] = [str(e) for e in zd.equations]
        if eigenvalues:
            block["eigenvalues"] = [eigenvalue_pair(v) for v in zd.eigenvalues]
        block["classification"] = zd.classification
        if output_value is not None:
            block["output_value"] = output_value
        out["zero_dynamics"] = block
    out["internal_coordinates_source"] = analysis.internal_coordinates_source
    return out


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
