"""Closed-loop simulation cost: 10 s of the paper's plant at 1 kHz, by controller implementation.

`simulate_section()` returns the markdown lines of BENCHMARKS.md's section (benchmarks/run.py).
The requirement: with the compiled C controller in the loop, the 10 s run costs under 1 s.
"""
from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path
from typing import Callable

from toolchain.pipeline import design_for, load_and_analyze
from toolchain.simulation import simulate
from toolchain.controllers import generated_controller

ROOT = Path(__file__).resolve().parent.parent
PLANT = ROOT / "plants" / "third_order.yaml"
BUDGET_SECONDS = 1.0


def best_of(repeats: int, run: Callable[[], object]) -> tuple[float, float]:
    """(wall, CPU) seconds of the fastest of `repeats` runs."""
    best = (float("inf"), float("inf"))
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        run()
        best = min(best, (time.perf_counter() - wall, time.process_time() - cpu))
    return best


def simulate_section(repeats: int = 3) -> list[str]:
    plant, analysis = load_and_analyze(PLANT)
    # CVODES, one call per sample, as the table says (rk4, the default, runs the reference law compiled:
    # benchmarks/fastloop_bench.py)
    plant = dataclasses.replace(plant, simulation=dataclasses.replace(plant.simulation, integrator="cvodes"))
    design = design_for(plant, analysis, force=True)
    samples = int(round(plant.simulation.duration / design.sample_time))
    lines = ["## Closed-loop simulation: 10 s at 1 kHz",
             "",
             f"`iol-gen simulate plants/third_order.yaml` ({samples} samples, plant integrated by CVODES with "
             "abstol 1e-12, reltol 1e-10, one call per sample), by the implementation of the TDC + TDO step "
             f"in the loop (`benchmarks/simulate_bench.py`, best of {repeats}; the C is compiled once beforehand, "
             "gcc -O2). Budget for the compiled C: under 1 s.",
             "",
             "| controller in the loop | wall [s] | CPU [s] | per sample [us] |",
             "|---|---:|---:|---:|"]
    with tempfile.TemporaryDirectory(prefix="iol-gen-bench-") as scratch:
        compile_start = time.perf_counter()
        c_steps = [generated_controller(plant, analysis, "c", Path(scratch) / f"c{i}").step for i in range(repeats)]
        compile_seconds = (time.perf_counter() - compile_start) / repeats
        python_steps = [generated_controller(plant, analysis, "python", Path(scratch) / f"py{i}").step
                        for i in range(repeats)]
        runs = [("generated C (ctypes)", True, lambda: simulate(plant, design, "tdo", step=c_steps.pop())),
                ("generated Python", False, lambda: simulate(plant, design, "tdo", step=python_steps.pop())),
                ("CasADi reference law", False, lambda: simulate(plant, design, "tdo")),
                ("zero input (the plant alone)", False,
                 lambda: simulate(plant, design, "tdo", step=lambda y, r: 0.0))]
        for label, budgeted, run in runs:
            wall, cpu = best_of(repeats, run)
            verdict = f" ({'within' if wall < BUDGET_SECONDS else 'OVER'} the 1 s budget)" if budgeted else ""
            lines.append(f"| {label}{verdict} | {wall:.3f} | {cpu:.3f} | {1e6 * wall / samples:.1f} |")
            print(lines[-1], flush=True)
    lines += ["", f"Generating and compiling the C once: {compile_seconds:.2f} s.", ""]
    return lines


if __name__ == "__main__":
    print("\n".join(simulate_section()))
