"""Analysis time on densely coupled plants of relative degree 2 (issue 13 item 9): every f_i is a polynomial
in every x_j, so nothing is sparse for the derivatives, the coordinates or the elimination to exploit.

The plant (seeded): x_i' = -x_i + sum_j (c_ij x_j + d_ij x_j**2), c_ij in +-{1, 2, 3}/10, d_ij in +-{1, 2}/100;
g = e2 (so L_g h = 0 and L_g L_f h = c_12 + 2 d_12 x2 != 0 at 0), y = x1, operating point 0. The zero dynamics
have n - 2 states; their equations are quadratic in x2 and not found by elimination of linear equations, which
iol-gen must say quickly. Run alone: python benchmarks/dense_analysis.py
"""
from __future__ import annotations

import random
import time

import sympy as sp

from toolchain.analysis import AnalysisLimits, analysis_json, analyze
from toolchain.spec import parse_plant

SIZES = (6, 7, 8, 9, 10, 12, 14, 16, 18, 20)
TARGET_SECONDS = 5.0          # the whole report at 20 states
RUNS = 3                      # each time is the best of this many
# the full report at commit 668d1a3, before the numbers came first: 6 to 8 measured here the same way; from 9
# states on it stopped at its 120 s time limit with no report (issue 13 item 9, at 9 and 20 states)
BEFORE = {6: "1.3", 7: "8.1", 8: "105", 9: "> 120, no report", 20: "> 120, no report"}


def dense_plant_text(n: int, seed: int = 0) -> str:
    """The plant file of the module docstring, with n states."""
    rng = random.Random(seed)
    f = []
    for i in range(1, n + 1):
        terms = [f"-x{i}"]
        for j in range(1, n + 1):
            terms.append(f"{rng.choice([-3, -2, -1, 1, 2, 3])}/10*x{j} + {rng.choice([-2, -1, 1, 2])}/100*x{j}**2")
        f.append(" + ".join(terms))
    g = ["0", "1"] + ["0"] * (n - 2)
    return (f"name: dense{n}\nstates: [{', '.join(f'x{i}' for i in range(1, n + 1))}]\ninputs: [u]\noutputs: [y]\n"
            f"f: [{', '.join(repr(e) for e in f)}]\ng: [{', '.join(g)}]\nh: [x1]\n")


def best_of(job) -> tuple[float, object]:
    """(wall time of job(), best of RUNS, SymPy's cache emptied before each: no run profits from the one
    before; job's result)."""
    best = float("inf")
    for _ in range(RUNS):
        sp.core.cache.clear_cache()
        start = time.perf_counter()
        result = job()
        best = min(best, time.perf_counter() - start)
    return best, result


def iol_gen_seconds(text: str, limits: AnalysisLimits = AnalysisLimits()) -> tuple[float, dict]:
    """Reading, analysing and printing the JSON report: (seconds, the report)."""
    return best_of(lambda: analysis_json(analyze(parse_plant(text, "dense.yaml"), limits)))


def plain_sympy(text: str) -> tuple[sp.Expr, sp.Expr]:
    """a and b in plain SymPy (reading included): gradients of h and L_f h as row vectors, no simplification."""
    plant = parse_plant(text, "dense.yaml")
    x, f, g = sp.Matrix(plant.states), sp.Matrix(plant.f), sp.Matrix(plant.g)
    lf_h = (sp.Matrix([plant.h[0]]).jacobian(x) * f)[0]
    assert (sp.Matrix([plant.h[0]]).jacobian(x) * g)[0] == 0          # r > 1
    gradient = sp.Matrix([lf_h]).jacobian(x)
    a, b = (gradient * f)[0], (gradient * g)[0]
    str(a), str(b)
    return a, b


def dense_analysis_section() -> list[str]:
    rows = ["## Symbolic analysis: dense plants of relative degree 2", "",
            "`benchmarks/dense_analysis.py`: x_i' = -x_i + sum_j (c_ij x_j + d_ij x_j^2) with seeded coefficients, "
            f"g = e2, y = x1. Wall time (best of {RUNS}) of reading, analysing and printing the JSON report: with "
            "a symbolic budget of 0 (relative degree, a, b, well-definedness and the zero-dynamics eigenvalues: "
            "what comes first) and in full (with the internal coordinates, det d(z, eta)/dx and the attempt at "
            "the zero-dynamics equations, which are quadratic here and reported as not found); plain SymPy "
            "computing r, a and b only; and the full report before the numbers came first (commit 668d1a3). "
            f"Target: the full report under {TARGET_SECONDS:g} s at {SIZES[-1]} states.", "",
            "| states | numbers first [s] | full report [s] | zero-dynamics equations | plain SymPy r, a, b [s] "
            "| before [s] |", "|---:|---:|---:|---|---:|---:|"]
    iol_gen_seconds(dense_plant_text(3))          # warm-up: SymPy's and numpy's first-call costs are not the plant's
    for n in SIZES:
        text = dense_plant_text(n)
        first, _ = iol_gen_seconds(text, AnalysisLimits(max_symbolic_nodes=0))
        full, out = iol_gen_seconds(text)
        assert out["relative_degree"] == 2 and out["well_defined"] and len(out["zero_dynamics"]["eigenvalues"]) == n - 2
        equations = ("found" if "equations" in out["zero_dynamics"] else
                     "not found within the budget" if "not_found_within" in out else "not found (nonlinear)")
        plain, _ = best_of(lambda: plain_sympy(text))
        rows.append(f"| {n} | {first:.2f} | {full:.2f} | {equations} | {plain:.2f} | {BEFORE.get(n, '')} |")
        print(rows[-1], flush=True)
    verdict = "meets" if full < TARGET_SECONDS else "MISSES"
    return rows + ["", f"At {SIZES[-1]} states the full report takes {full:.2f} s: {verdict} the target of "
                       f"{TARGET_SECONDS:g} s.", ""]


if __name__ == "__main__":
    print("\n".join(dense_analysis_section()))
