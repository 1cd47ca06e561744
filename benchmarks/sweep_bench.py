"""iol-gen sweep's speed: the pneumatic servo over piston mass and supply pressure, in one run.

`sweep_section()` returns the markdown lines of BENCHMARKS.md's section (benchmarks/run.py):
1. a 500-run sweep against 10 naive runs (simulate sample by sample with CVODES, what a sweep would
   cost run by run before the compiled loop), measured side by side;
2. CPU seconds per run and per loop-sample of a sweep in this one process (the process's own CPU
   time, which other work on the machine inflates less than the wall time), at the file's substeps
   and at 20, and from them the wall time of 100,000 runs on every core of an idle machine;
3. the 100,000-run sweep on every core (the target: within 10 minutes on the 2-core machine), with
   the load average before and after it (the machine may be shared);
4. the file's substeps over the sweep's corners: max |y - y_ref| against RK4 with 1000 substeps.
Run alone: python benchmarks/sweep_bench.py [--runs N]
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import itertools
import time
from pathlib import Path

import numpy as np

from toolchain.pipeline import design_for, load_and_analyze
from toolchain.simulation import simulate
from toolchain.sweeps import ParameterRange, run_sweep, sweep_job

ROOT = Path(__file__).resolve().parent.parent
PLANT = ROOT / "plants" / "pneumatic_servo.yaml"
RANGES = (ParameterRange("M", 0.4, 1.2), ParameterRange("Ps", 4.0e5, 7.0e5))
BIG_RUNS = 100_000
TARGET_SECONDS = 600.0
NAIVE_RUNS = 2                   # timed; the budget is 10 times their mean
CPU_RUNS = 1024                  # runs of the in-process sweep whose CPU time is measured


def loaded(**simulation):
    plant, analysis = load_and_analyze(PLANT)
    if simulation:
        plant = dataclasses.replace(plant, simulation=dataclasses.replace(plant.simulation, **simulation))
    return plant, design_for(plant, analysis, force=True)


def timed_sweep(runs: int, workers: int | None = None, **simulation) -> tuple[float, float, dict]:
    """(wall, this process's CPU seconds, the JSON summary) of a sweep of `runs` runs after compilation."""
    plant, design = loaded(**simulation)
    job = sweep_job(plant, design, runs, RANGES, seed=0)
    start, cpu = time.perf_counter(), time.process_time()
    result = run_sweep(job, workers=workers)
    return time.perf_counter() - start, time.process_time() - cpu, result.to_json()


def corner_rows(counts: tuple[int, ...] = (5, 10, 20)) -> list[str]:
    """At each corner of RANGES: max |y - y_ref| of RK4 at each substep count, y_ref at 1000 substeps,
    and whether u is the same at every sample."""
    rows = [f"| {', '.join(span.name for span in RANGES)} | " + " | ".join(f"{c} substeps" for c in counts) + " |",
            "|---|" + "---:|" * len(counts)]
    for corner in itertools.product(*((span.low, span.high) for span in RANGES)):
        values = {span.name: value for span, value in zip(RANGES, corner)}
        runs = {c: simulate(*loaded(substeps=c), parameter_overrides=values, max_steps=10 ** 8)
                for c in (*counts, 1000)}
        finest = runs[1000]
        cells = [f"{np.max(np.abs(runs[c].y - finest.y)):.2g}"
                 + ("" if np.array_equal(runs[c].u, finest.u) else " (u differs)") for c in counts]
        rows.append(f"| {', '.join(f'{v:g}' for v in corner)} | " + " | ".join(cells) + " |")
    return rows


def load_average() -> str:
    return "/".join(f"{value:.1f}" for value in os.getloadavg())


def sweep_section(big_runs: int = BIG_RUNS) -> list[str]:
    plant, design = loaded()
    cores, substeps = os.cpu_count() or 1, plant.simulation.substeps
    cvodes, _ = loaded(integrator="cvodes")
    for count in (substeps, 20):
        timed_sweep(16, substeps=count)                  # compiled once, outside the timings
    naive = []
    for _ in range(NAIVE_RUNS):
        start = time.perf_counter()
        simulate(cvodes, design, parameter_overrides={"M": 0.8, "Ps": 5.5e5})
        naive.append(time.perf_counter() - start)
    naive_run = sum(naive) / len(naive)
    small, _, _ = timed_sweep(500)
    lines = ["## Sweeps: the pneumatic servo over piston mass and supply pressure", "",
             f"`benchmarks/sweep_bench.py`: `iol-gen sweep plants/pneumatic_servo.yaml --param M=0.4:1.2 "
             f"--param Ps=4e5:7e5` (3 s at 2 kHz, 6000 samples, RK4 with the file's {substeps} substeps) on "
             f"{cores} local processes, wall time after the loop's compilation; a naive run: simulate sample by "
             f"sample with CVODES (the mean of {NAIVE_RUNS}), measured in the same run.", "",
             "| what | runs | wall [s] | per run [ms] | target |", "|---|---:|---:|---:|---|"]
    lines.append(f"| naive run (per-sample CVODES) | 1 | {naive_run:.2f} | {1e3 * naive_run:.0f} | |")
    verdict = "meets" if small <= 10 * naive_run else "MISSES"
    lines.append(f"| sweep | 500 | {small:.2f} | {1e3 * small / 500:.1f} | {small / (10 * naive_run):.2f} of 10 naive "
                 f"runs: {verdict} |")
    print("\n".join(lines[-2:]), flush=True)
    cpu_lines = ["", f"CPU time of a {CPU_RUNS}-run sweep in one process (everything a sweep does per run: the "
                 "draws, the compiled loop, the statistics), and the wall time it gives 100,000 runs on "
                 f"{cores} idle cores:", "",
                 "| substeps | CPU per run [ms] | CPU per loop-sample [us] | 100,000 runs on idle cores [s] "
                 "| load average |",
                 "|---:|---:|---:|---:|---|"]
    for count in (substeps, 20):
        before = load_average()
        _, cpu, summary = timed_sweep(CPU_RUNS, workers=1, substeps=count)
        per_run = cpu / CPU_RUNS
        cpu_lines.append(f"| {count} | {1e3 * per_run:.2f} | {1e6 * per_run / summary['samples']:.2f} | "
                         f"{per_run * BIG_RUNS / cores:.0f} | {before} -> {load_average()} |")
        print(cpu_lines[-1], flush=True)
    before = load_average()
    seconds, _, summary = timed_sweep(big_runs)
    verdict = "meets" if seconds <= TARGET_SECONDS else "MISSES"
    target = f"{TARGET_SECONDS:.0f} s: {verdict}" if big_runs == BIG_RUNS else f"(the target is for {BIG_RUNS} runs)"
    lines.append(f"| sweep | {big_runs} | {seconds:.0f} | {1e3 * seconds / big_runs:.2f} | {target} |")
    print(lines[-1], flush=True)
    rms = summary["tracking_rms"]
    note = (f"The {big_runs}-run sweep (load average {before} before, {load_average()} after): {summary['diverged']} "
            f"diverged, tracking rms median {rms['median']:.4g} m, p95 {rms['p95']:.4g} m, max {rms['max']:.4g} m at "
            + ", ".join(f"{k} = {v:.4g}" for k, v in summary["worst"]["parameters"].items()) + ".")
    corners = corner_rows()
    print("\n".join(corners), flush=True)
    return lines + cpu_lines + ["", note, "", "The file's substeps over the corners of the sweep: max |y - y_ref| over "
                                "the run, y_ref from RK4 with 1000 substeps (the same u at every sample unless "
                                "marked):", "", *corners, ""]


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--runs", type=int, default=BIG_RUNS, help="runs of the large sweep")
    print("\n".join(sweep_section(parser.parse_args().runs)))
