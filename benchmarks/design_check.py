"""The design check's stable b/b_hat intervals: the edge method against the scan it replaced, in one run.

The scan (`toolchain.design.scan_gain_intervals`, what the check did before) solves the loop's
eigenvalues at 1,000 log-spaced ratios and bisects every edge to 1e-9; the edge method
(`gain_stability`) finds the edges where q = 1/G(e^(i theta)) is real and solves the eigenvalues once per
sub-interval. Both run here on the same loops of the paper's design with longer delays; eigenvalue
solves are counted, times are wall and CPU seconds (numpy's BLAS may use a second thread).
`design_check_section()` returns the markdown lines of BENCHMARKS.md's section (benchmarks/run.py).
Run alone: python benchmarks/design_check.py
"""
from __future__ import annotations

import dataclasses
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

import toolchain.design as design_module
from toolchain.design import gain_stability, integrator_chain, sampled_loop, scan_gain_intervals
from toolchain.pipeline import design_for, load_and_analyze

ROOT = Path(__file__).resolve().parent.parent
CASES = [        # (label, changes to the paper's design)
    ("paper: Ts = 1 ms, d = 10, ds = 1", {}),
    ("d = 50, ds = 50", {"tdc_delay_samples": 50, "tdo_delay_samples": 50}),
    ("d = 100, ds = 37", {"tdc_delay_samples": 100, "tdo_delay_samples": 37}),
    ("Ts = 40 us, d = 250, ds = 1", {"sample_time": 4e-5, "tdc_delay_samples": 250, "tdo_delay_samples": 1}),
    ("d = 250, ds = 250", {"tdc_delay_samples": 250, "tdo_delay_samples": 250}),
]
PLANT_FILES = ("third_order.yaml", "pneumatic_servo.yaml")


@contextmanager
def counted_solves() -> Iterator[list[int]]:
    """Count the checks' eigenvalue solves (toolchain.design._eigenvalues) inside the block."""
    solves: list[int] = []
    original = design_module._eigenvalues
    design_module._eigenvalues = lambda matrix: solves.append(len(matrix)) or original(matrix)
    try:
        yield solves
    finally:
        design_module._eigenvalues = original


def _timed(job: Callable[[], object]) -> tuple[object, float, float, int]:
    """(result, wall s, CPU s, eigenvalue solves) of one run of `job`."""
    with counted_solves() as solves:
        wall, cpu = time.perf_counter(), time.process_time()
        result = job()
        return result, time.perf_counter() - wall, time.process_time() - cpu, len(solves)


def _largest_difference(fast, slow) -> str:
    if len(fast) != len(slow):
        return f"different: {fast} against {slow}"
    if not fast:
        return "none (no stable interval)"
    return f"{max(abs(a - b) / b for a, b in zip(np.ravel(fast), np.ravel(slow))):.1e}"


def design_check_section() -> list[str]:
    plant, analysis = load_and_analyze(ROOT / "plants" / "third_order.yaml")
    paper = design_for(plant, analysis, force=True)
    rows = ["## Design check: the stable b/b_hat intervals", "",
            "`benchmarks/design_check.py`: the edge method (one eigenvalue solve per sub-interval between the "
            "edges, found where q = 1/G(e^(i theta)) is real) against the scan it replaced (1,000 ratios, each "
            "edge bisected to 1e-9), on the loop of the paper's design on y'' = b u with the delays changed, "
            "one run each in the same process. Largest difference: between the edges of the two, relative.", "",
            "| loop | states | scan: solves | scan [s] | scan CPU [s] | edges: solves | edges [s] | "
            "edges CPU [s] | speed-up, wall | speed-up, CPU | largest difference |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for label, changes in CASES:
        design = dataclasses.replace(paper, **changes)
        loop = sampled_loop(design, integrator_chain(design))
        slow, slow_wall, slow_cpu, slow_solves = _timed(lambda: scan_gain_intervals(loop))
        fast, fast_wall, fast_cpu, fast_solves = _timed(lambda: gain_stability(loop).intervals)
        rows.append(f"| {label} | {len(loop.base)} | {slow_solves} | {slow_wall:.2f} | {slow_cpu:.2f} | "
                    f"{fast_solves} | {fast_wall:.3f} | {fast_cpu:.3f} | {slow_wall / fast_wall:.0f} | "
                    f"{slow_cpu / fast_cpu:.0f} | {_largest_difference(fast, slow)} |")
        print(rows[-1], flush=True)
    rows += ["", "The whole check of each plant file (`design_for`: the region, the nominal loop, the loops around "
             "the plant's linearization at its points, margins and noise gains):", "",
             "| plant | points on the plant | eigenvalue solves | [s] |", "|---|---:|---:|---:|"]
    for name in PLANT_FILES:
        plant, analysis = load_and_analyze(ROOT / "plants" / name)
        design, wall, _, solves = _timed(lambda: design_for(plant, analysis, force=True))
        rows.append(f"| {name} | {len(design.checks.plant_loops)} | {solves} | {wall:.3f} |")
        print(rows[-1], flush=True)
    return rows + [""]


if __name__ == "__main__":
    print("\n".join(design_check_section()))
