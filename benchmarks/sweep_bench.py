"""iol-gen sweep's speed: the pneumatic servo over piston mass and supply pressure, in one run.

`sweep_section()` returns the markdown lines of BENCHMARKS.md's section (benchmarks/run.py):
1. a 500-run sweep against 10 naive runs (simulate sample by sample with CVODES, what a sweep would
   cost run by run before the compiled loop), measured side by side;
2. the 100,000-run sweep on every core (the target: within 10 minutes on the 2-core machine), and
   the same at 10 substeps, which the convergence study (benchmarks/fastloop_bench.py) shows to be
   as exact as the encoder can tell (the same inputs u at every sample).
Run alone: python benchmarks/sweep_bench.py [--runs N]
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

from toolchain.pipeline import design_for, load_and_analyze
from toolchain.simulate import simulate
from toolchain.sweep import ParameterRange, run_sweep, sweep_job

ROOT = Path(__file__).resolve().parent.parent
PLANT = ROOT / "plants" / "pneumatic_servo.yaml"
RANGES = (ParameterRange("M", 0.4, 1.2), ParameterRange("Ps", 4.0e5, 7.0e5))
BIG_RUNS = 100_000
TARGET_SECONDS = 600.0
NAIVE_RUNS = 2                   # timed; the budget is 10 times their mean


def loaded(**simulation):
    plant, analysis = load_and_analyze(PLANT)
    if simulation:
        plant = dataclasses.replace(plant, simulation=dataclasses.replace(plant.simulation, **simulation))
    return plant, design_for(plant, analysis, force=True)


def timed_sweep(runs: int, **simulation) -> tuple[float, dict]:
    plant, design = loaded(**simulation)
    job = sweep_job(plant, design, runs, RANGES, seed=0)
    start = time.perf_counter()
    result = run_sweep(job)
    return time.perf_counter() - start, result.to_json()


def sweep_section(big_runs: int = BIG_RUNS) -> list[str]:
    plant, design = loaded()
    cvodes, _ = loaded(integrator="cvodes")
    timed_sweep(16)                                      # compiled once, outside the timings
    naive = []
    for _ in range(NAIVE_RUNS):
        start = time.perf_counter()
        simulate(cvodes, design, parameter_overrides={"M": 0.8, "Ps": 5.5e5})
        naive.append(time.perf_counter() - start)
    naive_run = sum(naive) / len(naive)
    small, small_summary = timed_sweep(500)
    lines = ["## Sweeps: the pneumatic servo over piston mass and supply pressure", "",
             f"`benchmarks/sweep_bench.py`: `iol-gen sweep plants/pneumatic_servo.yaml --param M=0.4:1.2 "
             f"--param Ps=4e5:7e5` (3 s at 2 kHz, RK4 with the file's 20 substeps) on {os.cpu_count()} local "
             "processes, wall time after the loop's compilation; a naive run: simulate sample by sample with "
             f"CVODES (the mean of {NAIVE_RUNS}), measured in the same run.", "",
             "| what | runs | wall [s] | per run [ms] | target |", "|---|---:|---:|---:|---|"]
    lines.append(f"| naive run (per-sample CVODES) | 1 | {naive_run:.2f} | {1e3 * naive_run:.0f} | |")
    verdict = "meets" if small <= 10 * naive_run else "MISSES"
    lines.append(f"| sweep | 500 | {small:.2f} | {1e3 * small / 500:.1f} | {small / (10 * naive_run):.2f} of 10 naive "
                 f"runs: {verdict} |")
    print("\n".join(lines[-2:]), flush=True)
    notes = []
    for substeps in (20, 10):
        seconds, summary = timed_sweep(big_runs, substeps=substeps)
        verdict = "meets" if seconds <= TARGET_SECONDS else "MISSES"
        target = f"{TARGET_SECONDS:.0f} s: {verdict}" if substeps == 20 else "(substeps 10)"
        lines.append(f"| sweep, {substeps} substeps | {big_runs} | {seconds:.0f} | {1e3 * seconds / big_runs:.1f} | "
                     f"{target} |")
        print(lines[-1], flush=True)
        rms = summary["tracking_rms"]
        notes.append(f"- {substeps} substeps: {summary['diverged']} diverged, tracking rms median {rms['median']:.4g} m, "
                     f"p95 {rms['p95']:.4g} m, max {rms['max']:.4g} m at "
                     + ", ".join(f"{k} = {v:.4g}" for k, v in summary["worst"]["parameters"].items()))
    return lines + ["", f"The {big_runs}-run sweeps:", *notes, ""]


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--runs", type=int, default=BIG_RUNS, help="runs of the large sweep")
    print("\n".join(sweep_section(parser.parse_args().runs)))
