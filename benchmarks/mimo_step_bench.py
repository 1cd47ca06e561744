"""Step cost of the generated MIMO C against the number of outputs m (issue 15): instructions and
nanoseconds per step, and the operation counts of toolchain.lower.operation_counts.

The plants are m decoupled double integrators with a full input matrix, y_i'' = (B u)_i with
B = 1.5 I + 0.5 (ones): every entry of B_hat^-1 and of B_hat is non-zero, so the generated step
multiplies by all of them. m = 1 is the single-input plant y'' = 2 u (the single-input API; a
SISO plant is the m = 1 case of the same lowering). The design is the step benchmark's chains'
(Ts = 1 ms, L = 10 samples, L* = 1 sample, reference poles -2, -3, observer poles -50, -60,
alpha = 0.8) on every output, no input limits. The step runs in benchmarks/step/harness.c
(-DSTEP_MIMO: output i gets y and (i + 1) r) under the flags, callgrind count and timing of
benchmarks/step_bench.py.
"""
from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np

from step_bench import (BENCH_FLAGS, CC, COUNT_STEPS, STEP_SOURCES, TIME_PROCESSES, TIME_REPEATS,
                        TIME_STEPS, _run, instructions_per_step, nanoseconds_per_step)
from toolchain.api import generate, plant_from_dict
from toolchain.lower import lower, operation_counts, state_bytes
from toolchain.pipeline import Generation

OUTPUT_COUNTS = (1, 2, 3)


def input_matrix(m: int) -> np.ndarray:
    """B = 1.5 I + 0.5 (ones): 2 on the diagonal, 0.5 off it; eigenvalues 1.5 and 1.5 + 0.5 m."""
    return 1.5 * np.eye(m) + 0.5 * np.ones((m, m))


def chain_plant(m: int, precision: str = "double") -> dict:
    """The plant mapping of m double integrators y_i'' = (B u)_i, named tdc (the harness includes tdc.h)."""
    positions, velocities = [f"p{i}" for i in range(1, m + 1)], [f"v{i}" for i in range(1, m + 1)]
    b = input_matrix(m)
    inputs = [f"u{j}" for j in range(1, m + 1)] if m > 1 else ["u"]
    columns = {name: [0] * m + [float(b[i, j]) for i in range(m)] for j, name in enumerate(inputs)}
    design = {"sample_time": 0.001, "reference_model": {"poles": [-2, -3]},
              "tdc": {"b_hat": [[float(v) for v in row] for row in b] if m > 1 else float(b[0, 0]), "delay": 0.01},
              "tdo": {"poles": [-50, -60], "alpha": 0.8, "delay": 0.001}, "precision": precision}
    return {"name": "tdc", "states": positions + velocities, "inputs": inputs,
            "outputs": [f"y{i}" for i in range(1, m + 1)] if m > 1 else ["y"],
            "f": velocities + ["0"] * m, "g": columns if m > 1 else columns["u"], "h": positions, "design": design}


def chain_generation(m: int, precision: str = "double") -> Generation:
    return generate(plant_from_dict(chain_plant(m, precision), f"chain_m{m}.yaml"), force=True)


def build(generation: Generation, folder: Path) -> Path:
    """The harness with the generated step of `generation`, built in `folder`."""
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("tdc.h", "tdc.c"):
        (folder / name).write_text(generation.files[name])
    defines = [f"-DREAL={generation.design.precision}",
               "-DSTEP_MIMO" if generation.plant.is_mimo else "-DSTEP_GENERATED"]
    objects = []
    for source in (folder / "tdc.c", STEP_SOURCES / "harness.c"):
        obj = folder / f"{source.stem}.o"
        _run([CC, *BENCH_FLAGS, *defines, f"-I{folder}", "-c", str(source), "-o", str(obj)])
        objects.append(str(obj))
    _run([CC, *objects, "-o", str(folder / "harness")])
    return folder / "harness"


def mimo_step_rows(counts: tuple[int, ...] = OUTPUT_COUNTS, precision: str = "double") -> list[str]:
    """Instructions and ns per step, and the operation counts, against m."""
    cost = ["## MIMO step cost against the number of outputs m", "",
            f"`benchmarks/mimo_step_bench.py`: m double integrators y_i'' = (B u)_i, B = 1.5 I + 0.5 (ones) "
            "(a full B_hat: every entry of B_hat and B_hat^-1 non-zero), r_i = 2, Ts = 1 ms, L = 10 samples, "
            f"L* = 1 sample, no input limits, {precision}; m = 1 is y'' = 2 u through the single-input API. "
            f"x86-64, `{CC} {' '.join(BENCH_FLAGS)}`; instructions inside the step function under callgrind "
            f"({COUNT_STEPS} steps), ns per step including the call (best of {TIME_PROCESSES * TIME_REPEATS} "
            f"runs of {TIME_STEPS} steps). m x (m = 1): the cost of m single-input steps, for comparison.", "",
            "| m | instructions/step | ns/step | instructions / (m x (m = 1)) | state [bytes] |",
            "|---:|---:|---:|---:|---:|"]
    operations = ["## MIMO operations per step against m", "",
                  "`toolchain.lower.operation_counts` of the same designs. The paper counts each observer "
                  "alone, 3 r_i + 2 additions and 2 r_i + 3 multiplications, summed here over the outputs; the "
                  "control law's (TDC) B_hat^-1 (-w + v) and the observer's B_hat u (29) are m x m products.", "",
                  "| m | additions | multiplications | divisions | TDO additions | paper sum 3r_i+2 | "
                  "TDO multiplications | paper sum 2r_i+3 | TDC additions | TDC multiplications | "
                  "finiteness checks |",
                  "|---:|" + "---:|" * 10]
    single = None
    with tempfile.TemporaryDirectory(prefix="mimo-step-") as tmp:
        for m in counts:
            generation = chain_generation(m, precision)
            executable = build(generation, Path(tmp) / f"m{m}")
            last_u = float(_run([str(executable), "count", str(COUNT_STEPS)]))
            if not math.isfinite(last_u):
                raise RuntimeError(f"m = {m}: the step ends at u = {last_u!r}")
            instructions = instructions_per_step(executable, "tdc_step")
            nanoseconds = nanoseconds_per_step(executable)
            single = instructions if m == 1 else single
            ratio = f"{instructions / (m * single):.2f}" if single is not None else ""
            spec = lower(generation.design)
            cost.append(f"| {m} | {instructions:.1f} | {nanoseconds:.2f} | {ratio} | {state_bytes(spec)} |")
            print(cost[-1], flush=True)
            c = operation_counts(spec)
            operations.append(f"| {m} | {c['additions']} | {c['multiplications']} | {c['divisions']} | "
                              f"{c['tdo_additions']} | {c['paper_tdo_additions']} | {c['tdo_multiplications']} | "
                              f"{c['paper_tdo_multiplications']} | {c['tdc_additions']} | "
                              f"{c['tdc_multiplications']} | {c['finiteness_checks']} |")
    return cost + [""] + operations + [""]


if __name__ == "__main__":
    for line in mimo_step_rows():
        print(line)
