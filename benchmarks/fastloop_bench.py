"""The compiled closed loop (toolchain/fastloop.py) against the per-sample CVODES loop, in one run.

`fastloop_section()` returns the markdown lines of BENCHMARKS.md's section (benchmarks/run.py):
1. simulate of the paper's 10 s at 1 kHz: the compiled RK4 loop (10 substeps, after compilation)
   against the per-sample loop with CVODES (what simulate ran before, one CasADi call per sample);
   the one-time compilation is timed apart, in a fresh cache folder;
2. loop-samples per second of batches (1000 runs of the paper's plant, 256 of the pneumatic servo);
3. the convergence study: RK4 with 2 ... 1000 substeps and CVODES at two tolerances, each against
   RK4 with 1000 substeps, on the paper's run and the pneumatic servo's (max |y - y_ref| over the run).
Run alone: python benchmarks/fastloop_bench.py
"""
from __future__ import annotations

import dataclasses
import os
import tempfile
from pathlib import Path

import numpy as np

import toolchain.plant_model as plant_model
from toolchain import fastloop
from toolchain.commands import command, initial_state
from toolchain.pipeline import design_for, load_and_analyze
from toolchain.plant_model import output_function, parameter_values
from toolchain.reference import law_initial_state
from toolchain.simulation import simulate, steady_input

from simulate_bench import best_of    # benchmarks/: the folder of this script

ROOT = Path(__file__).resolve().parent.parent
PAPER, PNEUMATIC = ROOT / "plants" / "third_order.yaml", ROOT / "plants" / "pneumatic_servo.yaml"
TARGET_RATIO = 0.05            # the compiled run: at most this share of the per-sample CVODES loop
PROTOTYPE_RATE = 36e6          # loop-samples per second of the struct-of-arrays prototype (paper plant)
TIGHT_CVODES = {"abstol": 1e-14, "reltol": 1e-13}


def loaded(path: Path, **simulation):
    plant, analysis = load_and_analyze(path)
    if simulation:
        plant = dataclasses.replace(plant, simulation=dataclasses.replace(plant.simulation, **simulation))
    return plant, design_for(plant, analysis, force=True)


def batch_rate(path: Path, runs: int, repeats: int = 3) -> tuple[float, float, int]:
    """(loop-samples per CPU second, CPU seconds, samples per run) of `runs` loops of the file's run
    with their own noise seeds, in one run_loops call."""
    plant, design = loaded(path)
    loop = fastloop.closed_loop(plant, design)
    x0 = initial_state(plant)
    values = np.array(list(parameter_values(plant, simulated=True).values()))
    y0 = float(output_function(plant, simulated=True)(x0))
    samples = int(round(plant.simulation.duration / design.sample_time))
    state = law_initial_state(design, y0, steady_input(plant, x0) or 0.0)
    r = command(plant.simulation, design.sample_time, samples, y0)
    noise = np.array([np.random.default_rng(seed).uniform(-1e-6, 1e-6, samples) for seed in range(runs)])
    _, cpu = best_of(repeats, lambda: fastloop.run_loops(
        loop, np.tile(x0, (runs, 1)), np.tile(state, (runs, 1)), np.full(runs, y0),
        np.tile(values, (runs, 1)).reshape(runs, len(values)), np.tile(r, (runs, 1)), noise))
    return runs * samples / cpu, cpu, samples


def convergence_rows(path: Path, substeps: tuple[int, ...]) -> list[str]:
    """max |y - y_ref| of RK4 at each substep count and of CVODES, y_ref: RK4 with 1000 substeps."""
    def y(integrator: str, count: int = 10) -> np.ndarray:
        plant, design = loaded(path, integrator=integrator, substeps=count)
        return simulate(plant, design, max_steps=10 ** 8).y
    finest = y("rk4", 1000)
    name = path.stem
    rows = [f"| {name} | RK4, {count} substeps | {np.max(np.abs(y('rk4', count) - finest)):.2g} |" for count in substeps]
    rows.append(f"| {name} | CVODES abstol 1e-12, reltol 1e-10 (simulate's) | {np.max(np.abs(y('cvodes') - finest)):.2g} |")
    saved = dict(plant_model.CVODES_OPTIONS)
    try:
        plant_model.CVODES_OPTIONS.update(TIGHT_CVODES)
        tight = y("cvodes")
    finally:
        plant_model.CVODES_OPTIONS.clear()
        plant_model.CVODES_OPTIONS.update(saved)
    rows.append(f"| {name} | CVODES abstol 1e-14, reltol 1e-13 | {np.max(np.abs(tight - finest)):.2g} |")
    return rows


def fastloop_section(repeats: int = 3) -> list[str]:
    lines = ["## The compiled closed loop against the per-sample CVODES loop", "",
             "`benchmarks/fastloop_bench.py`: `simulate` of `plants/third_order.yaml` (10 s at 1 kHz, the CasADi "
             "reference law), once through the compiled loop (RK4, 10 substeps, the default integrator; "
             "toolchain/fastloop.py) and once sample by sample with CVODES (abstol 1e-12, reltol 1e-10, one call per "
             f"sample: simulation.integrator cvodes), best of {repeats}, side by side in this run. "
             f"Target: the compiled run in at most {TARGET_RATIO:g} of the CVODES loop's time, after compilation.", "",
             "| run | wall [s] | CPU [s] | per sample [us] |", "|---|---:|---:|---:|"]
    fast_plant, design = loaded(PAPER, integrator="rk4")
    slow_plant, _ = loaded(PAPER, integrator="cvodes")
    with tempfile.TemporaryDirectory(prefix="iol-gen-bench-cache-") as cache:
        previous = os.environ.get("XDG_CACHE_HOME")
        os.environ["XDG_CACHE_HOME"] = cache
        fastloop._loaded.clear()
        try:
            compiled = fastloop.closed_loop(fast_plant, design)
        finally:
            if previous is None:
                os.environ.pop("XDG_CACHE_HOME")
            else:
                os.environ["XDG_CACHE_HOME"] = previous
            fastloop._loaded.clear()
    fastloop.closed_loop(fast_plant, design)                     # the user's cache, for the runs below
    samples = 10_000
    fast = best_of(repeats, lambda: simulate(fast_plant, design))
    slow = best_of(repeats, lambda: simulate(slow_plant, design))
    for label, (wall, cpu) in (("compiled loop (RK4, 10 substeps)", fast), ("per-sample CVODES loop", slow)):
        lines.append(f"| {label} | {wall:.4f} | {cpu:.4f} | {1e6 * wall / samples:.2f} |")
        print(lines[-1], flush=True)
    ratio = fast[0] / slow[0]
    verdict = "meets" if ratio <= TARGET_RATIO else "MISSES"
    lines += ["", f"Ratio (wall): {ratio:.4f}, {verdict} the target of {TARGET_RATIO:g}. Compiling the loop once "
                  f"(a fresh cache, {' '.join(compiled.command[1:])}): {compiled.compile_seconds:.2f} s.", ""]
    lines += ["Batches of runs in one call (each with its own noise seed), CPU time, best of 3; the issue's "
              f"struct-of-arrays prototype reached {PROTOTYPE_RATE / 1e6:g} million loop-samples per second on the "
              "paper's plant:", "",
              "| plant | runs | samples per run | CPU [s] | loop-samples per second | against the prototype |",
              "|---|---:|---:|---:|---:|---:|"]
    for path, runs in ((PAPER, 1000), (PNEUMATIC, 256)):
        rate, cpu, per_run = batch_rate(path, runs)
        lines.append(f"| {path.stem} | {runs} | {per_run} | {cpu:.2f} | {rate / 1e6:.2f} million | "
                     f"{rate / PROTOTYPE_RATE:.2f} |")
        print(lines[-1], flush=True)
    lines += ["", "The convergence study: max |y - y_ref| over the whole run, y_ref from RK4 with 1000 substeps "
                  "(docs/sweep.md). The pneumatic servo's RHS switches (flow regimes, the valve's sign), so RK4's "
                  "order is not 4 there, but its errors stay far below the encoder's 4.3e-5 m.", "",
              "| plant | integrator | max abs(y - y_ref) |", "|---|---|---:|"]
    for path, counts in ((PAPER, (2, 5, 10, 20, 100)), (PNEUMATIC, (2, 5, 10, 20, 40))):
        rows = convergence_rows(path, counts)
        lines += rows
        print("\n".join(rows), flush=True)
    return lines + [""]


if __name__ == "__main__":
    print("\n".join(fastloop_section()))
