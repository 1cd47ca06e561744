"""The `iol-gen` command line: a thin layer over the Python API (toolchain.api)."""
from __future__ import annotations

import argparse
import math
import shlex
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Sequence

from . import __version__, api
from .analysis import AnalysisLimits
from .analysis_report import analysis_text
from .dag import DOUBLE_MIN
from .design import Design, format_checks
from .errors import QUOTE_CHARS, OutputError, PlantError, quoted, shown, shown_path
from .expr import Limits
from .firmware import check_package, firmware_plants, package
from .freshness import FolderCheck
from .lower import PRECISIONS
from .mimo.analysis_report import mimo_analysis_text
from .mimo.design import format_mimo_checks
from .mimo.simulation import mimo_simulation_lines, plot_mimo_result, write_mimo_csv
from .output import check_not_input
from .pipeline import Generation
from .simulation import CONTROLLERS, MAX_STEPS, plot_result, write_csv
from .spec import MAX_NOISE_AMPLITUDE, input_files, underflows
from .sweeps import MAX_SWEEP_STEPS, MAX_WORKERS, parse_range, plot_sweep, scheduler_address, sweep_text
from .terminal import EscapingStream, WriteFailed, json_text
from .tuning import read_source, tune, tune_pid, tuning_text, write_tuned
from .verification import verification_text

PROGRESS_AFTER_SECONDS = 2.0     # a run that takes longer reports its progress on stderr
MAX_SECONDS = 1e6                # the largest --max-seconds (about 11 days; 0 is no limit at all)

DESCRIPTION = """\
iol-gen: input/output linearization by time delay control (TDC) with a time delay observer (TDO).

A plant x' = f(x) + g(x) u, y = h(x) is written in a YAML file (every key: docs/plant-format.md;
the documentation starts at docs/index.md). iol-gen computes its Lie derivatives, relative degree,
normal form and zero dynamics, designs the TDC + TDO law of Lee and Chang, checks it, and emits
standalone C and Python controllers.
"""

EPILOG = """\
examples:
  iol-gen plants/third_order.yaml            analyse, check and generate into generated/third_order/
  iol-gen generate plants/third_order.yaml -o build/ctrl
                                             the same files written elsewhere
  iol-gen analyze plants/third_order.yaml    the normal form and zero dynamics, as equations
  iol-gen analyze plants/third_order.yaml --json
                                             the same as one JSON object (the contract's keys)
  iol-gen simulate plants/third_order.yaml --plot run.png
                                             the closed loop (TDC + TDO) against the reference model
  iol-gen simulate plants/third_order.yaml --controller numdiff --noise 0.01 --json
  iol-gen verify plants/third_order.yaml     the generated C and Python against the CasADi reference
  iol-gen report plants/third_order.yaml -o third_order.html
                                             the design report: one self-contained HTML page to review
  iol-gen firmware                           firmware/NAME/ for every plants/*.yaml with a design block

exit codes: 0 success (also when the relative degree is not well defined, or a simulated loop
              diverges: those are results),
            1 verify: the generated code does not match the reference law; generate --check and
              firmware --check: the folder is not what would be written (what differs is printed),
            2 a problem with the plant file, the command line, an output path or the C compiler
              (one line names file, line and key),
            3 an internal error (a bug: please report it with the plant file),
            130, 143 interrupted (Ctrl-C, SIGTERM; temporary files are removed),
            141 the output pipe was closed by its reader (iol-gen ... | head): the run stops quietly
"""


CHECK_HELP = ("write nothing; exit 0 when the folder holds exactly what {what} (code byte for byte, "
              "summary.json's figures to 8 significant digits: docs/guarantees.md), 1 listing what differs "
              "(missing, out of date, edited by hand) with a unified diff and the command that updates it")


def _add_limits(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("bounds on the work (raise them for very large plants)")
    group.add_argument("--max-expression-chars", type=_count, default=Limits.max_chars, metavar="N",
                       help="characters in one expression (default %(default)s)")
    group.add_argument("--max-expression-nodes", type=_count, default=Limits.max_nodes, metavar="N",
                       help="syntax nodes in one expression (default %(default)s)")
    group.add_argument("--max-exponent", type=_count, default=Limits.max_exponent, metavar="N",
                       help="largest numeric exponent, |p| in x**p (default %(default)s)")
    group.add_argument("--max-nodes", type=_count, default=AnalysisLimits.max_nodes, metavar="N",
                       help="nodes of the Lie-derivative graph (default %(default)s)")
    group.add_argument("--max-seconds", type=_seconds, default=AnalysisLimits.max_seconds, metavar="S",
                       help=f"wall time of the symbolic analysis, 0 for none, at most {MAX_SECONDS:g} "
                            f"(default %(default)s)")
    group.add_argument("--max-symbolic-nodes", type=_count, default=AnalysisLimits.max_symbolic_nodes, metavar="N",
                       help="expression nodes the symbolic zero-dynamics equations may write; past them (or past "
                            "--max-seconds) they are reported as not found, the rest of the report stands "
                            "(default %(default)s)")


def _add_steps(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--max-steps", type=_count, default=MAX_STEPS, metavar="N",
                        help="integration steps of the closed-loop run: samples x simulation.substeps with rk4, "
                             "samples with cvodes; the trajectory is kept, so this bounds the memory too "
                             "(default %(default)s)")


def _add_sweep_steps(parser: argparse.ArgumentParser, sweep: str) -> None:
    parser.add_argument("--max-sweep-steps", type=_count, default=MAX_SWEEP_STEPS, metavar="N",
                        help=f"integration steps of {sweep}: runs x samples x simulation.substeps "
                             "(default %(default)s)")


class _Parser(argparse.ArgumentParser):
    """argparse's parser, whose usage errors quote an argument of more than QUOTE_CHARS characters short, as
    errors.quoted does (argparse quotes it whole: `invalid choice: 'xxx...'`, `unrecognized arguments: ...`)."""

    def parse_known_args(self, args=None, namespace=None):
        self.arguments = list(sys.argv[1:] if args is None else args)
        return super().parse_known_args(self.arguments, namespace)

    def error(self, message: str):
        super().error(cut_arguments(message, self.arguments))


def cut_arguments(message: str, arguments: Sequence[str]) -> str:
    """`message` with each argument of more than QUOTE_CHARS characters (or the VALUE of such an --OPTION=VALUE)
    in it, as written or as its repr, cut short as errors.shown and errors.quoted cut it."""
    for argument in arguments:
        for text in (argument, argument.partition("=")[2]):
            if len(text) > QUOTE_CHARS:
                message = message.replace(repr(text), quoted(text)).replace(text, shown(text))
    return message


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="iol-gen", description=DESCRIPTION, epilog=EPILOG,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--debug", action="store_true", help="show Python tracebacks of internal errors")
    parser.add_argument("--version", action="version", version=f"iol-gen {__version__}",
                        help="print the version (from the installed package's metadata) and exit")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")

    run = commands.add_parser(
        "run", help="the main job (also: iol-gen PLANT.yaml): analyse, check, generate",
        description="Analyse the plant and print its normal form; when it has a design block, check the "
                    "design and generate C and Python into generated/NAME/ (atomically: a failed run leaves "
                    "the previous files untouched).")
    run.add_argument("plant", metavar="PLANT.yaml")
    _add_generation_options(run)
    _add_limits(run)

    gen = commands.add_parser(
        "generate", help="check the design and write NAME.h, NAME.c, NAME.py, summary.json to a folder",
        description="Design checks, then the generated controller written to DIR (replaced atomically).")
    gen.add_argument("plant", metavar="PLANT.yaml")
    gen.add_argument("-o", "--output", metavar="DIR", type=Path, required=True, help="output folder")
    gen.add_argument("--json", action="store_true", help="print the generation summary as JSON")
    gen.add_argument("--check", action="store_true", help=CHECK_HELP.format(what="would be generated"))
    _add_generation_options(gen)
    _add_limits(gen)

    analyze_cmd = commands.add_parser(
        "analyze", help="Lie derivatives, relative degree, normal form, zero dynamics",
        description="Print the relative degree, the normal form z = (h, L_f h, ...), a(x), b(x), the "
                    "internal coordinates and the zero dynamics of the plant.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="The JSON object has the keys of docs/plant-format.md; large expressions are written with "
               "shared subexpressions _t1, _t2, ... listed under \"subexpressions\".")
    analyze_cmd.add_argument("plant", metavar="PLANT.yaml")
    analyze_cmd.add_argument("--json", action="store_true", help="print one JSON object instead of equations")
    _add_limits(analyze_cmd)

    sim = commands.add_parser(
        "simulate", help="the closed loop: plant integrated by CasADi, controller sampled every sample_time",
        description="Run the closed loop over simulation.duration: the plant integrated by CasADi (CVODES, or\n"
                    "RK4 as simulation.integrator says), the controller sampled every design.sample_time with the\n"
                    "input held in between. Tracking compares y(t_k) with the reference model's y_m(t_k). A loop\n"
                    "that blows up is reported as \"diverged\": true (exit 0). A design whose checks fail is\n"
                    "simulated anyway (the failures are printed on stderr).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="controllers: tdo (TDC + TDO, the paper's method), numdiff (the same TDC fed with filtered\n"
               "  backward differences, design.numdiff.cutoff), pid (design.pid)\n"
               "--json prints the contract's keys (controller, diverged, tracking_rms, tracking_max,\n"
               "  final_output, max_abs_input, samples, settled, saturated_fraction) and implementation,\n"
               "  noise_amplitude, plant_parameters, checks_passed. settled: not diverged, and y - y_m over the\n"
               "  last tenth of the run swings by at most 1 % of the command's range. Every controller starts at\n"
               "  rest at the initial output with the initial state's steady-state input. Runs longer than a\n"
               "  few seconds report progress on stderr.\n"
               "MIMO plants: tracking_rms and tracking_max are the largest over the outputs, final_output and\n"
               "  max_abs_input lists, tracking_rms_per_output added; numdiff per output, pid: output i's PID\n"
               "  drives input i; the loop runs sample by sample (docs/mimo.md).")
    sim.add_argument("plant", metavar="PLANT.yaml")
    sim.add_argument("--controller", choices=CONTROLLERS, default="tdo", help="default %(default)s")
    sim.add_argument("--implementation", choices=("reference", "c", "python"), default="reference",
                     help="which tdo runs: the CasADi reference law (default), the generated C (compiled with "
                          "the system C compiler, loaded with ctypes) or the generated Python")
    sim.add_argument("--noise", type=_noise, metavar="A",
                     help="amplitude of the measurement noise, overriding simulation.noise.amplitude "
                          "(uniform: +-A; gaussian: sigma A)")
    sim.add_argument("--noise-seed", type=_seed, metavar="N",
                     help="seed of the measurement noise, overriding simulation.noise.seed (a sweep's worst run "
                          "names its own)")
    sim.add_argument("--plant-param", action="append", type=_assignment, default=[], metavar="NAME=VALUE",
                     help="change a parameter of the simulated plant only, the design staying as it is "
                          "(model mismatch); repeatable")
    sim.add_argument("--duration", type=_positive, metavar="S", help="override simulation.duration [s]")
    sim.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    sim.add_argument("--csv", type=Path, metavar="FILE", help="write the trajectory, one row per sample")
    sim.add_argument("--plot", type=Path, metavar="FILE.png",
                     help="plot y against y_m, the other states, u and the estimated derivatives (PNG)")
    _add_limits(sim)
    _add_steps(sim)

    ver = commands.add_parser(
        "verify", help="the generated C and Python against the CasADi reference law, sample by sample",
        description="Close the loop of the simulation block through the CasADi reference law; feed the same "
                    "measured y_k and command r_k to the generated C (compiled with $CC or gcc -std=c99 -O2 "
                    "-ffp-contract=off, loaded with ctypes) and to the generated Python; compare their u_k "
                    "with the reference's. Passes within 1e-9 of the largest |u| in double arithmetic; a float "
                    "C within 6 standard deviations of a rounding-noise model of the float step (docs/verification.md); "
                    "that tolerance over 10 % of the input range is warned of, over 50 % refuses float (exit 2). "
                    "Exit 0 when it passes, 1 when it does not.")
    ver.add_argument("plant", metavar="PLANT.yaml")
    ver.add_argument("--generated", type=Path, metavar="DIR",
                     help="verify NAME.h, NAME.c, NAME.py in DIR (e.g. generated/NAME, the checked-in copy) "
                          "instead of freshly generated files")
    ver.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    _add_limits(ver)
    _add_steps(ver)

    tun = commands.add_parser(
        "tune", help="search the design numbers the file leaves out; print the best designs, or write them",
        description="Search the design keys the plant file does not give (tdc.b_hat, tdc.delay, tdo.poles, tdo.alpha,\n"
                    "tdo.delay; every key it gives is held) for sample_time and reference_model: a grid, filtered by\n"
                    "the checks of generate (the nominal loop over the check region, the loop around the plant),\n"
                    "ranked by margin within a noise budget, the best simulated and ranked by tracking\n"
                    "(docs/tune.md). Exit 2 when no design passes, with what to relax.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n"
               "  iol-gen tune plants/third_order.yaml --free tdc --free tdo\n"
               "  iol-gen tune plants/third_order.yaml --free tdc --free tdo --write plants/third_order_tuned.yaml \\\n"
               "      --name third_order_tuned\n"
               "  iol-gen tune plants/pneumatic_servo.yaml --controller pid --free pid --json")
    tun.add_argument("plant", metavar="PLANT.yaml")
    tun.add_argument("--controller", choices=("tdo", "pid"), default="tdo",
                     help="tdo: the TDC + TDO design (default); pid: the comparison PID of simulate --controller "
                          "pid, by the ITAE of the simulated step (writes design.pid)")
    tun.add_argument("--free", action="append", default=[], metavar="KEY",
                     help="search a key the file gives: tdc, tdo, pid, or one key (tdc.b_hat, tdo.poles, "
                          "tdo.alpha, pid.kp, ...); repeatable")
    tun.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    tun.add_argument("--write", type=Path, metavar="OUT.yaml",
                     help="write the plant file with the chosen design to OUT.yaml (not the plant file itself): "
                          "comments and every other key as they were")
    tun.add_argument("--name", metavar="NAME",
                     help="with --write: the written file's name key (a tuned copy beside the original gets "
                          "its own generated/NAME/ and C prefix)")
    _add_limits(tun)
    swp = commands.add_parser(
        "sweep", help="Monte Carlo: the closed loop over sampled plant parameters, the design fixed",
        description="Run the closed loop of simulate --runs N times, each with the simulated plant's parameters drawn\n"
                    "uniformly from the --param ranges (and its own noise seed), through the compiled loop (RK4).\n"
                    "Run i's draws come from (--seed, i) only: the same numbers on any number of workers or a\n"
                    "Dask cluster. Prints the statistics of the tracking rms and the worst run, with the simulate\n"
                    "command that runs it again (docs/sweep.md).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example:\n  iol-gen sweep plants/pneumatic_servo.yaml --runs 1000 --param M=0.4:1.2 --param Ps=4e5:7e5 "
               "--plot sweep.png")
    swp.add_argument("plant", metavar="PLANT.yaml")
    swp.add_argument("--runs", type=_count, required=True, metavar="N", help="how many runs")
    swp.add_argument("--param", action="append", type=_range, default=[], metavar="NAME=LOW:HIGH",
                     help="a parameter of the simulated plant, uniform in [LOW, HIGH]; repeatable")
    swp.add_argument("--noise", type=_noise, metavar="A",
                     help="amplitude of the measurement noise, overriding simulation.noise.amplitude")
    swp.add_argument("--seed", type=_seed, default=0, metavar="S", help="seed of the draws (default %(default)s)")
    where = swp.add_mutually_exclusive_group()
    where.add_argument("--workers", type=_workers, metavar="W",
                       help=f"local processes, at most {MAX_WORKERS} (default: one per core)")
    where.add_argument("--scheduler", type=_scheduler, metavar="ADDRESS",
                       help="send the runs to the Dask distributed scheduler at ADDRESS: tcp://HOST:PORT or "
                            "tls://HOST:PORT (docs/sweep.md: the scheduler and its workers are trusted completely)")
    swp.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    swp.add_argument("--plot", type=Path, metavar="FILE.png",
                     help="plot the envelopes of y, y - y_m and u over the runs, with the worst run (PNG)")
    _add_limits(swp)
    _add_steps(swp)
    _add_sweep_steps(swp, "the whole sweep")
    rep = commands.add_parser(
        "report", help="the design report: one self-contained HTML page (equations, checks, responses, code)",
        description="Write the design report of the plant to FILE.html, in the order a reviewer reads: the plant as\n"
                    "equations, the analysis, the design and its discrete law, the checks with their figures and what\n"
                    "each covers, the simulated responses, the sweep envelope (with --sweep-runs), the generated\n"
                    "code and the provenance. A design that fails its checks is reported anyway, its failures\n"
                    "first; a plant without a design block gets the analysis. The page fetches nothing and needs no\n"
                    "script: open it in any browser, or print it to PDF (docs/report.md).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  iol-gen report plants/third_order.yaml -o third_order.html\n"
               "  iol-gen report plants/pneumatic_servo.yaml -o servo.html --sweep-runs 200 --sweep-param M=0.4:1.2")
    rep.add_argument("plant", metavar="PLANT.yaml")
    rep.add_argument("-o", "--output", metavar="FILE.html", type=Path, required=True,
                     help="the page to write (replaced atomically)")
    rep.add_argument("--sweep-runs", type=_count, metavar="N", help="show the envelope of a sweep of N runs (as iol-gen sweep)")
    rep.add_argument("--sweep-param", action="append", type=_range, default=[], metavar="NAME=LOW:HIGH",
                     help="a parameter of the sweep's simulated plant, uniform in [LOW, HIGH]; repeatable")
    rep.add_argument("--sweep-seed", type=_seed, default=0, metavar="S", help="seed of the sweep's draws (default %(default)s)")
    rep.add_argument("--sweep-noise", type=_noise, metavar="A", help="the sweep's measurement noise amplitude")
    rep.add_argument("--workers", type=_workers, metavar="W",
                     help=f"the sweep's local processes, at most {MAX_WORKERS} (default: one per core)")
    _add_limits(rep)
    _add_steps(rep)
    _add_sweep_steps(rep, "the sweep")
    fw = commands.add_parser(
        "firmware", help="per plant, a folder for a firmware project: NAME.h, NAME.c and an example main.c",
        description="For every plant file with a design block (default: plants/*.yaml), OUTDIR/NAME/ holds "
                    "NAME.h and NAME.c as `iol-gen generate` writes them, and main.c: a minimal example that "
                    "calls NAME_step once per sample, whose header comment is the integration note (call rate, "
                    "state size, units, precision, non-finite and saturation behaviour, compile flags). Every "
                    "plant is generated before anything is written; each folder is replaced atomically.")
    fw.add_argument("out_dir", nargs="?", type=Path, default=Path("firmware"), metavar="OUTDIR",
                    help="where the per-plant folders go (default: firmware)")
    fw.add_argument("--plants", nargs="+", type=Path, metavar="FILE",
                    help="plant files (default: every plants/*.yaml with a design block)")
    fw.add_argument("--precision", choices=sorted(PRECISIONS), help="override design.precision of every plant")
    fw.add_argument("--force", action="store_true",
                    help="package a design whose checks fail (the note lists the failures)")
    fw.add_argument("--check", action="store_true", help=CHECK_HELP.format(what="the run would write"))
    return parser


def _assignment(text: str) -> tuple[str, float]:
    """NAME=VALUE of --plant-param."""
    name, equals, value = text.partition("=")
    if not (equals and name.strip()):
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE with a number VALUE, got {quoted(text)}")
    return name.strip(), _number(value)


def _range(text: str):
    """NAME=LOW:HIGH of sweep --param."""
    try:
        return parse_range(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _workers(text: str) -> int:
    """W of --workers: a whole number from 1 to MAX_WORKERS."""
    value = _count(text)
    if value > MAX_WORKERS:
        raise argparse.ArgumentTypeError(f"must be a whole number from 1 to {MAX_WORKERS}, got {text[:40]!r}")
    return value


def _scheduler(text: str) -> str:
    """ADDRESS of sweep --scheduler, in its form (what answers there is checked when the sweep starts)."""
    try:
        return scheduler_address(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 0, got {text[:40]!r}")
    return value


def _noise(text: str) -> float:
    value = _number(text)
    if not 0 <= value <= MAX_NOISE_AMPLITUDE:
        raise argparse.ArgumentTypeError(f"must be a number from 0 to {MAX_NOISE_AMPLITUDE:.4g} (the noise spans "
                                         f"[-A, A], which a double must hold), got {quoted(text)}")
    return value


def _positive(text: str) -> float:
    value = _number(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {quoted(text)}")
    return value


def _seconds(text: str) -> float:
    value = _number(text)
    if not 0 <= value <= MAX_SECONDS:
        raise argparse.ArgumentTypeError(f"must be a number of seconds from 0 (no limit) to {MAX_SECONDS:g}, "
                                         f"got {quoted(text)}")
    return value


def _number(text: str) -> float:
    """A number as the plant file's number fields take it: finite, and 0 or a normal double."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {quoted(text)}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {quoted(text)}")
    if underflows(text, value) or (value and abs(value) < DOUBLE_MIN):
        raise argparse.ArgumentTypeError(f"{quoted(text)} is below the range of a double (about 2.2e-308)")
    return value


def _count(text: str) -> int:
    """A bound of the work: a whole number >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text[:40]!r}")
    return value


def _add_generation_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--templates", metavar="DIR", type=Path,
                        help="a folder of templates (controller.h.jinja, controller.c.jinja, "
                             "controller.py.jinja) that replace the built-in ones of the same name; "
                             "they render in Jinja2's sandbox (what they receive and may do: docs/templates.md)")
    parser.add_argument("--force", action="store_true",
                        help="generate even when a design check fails (the failures are still printed)")


def _limits(args: argparse.Namespace) -> tuple[Limits, AnalysisLimits]:
    return (Limits(max_chars=args.max_expression_chars, max_nodes=args.max_expression_nodes,
                   max_exponent=args.max_exponent),
            AnalysisLimits(max_nodes=args.max_nodes, max_seconds=args.max_seconds,
                           max_symbolic_nodes=args.max_symbolic_nodes))


def _load(args: argparse.Namespace):
    limits, analysis_limits = _limits(args)
    plant = api.load_plant(args.plant, limits)
    return plant, api.analyze(plant, analysis_limits)


def _check_outputs(args: argparse.Namespace, outputs: Sequence[tuple[str, Path | None]], plant=None) -> None:
    """Refuse an output that is, or is a folder holding, what the command reads: the plant file, its
    samples reference (once `plant` is read), the --templates folder."""
    inputs = [args.plant, getattr(args, "templates", None), *(input_files(plant) if plant is not None else ())]
    for option, path in outputs:
        if path is not None:
            check_not_input(path, inputs, option)


def _summary_text(generation: Generation, out_dir: Path) -> str:
    counts = generation.summary["operations_per_step"]
    mimo = generation.plant.is_mimo
    paper = ("sum (3r_i+2)", "sum (2r_i+3)") if mimo else ("(3r+2)", "(2r+3)")
    checks = format_mimo_checks(generation.design) if mimo else format_checks(generation.design)
    if not generation.design.checks.passed:
        checks += "\n  (generated anyway: --force)"
    return "\n".join([
        checks,
        f"generated {', '.join(sorted(generation.files))} in {out_dir}/",
        f"  one step: {counts['additions']} additions, {counts['multiplications']} multiplications, "
        f"{counts['divisions']} divisions (observer {counts['tdo_additions']} and {counts['tdo_multiplications']}; "
        f"the paper counts {paper[0]} = {counts['paper_tdo_additions']} and "
        f"{paper[1]} = {counts['paper_tdo_multiplications']})",
        f"  state: {generation.summary['state_bytes']} bytes ({generation.design.precision})",
        *([f"  note: {generation.start_note}"] if generation.start_note else []),
    ]) + "\n"


def _run(args: argparse.Namespace) -> int:
    plant, analysis = _load(args)
    print(_analysis_text(plant, analysis), end="")
    if plant.design is None:
        print("\n(no design block: nothing to generate)")
        return 0
    generation = api.generate(plant, analysis=analysis, templates=args.templates, force=args.force)
    out_dir = Path("generated") / plant.name
    _check_outputs(args, [("", out_dir)], plant)
    generation.write(out_dir)
    print()
    print(_summary_text(generation, out_dir), end="")
    return 0


def _generate(args: argparse.Namespace) -> int:
    if args.check:
        plant, analysis = _load(args)
        generation = api.generate(plant, analysis=analysis, templates=args.templates, force=args.force)
        update = ["iol-gen", "generate", str(args.plant), "-o", str(args.output),
                  *(["--templates", str(args.templates)] if args.templates is not None else []),
                  *(["--force"] if args.force else [])]
        try:
            check = generation.check(args.output)
        except OutputError as exc:
            raise exc.located("", "--output") from None
        return _report_checks([check], update, args.json)
    _check_outputs(args, [("--output", args.output)])
    plant, analysis = _load(args)
    _check_outputs(args, [("--output", args.output)], plant)
    generation = api.generate(plant, analysis=analysis, templates=args.templates, force=args.force)
    try:
        generation.write(args.output)
    except OutputError as exc:
        raise exc.located("", "--output") from None
    if args.json:
        print(json_text(generation.to_json(), sort_keys=True))
    else:
        print(_summary_text(generation, args.output), end="")
    return 0


def _analyze(args: argparse.Namespace) -> int:
    plant, analysis = _load(args)
    if args.json:
        print(json_text(analysis.to_json()))
    else:
        print(_analysis_text(plant, analysis), end="")
    return 0


def _analysis_text(plant, analysis) -> str:
    return mimo_analysis_text(analysis) if plant.is_mimo else analysis_text(analysis)


def _progress(label: str) -> Callable[[float], None]:
    """Progress on stderr, once a run has taken PROGRESS_AFTER_SECONDS (stdout stays the result)."""
    start = time.monotonic()

    def report(fraction: float) -> None:
        elapsed = time.monotonic() - start
        if elapsed >= PROGRESS_AFTER_SECONDS:
            print(f"iol-gen: {label}: {fraction:.0%} after {elapsed:.0f} s", file=sys.stderr, flush=True)
    return report


def _note_failed_checks(design: Design) -> None:
    if not design.checks.passed:
        print("iol-gen: note: the design fails its checks (simulated anyway):\n  - "
              + "\n  - ".join(design.checks.failures), file=sys.stderr)


def _simulate(args: argparse.Namespace) -> int:
    outputs = [("--csv", args.csv), ("--plot", args.plot)]
    _check_outputs(args, outputs)
    if args.implementation != "reference" and args.controller != "tdo":
        raise PlantError(f"--implementation {args.implementation} is a tdo controller; "
                         f"--controller {args.controller} has only its built-in one", args.plant, "--implementation")
    plant, analysis = _load(args)
    _check_outputs(args, outputs, plant)
    values = {key: value for key, value in (("duration", args.duration), ("noise_amplitude", args.noise),
                                            ("noise_seed", args.noise_seed)) if value is not None}
    result = api.simulate(plant, controller=args.controller, implementation=args.implementation,
                          plant_parameters=dict(args.plant_param), analysis=analysis, max_steps=args.max_steps,
                          progress=_progress(f"simulating {plant.name}"), **values)
    _note_failed_checks(result.design)
    writers = (write_mimo_csv, plot_mimo_result) if plant.is_mimo else (write_csv, plot_result)
    for option, path, write in (("--csv", args.csv, writers[0]), ("--plot", args.plot, writers[1])):
        if path is not None:
            try:
                write(result, path)
            except OutputError as exc:
                raise exc.located("", option) from None
    if args.json:
        print(json_text(result.to_json()))
    else:
        print(_simulation_text(result), end="")
        for path in (args.csv, args.plot):
            if path is not None:
                print(f"wrote {path}")
    return 0


def _simulation_text(result: api.Simulation) -> str:
    law = {"reference": "the CasADi reference law", "c": "the generated C", "python": "the generated Python"}
    which = f"tdo ({law[result.implementation]})" if result.controller == "tdo" else result.controller
    simulation = result.plant.simulation
    header = (f"simulate {result.plant.name}: {which}, {result.samples} samples of {result.design.sample_time:g} s, "
              f"{simulation.noise_kind} measurement noise {simulation.noise_amplitude:g}")
    lines = [header, *mimo_simulation_lines(result)] if result.plant.is_mimo else [
             header,
             f"  tracking y - y_m: rms {result.tracking_rms:.4g}, max {result.tracking_max:.4g}",
             f"  final output {result.final_output:.6g}, largest |u| {result.max_abs_input:.4g}",
             f"  {'settled' if result.settled else 'NOT SETTLED'}: y - y_m swings by {result.settle_swing:.3g} over the "
             f"last tenth of the run (settled: at most {result.settle_tolerance:.3g}, 1 % of the command's range)",
             f"  input at a limit in {result.saturated_fraction:.1%} of the samples",
             f"  started at rest at y0 = {result.start_output:.6g} with u0 = {result.start_input:.6g}"
             + (f" ({result.start_note})" if result.start_note else "")]
    if result.diverged:
        lines.append(f"  DIVERGED at t = {result.t[-1]:.4g} s (the run stopped there)")
    return "\n".join(lines) + "\n"


def _verify(args: argparse.Namespace) -> int:
    plant, analysis = _load(args)
    verification = api.verify(plant, generated=args.generated, analysis=analysis, max_steps=args.max_steps)
    if args.json:
        print(json_text(verification.to_json()))
    else:
        print(verification_text(verification), end="")
    return 0 if verification.passed else 1


def _tune(args: argparse.Namespace) -> int:
    _check_outputs(args, [("--write", args.write)])
    if args.write is None and args.name is not None:
        raise PlantError("--name names the file --write writes; give --write OUT.yaml too", args.plant, "--name")
    limits, analysis_limits = _limits(args)
    source = read_source(args.plant, args.free, limits)
    _check_outputs(args, [("--write", args.write)], source.plant)
    search = tune_pid if args.controller == "pid" else tune
    tuning = search(source, limits=limits, analysis_limits=analysis_limits,
                    progress=_progress(f"tuning {args.plant}"))
    if args.write is not None:
        try:
            write_tuned(tuning, args.write, args.name)
        except OutputError as exc:
            raise exc.located("", "--write") from None
    if args.json:
        print(json_text(tuning.to_json()))
    else:
        print(tuning_text(tuning), end="")
        if args.write is not None:
            print(f"wrote {args.write}")
    return 0


def _sweep(args: argparse.Namespace) -> int:
    _check_outputs(args, [("--plot", args.plot)])
    plant, analysis = _load(args)
    _check_outputs(args, [("--plot", args.plot)], plant)
    bar = _progress_bar(f"sweeping {plant.name}")
    result = api.sweep(plant, runs=args.runs, parameters=args.param, seed=args.seed, noise=args.noise,
                       workers=args.workers, scheduler=args.scheduler, analysis=analysis, progress=bar,
                       max_steps=args.max_steps, max_sweep_steps=args.max_sweep_steps)
    if args.plot is not None:
        try:
            plot_sweep(result, api.simulate_worst(result, analysis=analysis), args.plot)
        except OutputError as exc:
            raise exc.located("", "--plot") from None
    if args.json:
        print(json_text(result.to_json()))
    else:
        print(sweep_text(result), end="")
        if args.plot is not None:
            print(f"wrote {args.plot}")
    return 0


def _progress_bar(label: str, width: int = 30) -> Callable[[int, int], None]:
    """A bar on stderr, one line per tenth of the work, once the work has taken PROGRESS_AFTER_SECONDS."""
    start = time.monotonic()
    shown = [-1]

    def report(done: int, total: int) -> None:
        elapsed = time.monotonic() - start
        tenth = 10 * done // total
        if elapsed >= PROGRESS_AFTER_SECONDS and tenth > shown[0]:
            shown[0] = tenth
            filled = width * done // total
            print(f"iol-gen: {label}: [{'#' * filled}{'.' * (width - filled)}] {done}/{total} runs after "
                  f"{elapsed:.0f} s", file=sys.stderr, flush=True)
    return report


def _report(args: argparse.Namespace) -> int:
    _check_outputs(args, [("--output", args.output)])
    if args.sweep_runs is None and (args.sweep_param or args.sweep_noise is not None):
        raise PlantError("--sweep-param and --sweep-noise describe a sweep; give --sweep-runs N too", args.plant,
                         "--sweep-runs")
    plant, analysis = _load(args)
    _check_outputs(args, [("--output", args.output)], plant)
    try:
        page = api.report(plant, args.output, sweep_runs=args.sweep_runs or 0, sweep_parameters=args.sweep_param,
                          sweep_seed=args.sweep_seed, sweep_noise=args.sweep_noise, workers=args.workers,
                          analysis=analysis, max_steps=args.max_steps, max_sweep_steps=args.max_sweep_steps)
    except OutputError as exc:
        raise exc.located("", "--output") from None
    except PlantError as exc:
        if exc.key not in REPORT_SWEEP_OPTIONS:
            raise
        raise type(exc)(exc.message, exc.file, REPORT_SWEEP_OPTIONS[exc.key], exc.line) from None
    print(f"wrote {args.output}")
    if page.failures:
        print(f"  the design fails {len(page.failures)} check{'s' if len(page.failures) > 1 else ''} (shown first)")
    for item in page.missing:
        print(f"  not in the report: {item}")
    return 0


def _firmware(args: argparse.Namespace) -> int:
    if args.plants is None and not Path("plants").is_dir():
        raise PlantError("no plants/ folder here: run from the repository, or name the files with --plants",
                         key="--plants")
    paths = args.plants if args.plants is not None else firmware_plants(Path("plants"))
    if args.check:
        update = ["iol-gen", "firmware", str(args.out_dir),
                  *(["--plants", *map(str, args.plants)] if args.plants is not None else []),
                  *(["--precision", args.precision] if args.precision else []), *(["--force"] if args.force else [])]
        return _report_checks(check_package(paths, args.out_dir, args.precision, args.force), update, False)
    for folder in package(paths, args.out_dir, args.precision, args.force):
        print(f"wrote {folder}/")
    return 0


def _report_checks(checks: Sequence[FolderCheck], update: Sequence[str], as_json: bool) -> int:
    """`--check`: 0 when every folder is current, else 1 with what differs, the diff and the update command."""
    current = all(check.current for check in checks)
    if as_json:
        print(json_text({"current": current, "folders": [check.to_json() for check in checks],
                         "update": None if current else shlex.join(update)}))
        return 0 if current else 1
    for check in checks:
        print(f"{check.folder}: current\n" if check.current else check.describe(), end="")
    if current:
        return 0
    print("".join(check.diff for check in checks), end="")
    print(f"update it with: {shlex.join(update)}")
    return 1


REPORT_SWEEP_OPTIONS = {"--runs": "--sweep-runs", "--param": "--sweep-param"}   # sweep's option: report's


HANDLERS = {"run": _run, "analyze": _analyze, "generate": _generate, "simulate": _simulate, "verify": _verify,
            "firmware": _firmware, "tune": _tune, "sweep": _sweep, "report": _report}


class Terminated(BaseException):
    """SIGTERM, raised where the run is, so that its temporary folders are removed on the way out."""


def _terminate(signum, frame) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)       # a second SIGTERM does not cut the cleanup short
    raise Terminated()


def main(argv: Sequence[str] | None = None) -> int:
    """One command; returns its exit status (EPILOG). Everything printed goes through EscapingStream
    (control characters from outside escaped); Ctrl-C anywhere prints one line and returns 130; an
    output pipe whose reader went away (`iol-gen ... | head -c1`) ends the run quietly with 141,
    128 + SIGPIPE, as a shell reports a command that a closed pipe stopped."""
    streams = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = (stream if stream is None else EscapingStream(stream) for stream in streams)
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if in_main_thread else None
    debug = False
    try:
        argv = list(sys.argv[1:] if argv is None else argv)
        parser = _parser()
        first = next((a for a in argv if not a.startswith("-")), None)
        if first is not None and first not in HANDLERS:
            argv.insert(argv.index(first), "run")
        args = parser.parse_args(argv)
        debug = args.debug
        if args.command is None:
            parser.print_help()
            return 2
        status = HANDLERS[args.command](args)
        if sys.stdout is not None:
            sys.stdout.flush()                 # a closed pipe or a full disk shows here, not at exit
        return status
    except PlantError as exc:
        print(f"iol-gen: error: {exc}", file=sys.stderr)
        return 2
    except WriteFailed as exc:
        if exc.closed:
            return 141
        print(f"iol-gen: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("iol-gen: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print("iol-gen: terminated", file=sys.stderr)
        return 128 + signal.SIGTERM
    except OSError as exc:  # the machine refused (no space, a temporary folder, permissions): not a bug
        where = f"{shown_path(str(exc.filename))}: " if exc.filename else ""
        print(f"iol-gen: error: {where}{exc.strerror or shown(str(exc))}", file=sys.stderr)
        return 2
    except Exception as exc:  # a bug, not a user error: say so in one line unless --debug
        if debug:
            raise
        print(f"iol-gen: internal error: {type(exc).__name__}: {exc} (rerun with --debug for the traceback)",
              file=sys.stderr)
        return 3
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)
        sys.stdout, sys.stderr = streams


if __name__ == "__main__":
    sys.exit(main())
