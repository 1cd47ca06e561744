"""The MIMO analysis as people read it: whiteboard equations (the contract's JSON is toolchain.mimo.analysis's
mimo_analysis_json)."""
from __future__ import annotations

import textwrap

from ..analysis_report import held_value_texts, jacobian_det_text, warning_lines, zero_dynamics_lines
from .analysis import MimoAnalysis, printed_expressions


def mimo_analysis_text(analysis: MimoAnalysis) -> str:
    """The MIMO normal form as a control engineer writes it on a whiteboard."""
    plant = analysis.plant
    temporaries, derivatives, a, b = printed_expressions(analysis)
    n, m = len(plant.states), len(plant.inputs)
    outputs = ",  ".join(f"{y} = {h}" for y, h in zip(plant.outputs, plant.h))
    lines = [f"{plant.name}  ({plant.file})",
             f"  x = ({', '.join(map(str, plant.states))}),  inputs ({', '.join(map(str, plant.inputs))}),  "
             f"outputs {outputs}"]
    if plant.description:
        lines += textwrap.wrap(plant.description, 96, initial_indent="  ", subsequent_indent="  ")[:4]
    lines.append("")
    degree = analysis.relative_degree
    if degree is None:
        found = ", ".join(f"r{i + 1} = {r if r is not None else 'none'}"
                          for i, r in enumerate(analysis.output_relative_degrees))
        lines += [f"Vector relative degree: none ({found})", f"  ({analysis.reason})"]
        return "\n".join(lines + _other_warnings(analysis)) + "\n"
    det0 = analysis.det_b_at_operating_point
    state = (f"well defined at the operating point, det b(x0) = {det0:.6g}" if analysis.well_defined
             else f"NOT well defined: {analysis.reason}")
    names = ", ".join(f"r{i + 1}" for i in range(m))
    lines += [f"Vector relative degree ({names}) = ({', '.join(map(str, degree))}), sum {sum(degree)} of n = {n}",
              f"  ({state})", ""]
    if temporaries:
        lines.append(f"Shared subexpressions ({len(temporaries)}; the expressions are too large to spell out):")
        lines += [f"  {name} = {text}" for name, text in temporaries]
        lines.append("")
    lines.append("Decoupling matrix b_ij(x) = L_gj L_f^(r_i-1) h_i (row i: output, column j: input):")
    lines += [f"  b{i + 1}{j + 1}(x) = {b[i][j]}" for i in range(m) for j in range(m)]
    lines.append("  at the operating point (det b(x0) = "
                 f"{'undefined' if det0 is None else f'{det0:.6g}'}):")
    lines += ["    [" + ", ".join("undefined" if v is None else f"{v:.6g}" for v in row) + "]"
              for row in analysis.b_at_operating_point]
    lines += ["", "Normal form (z_i = y_i, y_i', ..., y_i^(r_i-1)):"]
    for i, (texts, r) in enumerate(zip(derivatives, degree), start=1):
        lines += [f"  z{i}_{k + 1} = {text}" for k, text in enumerate(texts)]
        lines += [f"  z{i}_{k + 1}' = z{i}_{k + 2}" for k in range(r - 1)]
        inputs = " + ".join(f"b{i}{j + 1}(x) {u}" for j, u in enumerate(plant.inputs))
        lines += [f"  z{i}_{r}' = a{i}(x) + {inputs}", f"    a{i}(x) = {a[i - 1]}"]
    if analysis.internal_coordinates is not None:
        source = {"given": "given; checked", "found": "found"}[analysis.internal_coordinates_source]
        lines += [f"  eta{j + 1} = {e}" for j, e in enumerate(analysis.internal_coordinates)]
        lines.append(f"    ({source}: L_gj eta = 0 for every input, {jacobian_det_text(analysis)})")
    elif sum(degree) < n:
        lines.append("  eta: internal coordinates not known (give internal_coordinates to have them checked)")
    lines += [""] + _zero_dynamics_section(analysis)
    return "\n".join(lines + _other_warnings(analysis)) + "\n"


def _zero_dynamics_section(analysis: MimoAnalysis) -> list[str]:
    degree, n = analysis.relative_degree, len(analysis.plant.states)
    if sum(degree) == n:
        return ["Zero dynamics: none (sum r_i = n, the system is fully linearizable)."]
    if sum(degree) > n:
        return ["Zero dynamics: not defined (sum r_i > n)."]
    states = f"{n - sum(degree)} state{'s' if n - sum(degree) > 1 else ''}"
    return [f"Zero dynamics ({states}, {_held_outputs(analysis)}):", *zero_dynamics_lines(analysis)]


def _held_outputs(analysis: MimoAnalysis) -> str:
    """Where the zero dynamics are taken: z = 0, or each y_i held at y_i(x0) with its derivatives 0."""
    zd = analysis.zero_dynamics
    if all(v == 0 for v in zd.output_value):
        return "z = 0"
    held = [f"{name} = {_held_value_text(y0, nominal)}"
            for name, y0, nominal in zip(analysis.plant.outputs, zd.output_value, zd.output_value_nominal)]
    return f"outputs held at their operating-point values {', '.join(held)}, their derivatives 0"


def _held_value_text(y0, nominal: float) -> str:
    """y_i(x0) exact, and rounded where the exact fraction is long (an operating point written as 12.26296...)."""
    text = held_value_texts(y0, nominal)[1]
    return f"{text} = {nominal:.6g}" if y0.is_Rational and not y0.is_Integer and len(text) > 12 else text


def _other_warnings(analysis: MimoAnalysis) -> list[str]:
    """The warnings, less the reason already printed above them."""
    return warning_lines([w for w in analysis.warnings if w != analysis.reason])
