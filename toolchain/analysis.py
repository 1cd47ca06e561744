"""Input/output structure of a plant (stage 2): Lie derivatives, relative degree, normal form, zero dynamics.

The single-input analysis, and `analyze`, which gives a MIMO plant toolchain.mimo.analysis's; the steps both
take are toolchain.normal_form's. Lie derivatives live in a shared DAG (toolchain.dag) with exact constants;
they are turned into SymPy only where a person reads them and they are small enough to read.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import sympy as sp

from .dag import Graph
from .mimo.analysis import MimoAnalysis, analyze_mimo
from .normal_form import (NOT_AN_EQUILIBRIUM, AnalysisLimits, Deadline, ZeroDynamics, at_operating_point, classify,
                          exact_output_value, expression_texts, input_row, internal_coordinates, is_equilibrium,
                          kink_warning, normal_form_json, not_found_warning, sample_points, symbolic_normal_form,
                          value_at_operating_point, within_limits, zero_dynamics_eigenvalues)
from .spec import PlantSpec


@dataclass(frozen=True)
class Analysis:
    """Everything `iol-gen analyze` reports. Expression fields are DAG nodes of `graph`."""
    plant: PlantSpec
    graph: Graph
    relative_degree: int | None
    well_defined: bool
    output_derivatives: tuple[int, ...]            # L_f^k h, k = 0 ... r-1
    a: int | None                                  # L_f^r h
    b: int | None                                  # L_g L_f^(r-1) h
    b_at_operating_point: float | None
    internal_coordinates: tuple[sp.Expr, ...] | None
    internal_coordinates_source: str               # given | found | unknown | none
    jacobian_det: sp.Expr | None
    zero_dynamics: ZeroDynamics | None
    warnings: tuple[str, ...]
    not_found_within: tuple[tuple[str, str], ...] = ()   # (report field, the budget it was not found within)

    def b_function(self) -> Callable[[np.ndarray], np.ndarray]:
        """b(x) at states (m, n) with parameters at nominal values."""
        evaluate = self.graph.numeric_function([self.b], self.plant.states, self.plant.parameters)
        return lambda points: evaluate(points)[:, 0]

    def to_json(self) -> dict:
        """The `iol-gen analyze --json` object (analysis_json)."""
        return analysis_json(self)


def analyze(plant: PlantSpec, limits: AnalysisLimits = AnalysisLimits()) -> Analysis | MimoAnalysis:
    """Analyse a validated plant (in any thread). Raises PlantError for internal coordinates that fail their
    checks, and when the work exceeds `limits` before the relative degree, a, b, well-definedness and the
    zero-dynamics eigenvalues are known; the symbolic zero dynamics come last, and what of them does not
    fit the limits is reported as not found within them (Analysis.not_found_within). A MIMO plant gives
    toolchain.mimo.analysis.analyze_mimo's MimoAnalysis."""
    if plant.is_mimo:
        return analyze_mimo(plant, limits)
    return within_limits(plant, limits, _analyze)


def _analyze(plant: PlantSpec, graph: Graph, limits: AnalysisLimits, deadline: Deadline) -> Analysis:
    cache: dict = {}
    states = plant.states
    n = len(states)
    f_nodes = [graph.from_sympy(e, cache) for e in plant.f]
    g_nodes = [graph.from_sympy(e, cache) for e in plant.g]
    f_field = graph.field(states, f_nodes)
    g_field = graph.field(states, g_nodes)
    rng = np.random.default_rng(20261212)
    samples = sample_points(plant, rng)
    h = graph.from_sympy(plant.h[0], cache)
    at_x0 = at_operating_point(plant, graph, {"f": f_nodes, "g": g_nodes, "h": [h]})
    derivatives, relative_degree, row, unproven = input_row(graph, h, f_field, [g_field], samples, n, deadline)
    warnings = [f"L_g L_f^{k} h looks zero at every sample point but could not be proven zero; "
                f"it is treated as nonzero" for k, _ in unproven]
    if relative_degree is None:
        return Analysis(plant, graph, None, False, tuple(derivatives), None, None, None, None, "none",
                        None, None, tuple(warnings))
    (b,) = row

    a = graph.lie(derivatives[-1], f_field)
    output_derivatives = tuple(derivatives)
    b0 = value_at_operating_point(graph, b, plant)
    well_defined = b0 is not None and b0 != 0.0
    if not well_defined:
        how = "vanishes" if b0 == 0.0 else "is undefined, not resolved in 60 digits, or outside the double range"
        warnings.append(f"b = L_g L_f^{relative_degree - 1} h {how} at the operating point: the relative "
                        f"degree {relative_degree} is the generic one, not well defined there")

    if not is_equilibrium(at_x0["f"], at_x0["g"][:, None]):
        warnings.append(NOT_AN_EQUILIBRIUM)

    internal, source, jacobian_det, equations = None, "none", None, None
    eigenvalues: tuple[complex, ...] = ()
    classification = "none"
    not_found: tuple[tuple[str, str], ...] = ()
    output_value = exact_output_value(plant, plant.h[0])
    if relative_degree < n:
        # first the numbers (fast, and all the design needs), then the symbolic equations within their budget
        deadline.check()
        found = None
        if well_defined:
            found, kinks = zero_dynamics_eigenvalues(plant, graph, output_derivatives, f_nodes, [g_nodes],
                                                      [graph.neg(graph.div(a, b))])
            if kinks:
                warnings.append(kink_warning(graph, kinks))
        if found is None:
            classification = "inconclusive"
            if well_defined:
                warnings.append("the linearization at the operating point is not finite in double precision "
                                "(b(x0) is tiny or a derivative is undefined there): the zero dynamics are "
                                "not classified")
        else:
            eigenvalues, classification = found, classify(found)
        internal, source = internal_coordinates(plant, graph, output_derivatives, [g_field], samples)
        if internal is not None:
            held = [output_value] + [sp.Integer(0)] * (relative_degree - 1)
            jacobian_det, equations, not_found = symbolic_normal_form(
                plant, graph, output_derivatives, internal, f_field, held, limits, deadline)
            if not_found:
                warnings.append(not_found_warning(not_found))
    zero_dynamics = ZeroDynamics(equations, eigenvalues, classification, output_value, float(at_x0["h"][0]))
    return Analysis(plant, graph, relative_degree, well_defined, output_derivatives, a, b, b0,
                    internal, source, jacobian_det, zero_dynamics, tuple(warnings), not_found)


# ------------------------------------------------------------------ as programs read it

@dataclass(frozen=True)
class PrintedExpressions:
    """Expression texts in SymPy syntax; `subexpressions` is non-empty when they were too large to spell out."""
    output_derivatives: tuple[str, ...]
    a: str | None
    b: str | None
    subexpressions: tuple[tuple[str, str], ...]


def print_expressions(analysis: Analysis) -> PrintedExpressions:
    roots = list(analysis.output_derivatives)
    if analysis.a is not None:
        roots += [analysis.a, analysis.b]
    temporaries, texts = expression_texts(analysis.graph, roots)
    r = len(analysis.output_derivatives)
    has_ab = analysis.a is not None
    return PrintedExpressions(tuple(texts[:r]), texts[r] if has_ab else None, texts[r + 1] if has_ab else None,
                              tuple(temporaries))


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
