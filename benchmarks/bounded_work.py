"""Bounded work: the inputs that fuzzing found slow or unbounded, timed as they are handled now.

Each case is read (and analysed, or designed) once in this process; the table gives the wall time and
the outcome (the key of the error, or what the analysis found). Run alone: python benchmarks/bounded_work.py
"""
from __future__ import annotations

import time
from pathlib import Path

import yaml

from toolchain.analysis import AnalysisLimits, analysis_json, analyze
from toolchain.errors import PlantError
from toolchain.pipeline import generate
from toolchain.spec import parse_plant

ROOT = Path(__file__).resolve().parent.parent
MINIMAL = ("name: demo\nstates: [x1, x2]\ninputs: [u]\noutputs: [y]\nf: [x2, -x1]\ng: [0, 1]\nh: [x1]\n")
READER_CASES = [          # (what it was before, expression put into g[1])
    ("4.6 s, 134 MB", "(((((2**64)**64)**64)**64)**64)*x1"),
    ("3.7 s", "sqrt((10**64)**64 + 1)"),
    ("74 s", "sqrt(((10**64)**64)**2 + 1)"),
    ("44 s", "atan2(acos(1e3), 0)*x1"),
    ("48 s", "tan(atan2(acos(2), 0))*x1"),
]


def chain(n: int, h: str, operating_point: str = "{x1: 0.5}", f_last: str = "-x1") -> str:
    """x_i' = x_{i+1}, x_n' = f_last + u, output h."""
    states = [f"x{i}" for i in range(1, n + 1)]
    f = [f"x{i + 1}" for i in range(1, n)] + [f_last]
    return (f"name: chain\nstates: [{', '.join(states)}]\ninputs: [u]\noutputs: [y]\n"
            f"f: [{', '.join(f)}]\ng: [{', '.join(['0'] * (n - 1) + ['1'])}]\nh: ['{h}']\n"
            f"operating_point: {operating_point}\n")


ANALYSIS_CASES = [        # (what it was before, plant text)
    ("110 s", "h = (x1 + x2 + 1)**64, 3 states", chain(3, "(x1 + x2 + 1)**64")),
    ("crash (OverflowError)", "h = exp(exp(exp(exp(exp(exp(x1)))))), 3 states", chain(3, "exp(" * 6 + "x1" + ")" * 6)),
    ("120 s (time limit)", "h = exp(...(x1/1000)...), 20 levels, 3 states", chain(3, "exp(" * 20 + "x1/1000" + ")" * 20)),
    ("10 s", "zero dynamics eta2' = -2 sinh(1) + pi**64/2**64",
     "name: zd\nstates: [x1, x2, x3]\ninputs: [u]\noutputs: [y]\nf: [2, x1, '(atan2(1, x1))**64']\n"
     "g: ['1', '0', sinh(1)]\nh: [x1]\n"),
    ("over 120 s", "zero dynamics eta2' = pi**64/2**64 - pi log(2)/m",
     "name: zd\nstates: [x1, x2, x3]\ninputs: [u]\noutputs: [y]\nf: [pi, x1, '(atan2(1, x1))**64']\n"
     "g: [m, '0', log(2)]\nh: [x1]\nparameters: {m: 0.5}\n"),
]
PRINTED = chain(3, "(x1 + x2 + 1)**64", "{x1: 0.5, x2: 0.25, x3: 0.125}", f_last="-x1 + x2**64*x3**63")
LIMITED = chain(160, "sin(x1)*x2", "{}", f_last="-sin(x1)*cos(x2)*exp(x3)")     # about 10 s without the limit
DELAYS = [(50, 50), (100, 100), (250, 1), (1, 250), (250, 250)]


def _timed(job) -> tuple[float, str]:
    start = time.perf_counter()
    try:
        outcome = job()
    except PlantError as err:
        outcome = f"refused at `{err.key}`"
    return time.perf_counter() - start, outcome


def input_rows() -> list[str]:
    rows = ["## Bounded work: inputs fuzzing found slow", "",
            "`benchmarks/bounded_work.py`: each input read (and analysed, or designed) once; wall time now, "
            "and before the fix where fuzzing found it.", "",
            "| input | before | now [s] | outcome |", "|---|---|---:|---|"]
    for before, expression in READER_CASES:
        text = MINIMAL.replace("g: [0, 1]", f"g: [0, '{expression}']")
        seconds, outcome = _timed(lambda: (parse_plant(text, "bench.yaml"), "read")[1])
        rows.append(f"| g = `{expression}` | {before} | {seconds:.4f} | {outcome} |")
    names = MINIMAL + "parameters: {" + ", ".join(f"p{i}: {i}" for i in range(68_000)) + "}\n"
    seconds, outcome = _timed(lambda: (parse_plant(names, "bench.yaml"), "read")[1])
    rows.append(f"| 68,000 parameters ({len(names) / 2**20:.2f} MiB) | 39 s | {seconds:.2f} | {outcome} |")
    for before, label, text in ANALYSIS_CASES:
        def job(text=text) -> str:
            analysis = analyze(parse_plant(text, "bench.yaml"))
            return f"r = {analysis.relative_degree}, well defined: {analysis.well_defined}"
        seconds, outcome = _timed(job)
        rows.append(f"| {label} | {before} | {seconds:.2f} | {outcome} |")
    analysis = analyze(parse_plant(PRINTED, "bench.yaml"))
    seconds, outcome = _timed(lambda: (analysis_json(analysis), "printed")[1])
    rows.append(f"| the analysis of h = (x1 + x2 + 1)**64, f3 = -x1 + x2**64 x3**63 printed as JSON | 16 s | "
                f"{seconds:.2f} | {outcome} |")
    seconds, outcome = _timed(lambda: analyze(parse_plant(LIMITED, "bench.yaml"), AnalysisLimits(max_seconds=1.0)))
    rows.append(f"| a 160-state chain under --max-seconds 1 (read and analysed until the limit) | about 10 s "
                f"without the limit | {seconds:.2f} | {outcome} |")
    return rows + [""]


def design_rows() -> list[str]:
    """The design checks (stable b/b_hat intervals: about 1300 eigenvalue problems of size 2r + max(d, ds))."""
    data = yaml.safe_load((ROOT / "plants" / "third_order.yaml").read_text())
    ts = data["design"]["sample_time"]
    rows = ["Design checks of the paper's third-order plant against the delays (the loop matrix has "
            "2r + max(d, ds) states; at most 250 samples are accepted):", "",
            "| d | ds | design and generation [s] |", "|---:|---:|---:|"]
    for d, ds in DELAYS:
        data["design"]["tdc"]["delay"], data["design"]["tdo"]["delay"] = d * ts, ds * ts
        plant = parse_plant(yaml.safe_dump(data, sort_keys=False), "bench.yaml")
        analysis = analyze(plant)
        seconds, _ = _timed(lambda: generate(plant, analysis, force=True))
        rows.append(f"| {d} | {ds} | {seconds:.1f} |")
        print(rows[-1], flush=True)
    return rows + [""]


def bounded_work_section() -> list[str]:
    return input_rows() + design_rows()


if __name__ == "__main__":
    print("\n".join(bounded_work_section()))
