"""The `iol-gen` command line: a thin layer over the pipeline functions."""
from __future__ import annotations

import argparse
import json
import sys
from typing import Sequence

from pathlib import Path

from .analysis import AnalysisLimits
from .design import format_checks
from .errors import PlantError
from .expr import Limits
from .pipeline import Generation, generate, load_and_analyze, write_generation
from .report import analysis_json, analysis_text

DESCRIPTION = """\
iol-gen: input/output linearization by time delay control (TDC) with a time delay observer (TDO).

A plant x' = f(x) + g(x) u, y = h(x) is written in a YAML file (keys: ../shared/plant-format.md,
summarised in the README). iol-gen computes its Lie derivatives, relative degree, normal form and
zero dynamics, designs the TDC + TDO law of Lee and Chang, checks it, and emits standalone C and
Python controllers.
"""

EPILOG = """\
examples:
  iol-gen plants/third_order.yaml            analyse, check and generate into generated/third_order/
  iol-gen generate plants/third_order.yaml -o build/ctrl
                                             the same files written elsewhere
  iol-gen analyze plants/third_order.yaml    the normal form and zero dynamics, as equations
  iol-gen analyze plants/third_order.yaml --json
                                             the same as one JSON object (the contract's keys)

exit codes: 0 success (also when the relative degree is not well defined: that is a result),
            2 a problem with the plant file or the command line (one line names file, line and key),
            3 an internal error (a bug: please report it with the plant file)
"""


def _add_limits(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("bounds on the work (raise them for very large plants)")
    group.add_argument("--max-expression-chars", type=int, default=Limits.max_chars, metavar="N",
                       help="characters in one expression (default %(default)s)")
    group.add_argument("--max-expression-nodes", type=int, default=Limits.max_nodes, metavar="N",
                       help="syntax nodes in one expression (default %(default)s)")
    group.add_argument("--max-exponent", type=int, default=Limits.max_exponent, metavar="N",
                       help="largest numeric exponent, |p| in x**p (default %(default)s)")
    group.add_argument("--max-nodes", type=int, default=AnalysisLimits.max_nodes, metavar="N",
                       help="nodes of the Lie-derivative graph (default %(default)s)")
    group.add_argument("--max-seconds", type=float, default=AnalysisLimits.max_seconds, metavar="S",
                       help="wall time of the symbolic analysis, 0 for none (default %(default)s)")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="iol-gen", description=DESCRIPTION, epilog=EPILOG,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--debug", action="store_true", help="show Python tracebacks of internal errors")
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
    _add_generation_options(gen)
    _add_limits(gen)

    analyze_cmd = commands.add_parser(
        "analyze", help="Lie derivatives, relative degree, normal form, zero dynamics",
        description="Print the relative degree, the normal form z = (h, L_f h, ...), a(x), b(x), the "
                    "internal coordinates and the zero dynamics of the plant.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="The JSON object has the keys of plant-format.md; large expressions are written with "
               "shared subexpressions _t1, _t2, ... listed under \"subexpressions\".")
    analyze_cmd.add_argument("plant", metavar="PLANT.yaml")
    analyze_cmd.add_argument("--json", action="store_true", help="print one JSON object instead of equations")
    _add_limits(analyze_cmd)
    return parser


def _add_generation_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--templates", metavar="DIR", type=Path,
                        help="a folder of templates (controller.h.jinja, controller.c.jinja, "
                             "controller.py.jinja) that replace the built-in ones of the same name")
    parser.add_argument("--force", action="store_true",
                        help="generate even when a design check fails (the failures are still printed)")


def _load(args: argparse.Namespace):
    limits = Limits(max_chars=args.max_expression_chars, max_nodes=args.max_expression_nodes,
                    max_exponent=args.max_exponent)
    return load_and_analyze(args.plant, limits, AnalysisLimits(max_nodes=args.max_nodes, max_seconds=args.max_seconds))


def _summary_text(generation: Generation, out_dir: Path) -> str:
    counts = generation.summary["operations_per_step"]
    r = generation.design.relative_degree
    checks = format_checks(generation.design)
    if not generation.design.checks.passed:
        checks += "\n  (generated anyway: --force)"
    return "\n".join([
        checks,
        f"generated {', '.join(sorted(generation.files))} in {out_dir}/",
        f"  one step: {counts['additions']} additions, {counts['multiplications']} multiplications, "
        f"{counts['divisions']} divisions (observer {counts['tdo_additions']} and {counts['tdo_multiplications']}; "
        f"the paper counts (3r+2) = {3 * r + 2} and (2r+3) = {2 * r + 3})",
        f"  state: {generation.summary['state_bytes']} bytes ({generation.design.precision})",
    ]) + "\n"


def _run(args: argparse.Namespace) -> int:
    plant, analysis = _load(args)
    print(analysis_text(analysis), end="")
    if plant.design is None:
        print("\n(no design block: nothing to generate)")
        return 0
    generation = generate(plant, analysis, args.templates, args.force)
    out_dir = Path("generated") / plant.name
    write_generation(generation, out_dir)
    print()
    print(_summary_text(generation, out_dir), end="")
    return 0


def _generate(args: argparse.Namespace) -> int:
    plant, analysis = _load(args)
    generation = generate(plant, analysis, args.templates, args.force)
    write_generation(generation, args.output)
    if args.json:
        print(json.dumps(generation.summary, indent=2, sort_keys=True))
    else:
        print(_summary_text(generation, args.output), end="")
    return 0


def _analyze(args: argparse.Namespace) -> int:
    _, analysis = _load(args)
    if args.json:
        print(json.dumps(analysis_json(analysis), indent=2))
    else:
        print(analysis_text(analysis), end="")
    return 0


HANDLERS = {"run": _run, "analyze": _analyze, "generate": _generate}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _parser()
    first = next((a for a in argv if not a.startswith("-")), None)
    if first is not None and first not in HANDLERS:
        argv.insert(argv.index(first), "run")
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return HANDLERS[args.command](args)
    except PlantError as exc:
        print(f"iol-gen: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("iol-gen: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug, not a user error: say so in one line unless --debug
        if args.debug:
            raise
        print(f"iol-gen: internal error: {type(exc).__name__}: {exc} (rerun with --debug for the traceback)",
              file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
