"""MIMO analysis: vector relative degree (r_1 ... r_m), decoupling matrix b(x), normal form, zero dynamics."""
from __future__ import annotations

from dataclasses import dataclass

import sympy as sp

from ..analysis import ZeroDynamics
from ..dag import Graph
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
