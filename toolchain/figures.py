"""Figures: the numbers the design checks compute with LAPACK, as iol-gen writes and compares them.

An eigenvalue, a bisected stability edge or a least-squares steady state moves in its last digits with
the BLAS kernel numpy's OpenBLAS picks for the CPU (AVX-512, Haswell, Zen, Arm ...): measured over every
plant in plants/, by up to 1.5e-11 relative, and residues of Newton's method that are 0 in exact
arithmetic (1e-30 here, 5.9e-31 there). The generated code never holds such a figure, so it is the
same byte for byte everywhere. For the figures:

- they are written rounded to FIGURE_DIGITS significant digits (`rounded`), and a point's state and
  input with Newton's residues as 0 (`snapped`);
- two figures agree when they differ by at most FIGURE_RTOL of the larger, or both lie within
  FIGURE_FLOOR of 0 (`differences` lists where two documents do not agree);
- a folder is rewritten with the figures it holds where the fresh ones agree with them (`settled`),
  so regenerating on another machine changes no byte unless something really changed.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Iterable, Sequence

from .errors import quoted

FIGURE_DIGITS = 10        # significant digits written; the stability edges are bisected to 1e-9
FIGURE_RTOL = 1e-8        # figures agreeing to this, relative to the larger, are the same figure
FIGURE_FLOOR = 1e-12      # below this (times the point's scale, at least 1) a state or input is 0
EDGE_DISTANCE = 1e-6      # a verdict whose figure lies this close to its edge says so (relative)
TIE_RTOL = 1e-11          # eigenvalue moduli this close are a tie (the kernels moved them by 1.2e-13 at most)


def rounded(value: Any) -> Any:
    """`value` (JSON-like: dicts, lists, numbers, strings) with every float rounded to FIGURE_DIGITS
    significant digits; -0.0 becomes 0.0, non-finite floats stay as they are."""
    if isinstance(value, float):
        return float(f"{value:.{FIGURE_DIGITS}g}") + 0.0 if math.isfinite(value) else value
    if isinstance(value, dict):
        return {key: rounded(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [rounded(item) for item in value]
    return value


def snapped(values: Iterable[float]) -> list[float]:
    """The coordinates of one point (a state and its input) with those within FIGURE_FLOOR times the
    point's largest coordinate (at least 1) of zero set to 0.0: Newton's residues, not figures."""
    values = [float(v) for v in values]
    finite = [abs(v) for v in values if math.isfinite(v)]
    floor = FIGURE_FLOOR * max(1.0, *finite)
    return [0.0 if abs(v) <= floor else v for v in values]


def agree(a: float, b: float) -> bool:
    """Two figures that are the same within the stated tolerance (NaN agrees with NaN)."""
    if a == b or (math.isnan(a) and math.isnan(b)):
        return True
    if not (math.isfinite(a) and math.isfinite(b)):
        return False
    larger = max(abs(a), abs(b))
    return larger <= FIGURE_FLOOR or abs(a - b) <= FIGURE_RTOL * larger


def at_edge(value: float, edge: float) -> bool:
    """A figure within EDGE_DISTANCE (relative) of the edge that decides its verdict."""
    return math.isfinite(value) and abs(value - edge) <= EDGE_DISTANCE * max(abs(edge), abs(value))


def first_largest(values: Sequence[float], key: Callable[[int], Any] = lambda i: 0) -> int:
    """The index of the largest value, chosen the same way on every machine: among the values within TIE_RTOL
    of the largest (ties that the kernels' last digits would break), the smallest `key`, then the first."""
    values = [float(v) for v in values]
    largest = max(values)
    tied = [i for i, v in enumerate(values) if v == largest or abs(v - largest) <= TIE_RTOL * abs(largest)]
    return min(tied, key=lambda i: (key(i), i))


def differences(old: Any, new: Any, path: str = "") -> list[str]:
    """Where two JSON documents differ beyond the figures' tolerance, one line each (`path: old -> new`).
    Numbers are compared with `agree`; everything else (keys, strings, verdicts, counts) exactly."""
    if _is_figure(old) and _is_figure(new):
        return [] if agree(old, new) else [f"{path or '.'}: {old!r} -> {new!r}"]
    if isinstance(old, dict) and isinstance(new, dict):
        lines = []
        for key in sorted(set(old) | set(new), key=str):
            where = f"{path}.{key}" if path else str(key)
            if key not in old or key not in new:
                lines.append(f"{where}: {'added' if key not in old else 'removed'}")
            else:
                lines += differences(old[key], new[key], where)
        return lines
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        return [line for i, (a, b) in enumerate(zip(old, new)) for line in differences(a, b, f"{path}[{i}]")]
    return [] if old == new and type(old) is type(new) else [f"{path or '.'}: {quoted(old)} -> {quoted(new)}"]


def settled(old: Any, new: Any) -> Any:
    """`new` with every figure that agrees with its counterpart in `old` (same place, same structure
    around it) replaced by `old`'s: the written file keeps its bytes where nothing really changed."""
    if _is_figure(old) and _is_figure(new):
        return old if agree(old, new) else new
    if isinstance(old, dict) and isinstance(new, dict):
        return {key: settled(old[key], item) if key in old else item for key, item in new.items()}
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        return [settled(a, b) for a, b in zip(old, new)]
    return new


def _is_figure(value: Any) -> bool:
    """A float: counts (ints), flags and text are compared exactly."""
    return isinstance(value, float)
