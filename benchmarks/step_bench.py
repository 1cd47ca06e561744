"""Step cost of the generated C: against a hand-written step and CasADi's generated code of the
same law, operation counts against the paper's, Cortex-M4F sizes, and the cost against r.

Every *_rows function returns markdown lines for BENCHMARKS.md. The steps run in one harness
(benchmarks/step/harness.c), built with the same compiler and flags, on the same inputs:
  generated  iol-gen's NAME.c (with its non-finite guard)
  hand       benchmarks/step/hand.c: the equations of docs/algorithm.md with two ring buffers, no guard
  hand+guard the same with -DHAND_GUARD: the generated step's handling of non-finite values
  casadi     the same law as a casadi.Function (delay lines shifted each sample), emitted by
             casadi.CodeGenerator; the harness swaps two state vectors, nothing is copied
Instructions per step: callgrind's count inside the step function (--toggle-collect: the
function and what it calls, not the harness loop), over COUNT_STEPS steps. Nanoseconds per
step: the best of TIME_PROCESSES x TIME_REPEATS runs of TIME_STEPS steps, including the call
from the loop.
"""
from __future__ import annotations

import dataclasses
import io
import math
import os
import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca

from toolchain.analysis import analyze
from toolchain.c_flags import CORTEX_M4F_FLAGS, STRICT_FLAGS
from toolchain.design import Design
from toolchain.firmware import firmware_plants
from toolchain.lower import lower, operation_counts
from toolchain.output import write_file
from toolchain.pipeline import design_for, generate, load_and_analyze
from toolchain.render import render
from toolchain.spec import parse_plant

ROOT = Path(__file__).resolve().parent.parent
STEP_SOURCES = Path(__file__).resolve().parent / "step"
PAPER_PLANT = ROOT / "plants" / "third_order.yaml"
CC = "gcc"
BENCH_FLAGS = ["-std=c99", "-O2", "-ffp-contract=off"]    # the same for every step
COUNT_STEPS = 100_000
TIME_STEPS = 200_000
TIME_REPEATS = 50
TIME_PROCESSES = 3               # the best of this many runs of the harness (a busy machine)
TARGET_RATIO = 1.10               # generated <= 1.10 x the hand-written step with the same non-finite guard
                                 # (the guard stays: a NaN must not corrupt the state; hand+guard is the floor)
# relative difference of the last u after COUNT_STEPS steps: the steps compute the same law
# (they differ in how (29) is grouped; measured about 1e-15 in double, 1e-6 in float)
AGREEMENT = {"double": 1e-9, "float": 1e-4}
IMPLEMENTATIONS = ("generated", "hand", "hand+guard", "casadi")
FUNCTIONS = {"generated": "tdc_step", "hand": "hand_step", "hand+guard": "hand_step",
             "casadi": "casadi_law"}


@dataclass(frozen=True)
class StepCost:
    """One implementation's cost per step, and its last output (to check they agree)."""
    implementation: str
    instructions: float           # per step, callgrind
    nanoseconds: float            # per step, wall clock
    last_u: float


# ---------------------------------------------------------------- designs

def paper_design(precision: str = "double") -> Design:
    """Lee and Chang's design for the third-order plant (r = 2, L = 10 samples, L* = 1)."""
    plant, analysis = load_and_analyze(PAPER_PLANT)
    return dataclasses.replace(design_for(plant, analysis, force=True), precision=precision)


def chain_design(r: int, precision: str = "double") -> Design:
    """y^(r) = 2 u as an r-state chain, b_hat = 2 (not 1, which the compiler would fold away),
    the paper's timing (Ts = 1 ms, L = 10 ms, L* = 1 ms), reference poles -2, -3, ... and
    observer poles -50, -60, ..."""
    states = [f"x{i}" for i in range(1, r + 1)]
    text = (f"name: chain{r}\nstates: [{', '.join(states)}]\ninputs: [u]\noutputs: [y]\n"
            f"f: [{', '.join(states[1:] + ['0'])}]\ng: [{', '.join(['0'] * (r - 1) + ['2'])}]\n"
            f"h: [x1]\ndesign:\n  sample_time: 0.001\n"
            f"  reference_model: {{poles: {[-2 - i for i in range(r)]}}}\n"
            f"  tdc: {{b_hat: 2, delay: 0.01}}\n"
            f"  tdo: {{poles: {[-50 - 10 * i for i in range(r)]}, alpha: 0.8, delay: 0.001}}\n"
            f"  precision: {precision}\n")
    plant = parse_plant(text, f"chain{r}.yaml")
    return design_for(plant, analyze(plant), force=True)


# ---------------------------------------------------------------- the steps

def casadi_law(design: Design) -> ca.Function:
    """The law of docs/algorithm.md as casadi_law(state, y, r) -> (u, next_state), state = (zhat, u_{k-1} ...
    u_{k-N}, w_{k-1} ... w_{k-N}), the delay lines shifted by one each sample. No guard."""
    r_deg, d, ds = design.relative_degree, design.tdc_delay_samples, design.tdo_delay_samples
    n = max(d, ds)
    zhat, u_past, w_past = ca.SX.sym("zhat", r_deg), ca.SX.sym("u_past", n), ca.SX.sym("w_past", n)
    y, r = ca.SX.sym("y"), ca.SX.sym("r")
    b_hat = design.b_hat
    e = zhat[0] - y
    model = sum(a * zhat[i] for i, a in enumerate(design.reference_coefficients))
    u = u_past[d - 1] + (1.0 / b_hat) * (-w_past[d - 1] + model + design.reference_gain * r)
    w = design.alpha * (w_past[ds - 1] - b_hat * u_past[ds - 1] + b_hat * u) + design.tdo_gains[-1] * e
    zhat_next = [zhat[i] + design.sample_time * (zhat[i + 1] + design.tdo_gains[i] * e)
                 for i in range(r_deg - 1)]
    zhat_next.append(zhat[r_deg - 1] + design.sample_time * w)
    state = ca.vertcat(zhat, u_past, w_past)
    next_state = ca.vertcat(*zhat_next, u, u_past[:n - 1], w, w_past[:n - 1])
    return ca.Function("casadi_law", [state, y, r], [u, next_state])


def _hand_design_header(design: Design) -> str:
    suffix = "f" if design.precision == "float" else ""

    def literal(value: float) -> str:
        return f"({float(value)!r}{suffix})"

    def array(values) -> str:
        return "{" + ", ".join(literal(v) for v in values) + "}"
    return "\n".join([
        "/* Written by benchmarks/step_bench.py. */",
        f"typedef {design.precision} hand_real_t;",
        f"#define HAND_R {design.relative_degree}u",
        f"#define HAND_D {design.tdc_delay_samples}u",
        f"#define HAND_DS {design.tdo_delay_samples}u",
        f"#define HAND_N {max(design.tdc_delay_samples, design.tdo_delay_samples)}u",
        f"#define HAND_TS {literal(design.sample_time)}",
        f"#define HAND_B_HAT {literal(design.b_hat)}",
        f"#define HAND_B_M {literal(design.reference_gain)}",
        f"#define HAND_ALPHA {literal(design.alpha)}",
        f"#define HAND_A_M {array(design.reference_coefficients)}",
        f"#define HAND_K {array(design.tdo_gains)}", ""])


def build(design: Design, implementation: str, folder: Path) -> Path:
    """The harness executable for one implementation of `design`, built in `folder`."""
    if design.input_limits is not None:
        raise ValueError("the hand-written and CasADi steps have no input limits")
    folder.mkdir(parents=True, exist_ok=True)
    defines = [f"-DREAL={design.precision}"]
    if implementation == "generated":
        for name, text in render(lower(dataclasses.replace(design, name="tdc"))).items():
            (folder / name).write_text(text)
        step_source = folder / "tdc.c"
        defines.append("-DSTEP_GENERATED")
    elif implementation in ("hand", "hand+guard"):
        (folder / "hand_design.h").write_text(_hand_design_header(design))
        step_source = STEP_SOURCES / "hand.c"
        defines += ["-DSTEP_HAND", f"-I{STEP_SOURCES}"]
        if implementation == "hand+guard":
            defines.append("-DHAND_GUARD")
    elif implementation == "casadi":
        law = casadi_law(design)
        generator = ca.CodeGenerator("casadi_law.c", {"with_header": True,
                                                      "casadi_real": design.precision})
        generator.add(law)
        generator.generate(f"{folder}/")
        step_source = folder / "casadi_law.c"
        defines += ["-DSTEP_CASADI", f"-DLAW_STATE_SIZE={law.size1_in(0)}",
                    f"-DLAW_SZ_ARG={law.sz_arg()}", f"-DLAW_SZ_RES={law.sz_res()}",
                    f"-DLAW_SZ_IW={law.sz_iw()}", f"-DLAW_SZ_W={law.sz_w()}"]
    else:
        raise ValueError(f"unknown implementation {implementation!r}")
    objects = []
    for source in (step_source, STEP_SOURCES / "harness.c"):
        obj = folder / f"{source.stem}.o"
        _run([CC, *BENCH_FLAGS, *defines, f"-I{folder}", "-c", str(source), "-o", str(obj)])
        objects.append(str(obj))
    executable = folder / "harness"
    _run([CC, *objects, "-o", str(executable)])
    return executable


def instructions_per_step(executable: Path, function: str, steps: int = COUNT_STEPS) -> float:
    """Instructions executed inside `function` (and its callees), per call, under callgrind."""
    out = executable.parent / "callgrind.out"
    _run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}",
          f"--toggle-collect={function}", str(executable), "count", str(steps)])
    summary = re.search(r"^summary:\s*(\d+)", out.read_text(), re.M)
    if summary is None:
        raise RuntimeError(f"no summary line in {out}")
    return int(summary.group(1)) / steps


def nanoseconds_per_step(executable: Path) -> float:
    """The best wall time per step over TIME_PROCESSES x TIME_REPEATS runs of TIME_STEPS."""
    return min(float(_run([str(executable), "time", str(TIME_STEPS), str(TIME_REPEATS)]))
               for _ in range(TIME_PROCESSES))


def step_costs(design: Design, folder: Path) -> dict[str, StepCost]:
    """Cost per step of every implementation of `design`; they must agree on u."""
    costs = {}
    for implementation in IMPLEMENTATIONS:
        executable = build(design, implementation, folder / implementation.replace("+", "_"))
        last_u = float(_run([str(executable), "count", str(COUNT_STEPS)]))
        costs[implementation] = StepCost(
            implementation, instructions_per_step(executable, FUNCTIONS[implementation]),
            nanoseconds_per_step(executable), last_u)
    reference = costs["hand"].last_u
    for cost in costs.values():
        if not math.isfinite(cost.last_u) or \
                abs(cost.last_u - reference) > AGREEMENT[design.precision] * max(1.0, abs(reference)):
            raise RuntimeError(f"{cost.implementation} ends at u = {cost.last_u!r}, "
                               f"the hand-written step at {reference!r}: not the same law")
    return costs


# ---------------------------------------------------------------- the markdown sections

def step_cost_rows(precisions: tuple[str, ...] = ("double", "float")) -> list[str]:
    """The generated, hand-written and CasADi steps of the paper's design, per precision."""
    rows = ["## Step cost: the paper's design (r = 2, L = 10 samples, L* = 1 sample)", "",
            f"`benchmarks/step_bench.py`: x86-64, `{CC} {' '.join(BENCH_FLAGS)}` for every step; "
            f"instructions inside the step function under callgrind ({COUNT_STEPS} steps), "
            f"ns per step including the call (best of {TIME_PROCESSES * TIME_REPEATS} runs of "
            f"{TIME_STEPS} steps). "
            "hand: `benchmarks/step/hand.c` (the equations of docs/algorithm.md, ring buffers, no guard); "
            "casadi: the same law as a `casadi.Function`, delay lines shifted each sample, "
            "emitted by `casadi.CodeGenerator`; hand+guard: hand.c with `-DHAND_GUARD`, the "
            "generated step's handling of non-finite values (y, r and every new value checked; "
            "the sample is dropped), which the other two do not have.", "",
            "| precision | step | instructions/step | ns/step | instructions / hand's |",
            "|---|---|---:|---:|---:|"]
    with tempfile.TemporaryDirectory(prefix="step-bench-") as tmp:
        for precision in precisions:
            costs = step_costs(paper_design(precision), Path(tmp) / precision)
            hand = costs["hand"].instructions
            for implementation in IMPLEMENTATIONS:
                cost = costs[implementation]
                rows.append(f"| {precision} | {implementation} | {cost.instructions:.1f} | "
                            f"{cost.nanoseconds:.2f} | {cost.instructions / hand:.2f} |")
                print(rows[-1], flush=True)
            ratio = costs["generated"].instructions / costs["hand+guard"].instructions
            verdict = "meets" if ratio <= TARGET_RATIO else "misses"
            rows.append(f"| {precision} | target | | | generated {ratio:.2f} x hand+guard: {verdict} "
                        f"<= {TARGET_RATIO:.2f} ({costs['generated'].instructions / hand:.2f} x hand, "
                        f"which has no guard) |")
    return rows + [""]


def operation_count_rows(degrees: tuple[int, ...] = (2, 3, 4)) -> list[str]:
    """The generated step's floating-point operations against the paper's count (Sec. 3.1)."""
    rows = ["## Operations per step against the paper's (3r+2) additions, (2r+3) multiplications", "",
            "`toolchain.lower.operation_counts` on y^(r) = u chains with the paper's timing. "
            "The paper counts the observer (TDO) alone; the control law (TDC) is beside it. "
            "The generated step also has the finiteness checks (one subtraction and one "
            "comparison each) and the ring index arithmetic.", "",
            "| r | TDO additions | paper 3r+2 | TDO multiplications | paper 2r+3 | "
            "TDC additions | TDC multiplications | finiteness checks |",
            "|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in degrees:
        counts = operation_counts(lower(chain_design(r)))
        rows.append(f"| {r} | {counts['tdo_additions']} | {3 * r + 2} | "
                    f"{counts['tdo_multiplications']} | {2 * r + 3} | {counts['tdc_additions']} | "
                    f"{counts['tdc_multiplications']} | {counts['finiteness_checks']} |")
    return rows + [""]


def firmware_size_rows() -> list[str]:
    """Section sizes of every plant's float step for a Cortex-M4F (arm-none-eabi-size)."""
    rows = ["## Cortex-M4F code size (float)", "",
            f"`arm-none-eabi-gcc {' '.join(CORTEX_M4F_FLAGS + STRICT_FLAGS)} -c NAME.c`, "
            "then `arm-none-eabi-size`: the whole object (NAME_init, NAME_init_at, NAME_step).", "",
            "| plant | r | text [bytes] | data [bytes] | bss [bytes] |", "|---|---:|---:|---:|---:|"]
    if shutil.which("arm-none-eabi-gcc") is None:
        return rows + ["", "(arm-none-eabi-gcc not installed: not measured)", ""]
    with tempfile.TemporaryDirectory(prefix="m4f-size-") as tmp:
        for path in firmware_plants(ROOT / "plants"):
            plant, analysis = load_and_analyze(path.relative_to(ROOT) if path.is_relative_to(ROOT)
                                               else path)
            plant = dataclasses.replace(plant, design=dataclasses.replace(plant.design,
                                                                          precision="float"))
            generation = generate(plant, analysis, force=True)
            folder = Path(tmp) / plant.name
            folder.mkdir()
            for name, text in generation.files.items():
                (folder / name).write_text(text)
            obj = folder / f"{plant.name}.o"
            _run(["arm-none-eabi-gcc", *CORTEX_M4F_FLAGS, *STRICT_FLAGS, "-c",
                  str(folder / f"{plant.name}.c"), "-o", str(obj)])
            text_size, data, bss = _run(["arm-none-eabi-size", str(obj)]).splitlines()[1].split()[:3]
            degree = generation.design.relative_degree           # a tuple (r_1, ..., r_m) for a MIMO plant
            degree_text = ", ".join(map(str, degree)) if isinstance(degree, tuple) else str(degree)
            rows.append(f"| {plant.name} | {degree_text} | {text_size} | "
                        f"{data} | {bss} |")
    return rows + [""]


def relative_degree_rows(plot_path: Path, degrees: tuple[int, ...] = (1, 2, 3, 4),
                         markdown_dir: Path = ROOT) -> list[str]:
    """Instructions per step against r for every implementation (double), a table and a PNG
    (linked relative to `markdown_dir`, where BENCHMARKS.md is)."""
    rows = ["## Step cost against the relative degree (double)", "",
            "y^(r) = 2 u chains, b_hat = 2, Ts = 1 ms, L = 10 samples, L* = 1 sample; "
            "instructions per step under callgrind, as above.", "",
            "| r | " + " | ".join(IMPLEMENTATIONS) + " | generated / hand | generated / hand+guard |",
            "|---:|" + "---:|" * (len(IMPLEMENTATIONS) + 2)]
    measured = {implementation: [] for implementation in IMPLEMENTATIONS}
    with tempfile.TemporaryDirectory(prefix="step-degree-") as tmp:
        for r in degrees:
            costs = step_costs(chain_design(r), Path(tmp) / f"r{r}")
            for implementation in IMPLEMENTATIONS:
                measured[implementation].append(costs[implementation].instructions)
            generated = costs["generated"].instructions
            rows.append(f"| {r} | " + " | ".join(f"{costs[i].instructions:.1f}" for i in IMPLEMENTATIONS)
                        + f" | {generated / costs['hand'].instructions:.2f} | "
                          f"{generated / costs['hand+guard'].instructions:.2f} |")
            print(rows[-1], flush=True)
    _plot(plot_path, degrees, measured)
    link = Path(os.path.relpath(plot_path, markdown_dir)).as_posix()
    return rows + ["", f"![step cost against r]({link})", ""]


def _plot(path: Path, degrees: tuple[int, ...], measured: dict[str, list[float]]) -> None:
    """Instructions per step against r, one line per implementation (written atomically)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(5.5, 3.6))
    for implementation, marker in zip(IMPLEMENTATIONS, "osd^"):
        axes.plot(degrees, measured[implementation], marker=marker, label=implementation)
    axes.set_xlabel("relative degree r")
    axes.set_ylabel("instructions per step (x86-64, callgrind)")
    axes.set_xticks(list(degrees))
    axes.set_ylim(bottom=0)
    axes.grid(True, alpha=0.3)
    axes.legend()
    figure.tight_layout()
    image = io.BytesIO()
    figure.savefig(image, format="png", dpi=120, metadata={"Software": None})
    plt.close(figure)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_file(image.getvalue(), path)


def _run(command: list[str]) -> str:
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed:\n{result.stdout}{result.stderr}")
    return result.stdout


if __name__ == "__main__":
    for line in [*step_cost_rows(), *operation_count_rows(), *firmware_size_rows(),
                 *relative_degree_rows(ROOT / "benchmarks" / "step_cost.png")]:
        print(line)
