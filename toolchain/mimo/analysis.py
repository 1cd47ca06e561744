"""MIMO analysis: vector relative degree (r_1 ... r_m), decoupling matrix b(x), normal form, zero dynamics.

The single-input analysis (toolchain.analysis) row by row, with the same steps (toolchain.normal_form):
output i's Lie derivatives L_f^k h_i until some L_gj L_f^k h_i is not identically zero (the same exact zero
test), then b_ij = L_gj L_f^(r_i-1) h_i and a_i = L_f^(r_i) h_i. det b is a node of the same DAG, so det b(x0)
is decided like SISO's b(x0): in double where rounding cannot hide it, else in 60 digits.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import sympy as sp

from ..dag import Graph
from ..normal_form import (NOT_AN_EQUILIBRIUM, AnalysisLimits, Deadline, ZeroDynamics, at_operating_point, classify,
                           exact_output_value, expression_texts, identically_zero, input_row, internal_coordinates,
                           is_equilibrium, kink_warning, normal_form_json, not_found_warning, sample_points,
                           symbolic_normal_form, value_at_operating_point, within_limits, zero_dynamics_eigenvalues)
from ..spec import PlantSpec


@dataclass(frozen=True)
class MimoAnalysis:
    """Everything `iol-gen analyze` reports for a square MIMO plant. Expression fields are DAG nodes of `graph`."""
    plant: PlantSpec
    graph: Graph
    relative_degree: tuple[int, ...] | None                 # (r_1 ... r_m); None if some output never sees an input
    well_defined: bool                                      # det b(x0) != 0
    output_derivatives: tuple[tuple[int, ...], ...]         # per output i: L_f^k h_i, k = 0 ... r_i - 1
    a: tuple[int, ...] | None                               # L_f^(r_i) h_i
    b: tuple[tuple[int, ...], ...] | None                   # b_ij = L_gj L_f^(r_i - 1) h_i (rows: outputs)
    b_at_operating_point: tuple[tuple[float, ...], ...] | None
    det_b_at_operating_point: float | None
    internal_coordinates: tuple[sp.Expr, ...] | None        # n - sum r_i of them
    internal_coordinates_source: str                        # given | found | unknown | none
    jacobian_det: sp.Expr | None
    zero_dynamics: ZeroDynamics | None
    warnings: tuple[str, ...]
    not_found_within: tuple[tuple[str, str], ...] = ()
    det_b: int | None = None                                # det b(x), a DAG node
    output_relative_degrees: tuple[int | None, ...] = ()    # r_i per output, None for one that sees no input
    reason: str = ""                                        # why it is not well defined ("" when it is)

    def b_function(self) -> Callable[[np.ndarray], np.ndarray]:
        """b(x) at states (k, n) -> (k, m, m), parameters at nominal values."""
        if self.b is None:
            raise ValueError(f"{self.plant.name} has no decoupling matrix: {self.reason}")
        m = len(self.b)
        evaluate = self.graph.numeric_function([e for row in self.b for e in row], self.plant.states,
                                               self.plant.parameters)
        return lambda points: evaluate(points).reshape(-1, m, m)

    def to_json(self) -> dict:
        """The `iol-gen analyze --json` object (mimo_analysis_json)."""
        return mimo_analysis_json(self)


def analyze_mimo(plant: PlantSpec, limits: AnalysisLimits = AnalysisLimits()) -> MimoAnalysis:
    """Analyse a validated square MIMO plant within `limits` (the errors of toolchain.analysis.analyze)."""
    return within_limits(plant, limits, _analyze_mimo)


def _analyze_mimo(plant: PlantSpec, graph: Graph, limits: AnalysisLimits, deadline: Deadline) -> MimoAnalysis:
    cache: dict = {}
    states, inputs = plant.states, plant.inputs
    n = len(states)
    f_nodes = [graph.from_sympy(e, cache) for e in plant.f]
    g_columns = [[graph.from_sympy(e, cache) for e in column] for column in plant.g_columns]
    h_nodes = [graph.from_sympy(e, cache) for e in plant.h]
    f_field = graph.field(states, f_nodes)
    g_fields = [graph.field(states, column) for column in g_columns]
    samples = sample_points(plant, np.random.default_rng(20261212))
    g_keys = [f"g.{u}" for u in inputs]
    at_x0 = at_operating_point(plant, graph, {"f": f_nodes, "h": h_nodes, **dict(zip(g_keys, g_columns))},
                                {"f": plant.f, "h": plant.h, **dict(zip(g_keys, plant.g_columns))})
    warnings: list[str] = []
    rows = []
    for i, h in enumerate(h_nodes):
        derivatives, r, row, unproven = input_row(graph, h, f_field, g_fields, samples, n, deadline)
        warnings += [f"L_g({inputs[j]}) L_f^{k} h{i + 1} looks zero at every sample point but could not be "
                     f"proven zero; it is treated as nonzero" for k, j in unproven]
        rows.append((tuple(derivatives), r, row))
    output_derivatives = tuple(d for d, _, _ in rows)
    degrees = tuple(r for _, r, _ in rows)

    if None in degrees:
        blind = [f"{plant.outputs[i]} = {plant.h[i]}" for i, r in enumerate(degrees) if r is None]
        reason = (f"no vector relative degree: {', '.join(blind)} never {'sees' if len(blind) == 1 else 'see'} "
                  f"an input (L_gj L_f^k h = 0 for every input j and k = 0 ... {n - 1})")
        return MimoAnalysis(plant, graph, None, False, output_derivatives, None, None, None, None, None, "none",
                            None, None, (*warnings, reason), output_relative_degrees=degrees, reason=reason)

    b = tuple(tuple(row) for _, _, row in rows)
    a = tuple(graph.lie(d[-1], f_field) for d in output_derivatives)
    det_b = determinant_node(graph, b)
    b0 = tuple(tuple(value_at_operating_point(graph, e, plant) for e in row) for row in b)
    det0 = value_at_operating_point(graph, det_b, plant)
    total = sum(degrees)
    reason = _singularity(graph, det_b, det0, samples, total, n)
    well_defined = not reason
    if reason:
        warnings.append(reason)
    if not is_equilibrium(at_x0["f"], np.column_stack([at_x0[key] for key in g_keys])):
        warnings.append(NOT_AN_EQUILIBRIUM)

    internal, source, jacobian_det, equations = None, "none", None, None
    eigenvalues: tuple[complex, ...] = ()
    classification = "none" if total == n else "inconclusive"
    not_found: tuple[tuple[str, str], ...] = ()
    output_values = tuple(exact_output_value(plant, h) for h in plant.h)
    if total < n:
        z = [d for derivatives in output_derivatives for d in derivatives]
        deadline.check()
        found = None
        if well_defined:
            found, kinks = zero_dynamics_eigenvalues(plant, graph, z, f_nodes, g_columns,
                                                      decoupling_input(graph, b, a, det_b))
            if kinks:
                warnings.append(kink_warning(graph, kinks))
            if found is None:
                warnings.append("the linearization at the operating point is not finite in double precision "
                                "(det b(x0) is tiny or a derivative is undefined there): the zero dynamics "
                                "are not classified")
        if found is not None:
            eigenvalues, classification = found, classify(found)
        internal, source = internal_coordinates(plant, graph, z, g_fields, samples)
        if internal is not None:
            held = [v for y0, r in zip(output_values, degrees) for v in (y0, *[sp.Integer(0)] * (r - 1))]
            jacobian_det, equations, not_found = symbolic_normal_form(plant, graph, z, internal, f_field, held,
                                                                       limits, deadline)
            if not_found:
                warnings.append(not_found_warning(not_found))
    zero_dynamics = ZeroDynamics(equations, eigenvalues, classification, output_values,
                                 tuple(float(v) for v in at_x0["h"]))
    return MimoAnalysis(plant, graph, degrees, well_defined, output_derivatives, a, b, b0, det0, internal, source,
                        jacobian_det, zero_dynamics, tuple(warnings), not_found, det_b=det_b,
                        output_relative_degrees=degrees, reason=reason)


def _singularity(graph: Graph, det_b: int, det0: float | None, samples: Sequence[dict], total: int, n: int) -> str:
    """Why the vector relative degree is not well defined at the operating point ("" when it is)."""
    if total > n:
        return (f"sum r_i = {total} > n = {n}: the decoupling matrix b(x) cannot be nonsingular, the vector "
                f"relative degree is not well defined")
    if det0 is None:
        return ("det b(x0) is undefined, not resolved in 60 digits, or outside the double range: the vector "
                "relative degree is not well defined at the operating point")
    if det0 != 0.0:
        return ""
    if identically_zero(graph, det_b, samples) == "zero":
        return ("the decoupling matrix b(x) is singular at the operating point and at every other x (det b = 0 "
                "identically): no static feedback moves the outputs independently; the vector relative degree is "
                "not well defined")
    return ("det b(x0) = 0: the decoupling matrix is singular at the operating point, the vector relative degree "
            "is the generic one, not well defined there")


def determinant_node(graph: Graph, rows: Sequence[Sequence[int]]) -> int:
    """det of a square matrix of nodes by Laplace expansion along the rows, each minor built once (2^m minors)."""
    m = len(rows)

    @functools.cache
    def minor(columns: tuple[int, ...]) -> int:
        """det of the last len(columns) rows restricted to `columns`."""
        if not columns:
            return graph.one
        row = rows[m - len(columns)]
        total = graph.zero
        for position, j in enumerate(columns):
            term = graph.mul(row[j], minor(columns[:position] + columns[position + 1:]))
            total = graph.add(total, graph.neg(term) if position % 2 else term)
        return total

    return minor(tuple(range(m)))


def decoupling_input(graph: Graph, b: Sequence[Sequence[int]], a: Sequence[int], det_b: int) -> list[int]:
    """u* = -b^-1 a, the input that holds every y_i^(r_i) at zero, by Cramer's rule (nodes)."""
    m = len(b)
    u_star = []
    for j in range(m):
        replaced = [[a[i] if k == j else b[i][k] for k in range(m)] for i in range(m)]
        u_star.append(graph.neg(graph.div(determinant_node(graph, replaced), det_b)))
    return u_star


# ------------------------------------------------------------------ as programs read it

def printed_expressions(analysis: MimoAnalysis) -> tuple[list[tuple[str, str]], list[list[str]], list[str],
                                                          list[list[str]]]:
    """(shared subexpressions, output derivatives per output, a, b rows) as texts; a and b empty without a
    relative degree."""
    m = len(analysis.plant.outputs)
    lengths = [len(d) for d in analysis.output_derivatives]
    roots = [node for d in analysis.output_derivatives for node in d]
    if analysis.a is not None:
        roots += [*analysis.a, *(e for row in analysis.b for e in row)]
    temporaries, texts = expression_texts(analysis.graph, roots)
    derivatives, start = [], 0
    for length in lengths:
        derivatives.append(texts[start:start + length])
        start += length
    a, flat_b = texts[start:start + m], texts[start + m:]
    return temporaries, derivatives, a, [flat_b[i * m:(i + 1) * m] for i in range(m)] if flat_b else []


def mimo_analysis_json(analysis: MimoAnalysis) -> dict:
    """The `analyze --json` object of a MIMO plant: the contract's keys, and SISO's other keys in list form."""
    temporaries, derivatives, a, b = printed_expressions(analysis)
    plant = analysis.plant
    degree = analysis.relative_degree
    out: dict = {
        "name": plant.name,
        "relative_degree": list(degree) if degree else None,
        "well_defined": analysis.well_defined,
        "output_derivatives": derivatives if degree else [],
        "a": a or None,
        "b": b or None,
    }
    if temporaries:
        out["subexpressions"] = [list(pair) for pair in temporaries]
    zd = analysis.zero_dynamics
    held = zd is not None and sum(degree) < len(plant.states) and any(v != 0 for v in zd.output_value)
    out.update(normal_form_json(analysis, analysis.well_defined, list(zd.output_value_nominal) if held else None))
    out["b_at_operating_point"] = [list(row) for row in analysis.b_at_operating_point] \
        if analysis.b_at_operating_point is not None else None
    out["det_b_at_operating_point"] = analysis.det_b_at_operating_point
    out["warnings"] = list(analysis.warnings)
    if analysis.not_found_within:
        out["not_found_within"] = dict(analysis.not_found_within)
    return out
