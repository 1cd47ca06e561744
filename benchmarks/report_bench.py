"""How long `iol-gen report` takes beyond the simulations it shows: the tuned paper plant, the pneumatic servo
(three controllers) and the two-link arm (MIMO).

One report per plant (toolchain.report, the analysis done once before), its wall and CPU time split by timing
the stages the report calls: the generation (design, checks, code), the closed-loop simulations (one per
controller the file defines), the Cortex-M4F compile for the code size, and the rest, the page itself
(MathML, figures, the template). The target: at most a few (TARGET_SECONDS) seconds beyond the simulations.
`report_section()` returns the markdown lines of BENCHMARKS.md's section (benchmarks/run.py).
Standalone: `python benchmarks/report_bench.py` prints the section.
"""
from __future__ import annotations

import sys
import time
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import toolchain  # noqa: E402
import toolchain.design_report as design_report  # noqa: E402

PLANT_FILES = ("third_order_tuned.yaml", "pneumatic_servo.yaml", "two_link_arm.yaml")   # SISO, 3 controllers, MIMO
STAGES = ("generate", "simulate", "cortex_m4f_size")   # functions of toolchain.design_report, timed by name
TARGET_SECONDS = 3.0
REPEATS = 3


@contextmanager
def timed_stages() -> Iterator[dict[str, float]]:
    """Wall seconds spent in each of STAGES while the block runs (the module's names wrapped, then restored)."""
    spent: dict[str, float] = defaultdict(float)
    originals = {name: getattr(design_report, name) for name in STAGES}

    def timing(name, function):
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                spent[name] += time.perf_counter() - start
        return timed
    for name, function in originals.items():
        setattr(design_report, name, timing(name, function))
    try:
        yield spent
    finally:
        for name, function in originals.items():
            setattr(design_report, name, function)


def one_report(plant, analysis) -> tuple[float, float, dict[str, float], int]:
    """(wall, CPU, seconds per stage, simulated runs) of one report of plant."""
    with timed_stages() as spent:
        wall, cpu = time.perf_counter(), time.process_time()
        page = toolchain.report(plant, analysis=analysis)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return wall, cpu, dict(spent), len(design_report.controllers(page.plant)) if "simulation" in page.sections else 0


def report_section(repeats: int = REPEATS) -> list[str]:
    lines = ["## Design report: `iol-gen report`, beyond the simulations it shows", "",
             "`benchmarks/report_bench.py`: `toolchain.report` of each plant (the analysis done before, not "
             f"counted), the fastest of {repeats} runs by wall time, one process; the stages timed where the "
             "report calls them: the generation (design, checks, code), the closed-loop simulations (one per "
             "controller the file defines), the Cortex-M4F compile for the code size; the page is the rest "
             "(MathML, figures, template). Beyond: the report's wall time less its simulations. "
             f"Target: at most {TARGET_SECONDS:.0f} s beyond.", "",
             "| plant | runs | total [s] | CPU [s] | generation [s] | simulations [s] | M4F compile [s] | "
             "page [s] | beyond the simulations [s] | total / simulations | target |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for name in PLANT_FILES:
        plant = toolchain.load_plant(ROOT / "plants" / name)
        analysis = toolchain.analyze(plant)
        wall, cpu, spent, runs = min((one_report(plant, analysis) for _ in range(repeats)), key=lambda run: run[0])
        simulations = spent.get("simulate", 0.0)
        page = wall - sum(spent.values())
        beyond = wall - simulations
        verdict = "within" if beyond <= TARGET_SECONDS else "OVER"
        lines.append(f"| {name} | {runs} | {wall:.2f} | {cpu:.2f} | {spent.get('generate', 0.0):.2f} | "
                     f"{simulations:.2f} | {spent.get('cortex_m4f_size', 0.0):.2f} | {page:.2f} | {beyond:.2f} | "
                     f"{wall / simulations:.1f} | {verdict} {TARGET_SECONDS:.0f} s |")
        print(lines[-1], flush=True)
    return lines + [""]


if __name__ == "__main__":
    print("\n".join(report_section()))
