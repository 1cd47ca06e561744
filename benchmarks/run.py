"""`make bench`: run every benchmark and write BENCHMARKS.md (with the machine it ran on)."""
from __future__ import annotations

import argparse
import os
import platform
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from analysis_chain import iol_gen_seconds, plain_sympy_with_timeout  # noqa: E402
from bounded_work import bounded_work_section  # noqa: E402
from dense_analysis import dense_analysis_section  # noqa: E402
from design_check import design_check_section  # noqa: E402
from fastloop_bench import fastloop_section  # noqa: E402
from mimo_step_bench import mimo_step_rows  # noqa: E402
from toolchain.output import write_file  # noqa: E402
from step_bench import (firmware_size_rows, operation_count_rows, relative_degree_rows,  # noqa: E402
                        step_cost_rows)
from report_bench import report_section  # noqa: E402
from sweep_bench import sweep_section  # noqa: E402
from three_link_arm import three_link_section  # noqa: E402
from tune_bench import tune_section  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, {platform.system()} {platform.machine()}"


def analysis_section(sizes: range, plain_timeout: float) -> list[str]:
    rows = ["## Symbolic analysis: n-state chains (relative degree n)", "",
            "Reading, analysing and printing the JSON report (`benchmarks/analysis_chain.py`), against the plain "
            f"SymPy loop of iterated `diff` (stopped after {plain_timeout:.0f} s).", "",
            "| states | iol-gen [s] | plain SymPy [s] | ratio |", "|---:|---:|---:|---:|"]
    for n in sizes:
        ours, degree = iol_gen_seconds(n)
        assert degree == n, f"chain {n}: relative degree {degree}"
        plain = plain_sympy_with_timeout(n, plain_timeout)
        plain_text = f"{plain:.3f}" if plain is not None else f"> {plain_timeout:.0f}"
        ratio = f"{ours / plain:.4f}" if plain is not None else f"< {ours / plain_timeout:.5f}"
        rows.append(f"| {n} | {ours:.4f} | {plain_text} | {ratio} |")
        print(rows[-1], flush=True)
    return rows + [""]


def _simulate_section() -> list[str]:
    from simulate_bench import simulate_section
    return simulate_section()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--plain-timeout", type=float, default=60.0, help="seconds allowed to plain SymPy per size")
    parser.add_argument("--output", type=Path, default=ROOT / "BENCHMARKS.md")
    args = parser.parse_args()
    lines = ["# Benchmarks", "", f"Written by `make bench` on: {machine()}.", ""]
    sections = [
        ("step cost", lambda: step_cost_rows() + operation_count_rows() + firmware_size_rows()
         + relative_degree_rows(ROOT / "benchmarks" / "step_cost.png")),
        ("MIMO step cost", mimo_step_rows),
        ("simulation rate", lambda: _simulate_section()),
        ("compiled loop", fastloop_section),
        ("sweeps", sweep_section),
        ("symbolic analysis", lambda: analysis_section(range(2, 13), args.plain_timeout)),
        ("dense analysis", dense_analysis_section),
        ("MIMO analysis", three_link_section),
        ("bounded work", bounded_work_section),
        ("design check", design_check_section),
        ("tuning", tune_section),
        ("design report", report_section),
    ]
    for title, section in sections:
        print(f"== {title}", flush=True)
        lines += section() + [""]
    write_file("\n".join(lines), args.output)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
